"""Regressions from the safety review: HOLD never starts navigation, resume needs a fresh state,
a refused acknowledge changes nothing, a held rotor stays stopped."""

from __future__ import annotations

import asyncio

import pytest

from tests.core import fakes
from vistad.bus import ARM, Bus
from vistad.clock import ManualClock
from vistad.config import load_config
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.loop.supervisor import State, Supervisor, TransitionError
from vistad.plugins.rotors.null import NullRotor
from vistad.protocols import PluginContext
from vistad.types import ArmTelemetry, MagnetCommand, Sense


def test_hold_from_armed_returns_to_armed_not_navigating():
    s = Supervisor(lambda: 0.0)
    s.request("arm")
    s.hold("deadline", "misses")
    assert s.clear("deadline").new is State.ARMED
    s.hold("deadline", "misses")
    s.request("resume")
    assert s.state is State.ARMED


def test_stop_and_start_clear_hold_causes():
    s = Supervisor(lambda: 0.0)
    s.request("arm")
    s.request("start")
    s.hold("fri", "link lost")
    s.request("stop")
    assert s.hold_causes == {}


@pytest.mark.looptime
async def test_resume_refused_with_a_stale_state_and_ack_order(tmp_path):
    d = Daemon(load_config(fakes.write_bench(tmp_path, navigation={"start": "on-request"}, source={"use": "synthetic", "synthetic": {"gap_after": 30}}, daemon={"max_run_s": 8.0}), extra_plugins=(fakes,)), executor=InlineExecutor())
    seen = {}

    async def operator():
        while d.state is None:
            await asyncio.sleep(0.1)
        d.request("arm")
        d.request("start")
        await asyncio.sleep(4.0)  # frames stop after 2 s: stale HOLD
        seen["state"] = d.supervisor.state
        with pytest.raises(TransitionError, match="old"):
            d.request("resume")
        with pytest.raises(TransitionError):
            d.request("acknowledge")  # not in SAFE_STOP: refused, changes nothing
        seen["after"] = d.supervisor.state

    task = asyncio.ensure_future(operator())
    await d.serve()
    await task
    assert seen["state"] is State.HOLD and seen["after"] is State.HOLD


async def test_held_rotor_is_not_restarted_by_an_axis_flip():
    bus = Bus()
    ctx = PluginContext(clock=ManualClock(), bus=bus, report_fault=lambda f: None)
    rotor = NullRotor(NullRotor.Options(), ctx)
    await rotor.start()
    cmd = MagnetCommand(1, 0.0, 0, 0, (0.0, 0.0, 90.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), Sense.FORWARD, 5.0, True)
    bus.publish(ARM, ArmTelemetry(0.0, (0.0,) * 7, None, "COMMANDING_ACTIVE", "GOOD", (0.0, 0.0, 90.0), (1.0, 0.0, 0.0)))
    rotor.submit(cmd)
    assert rotor.stats()["target_hz"] == 5.0
    rotor.hold("test")
    bus.publish(ARM, ArmTelemetry(0.1, (0.0,) * 7, None, "MONITORING_READY", "GOOD", (0.0, 0.0, 90.0), (-1.0, 0.0, 0.0)))
    assert rotor.stats()["target_hz"] == 0.0
    await rotor.close()
