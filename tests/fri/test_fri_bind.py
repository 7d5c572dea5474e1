"""A port already in use (the FRI client's or the emulator's) is one clear error line naming the
config key and the address, not a traceback; and the emulator runs in its own process."""

from __future__ import annotations

import asyncio
import dataclasses
import socket

import pytest

from vistad.bus import Bus
from vistad.clock import MonotonicClock
from vistad.errors import ConfigError
from vistad.plugins.outputs.fri import FriOutput
from vistad.plugins.outputs.sim_robot import SimRobotOutput
from vistad.protocols import PluginContext
from vistad.sim.robot import EmulatorProcess
from vistad.types import MagnetCommand, Sense

from .fri_helpers import LOCAL


def _busy_udp_port() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOCAL, 0))
    return s


def _ctx() -> PluginContext:
    return PluginContext(clock=MonotonicClock(), bus=Bus(), report_fault=lambda f: None)


async def test_the_fri_port_in_use_is_a_config_error_naming_the_key_and_address():
    busy = _busy_udp_port()
    port = busy.getsockname()[1]
    try:
        out = FriOutput(FriOutput.Options(controller_host=LOCAL, local_host=LOCAL, local_port=port), _ctx())
        with pytest.raises(ConfigError) as e:
            await out.start()
        msg = str(e.value)
        assert f"output.fri.local_port = {port}" in msg and f"{LOCAL}:{port}" in msg
        assert "in use" in msg.lower() and "\n" not in msg
    finally:
        busy.close()


async def test_an_unresolvable_controller_host_is_a_config_error():
    out = FriOutput(FriOutput.Options(controller_host="no-such-host.invalid", local_host=LOCAL, local_port=0), _ctx())
    with pytest.raises(ConfigError, match="output.fri.controller_host"):
        await out.start()


@pytest.mark.parametrize("run_in", ["inline", "process"])
async def test_the_emulator_port_in_use_is_a_config_error_naming_the_key(run_in):
    busy = _busy_udp_port()
    port = busy.getsockname()[1]
    try:
        sim = SimRobotOutput(SimRobotOutput.Options(run_in=run_in, bind_host=LOCAL, bind_port=port), _ctx())
        with pytest.raises(ConfigError) as e:
            await sim.start()
        msg = str(e.value)
        assert f"output.sim_robot.bind_port = {port}" in msg and f"{LOCAL}:{port}" in msg and "in use" in msg.lower()
    finally:
        busy.close()


async def test_the_emulator_in_its_own_process_serves_the_fri_output_in_real_time():
    """The default outside virtual time: the robot is another process, like a real controller."""
    ctx = _ctx()
    out = FriOutput(FriOutput.Options(controller_host=LOCAL, controller_port=0, local_host=LOCAL, local_port=0,
                                      send_period_ms=10, timeout_s=1.0), ctx)
    await out.start()
    sim = SimRobotOutput(SimRobotOutput.Options(bind_port=0, client_port=out.client.local_address[1], period_ms=10), ctx)
    # on a loaded CI machine the timing is poor: the quality thresholds are not what this checks
    sim.config = dataclasses.replace(sim.config, good_miss_frac=0.5, fair_miss_frac=0.8, good_latency_frac=5.0,
                                     excellent_latency_frac=5.0)
    await sim.start()      # run_in = "auto": not a virtual-time loop -> its own process
    try:
        assert isinstance(sim.emulator, EmulatorProcess) and ctx.shared["sim.robot"] is sim.emulator
        for _ in range(600):
            if out.ready():
                break
            await asyncio.sleep(0.05)
        assert out.ready()
        out.submit(MagnetCommand(seq=1, t_issued=0.0, frame_seq=0, milestone=0, position_mm=(10.0, 0.0, 0.0),
                                 spin_axis=(0.0, 0.0, 1.0), field_axis=(1.0, 0.0, 0.0), sense=Sense.FORWARD,
                                 frequency_hz=5.0, rotating=True))
        for _ in range(200):
            if out.counts["movements_completed"]:
                break
            await asyncio.sleep(0.05)
        assert out.counts["movements_completed"] == 1, (out.counts, out.stats())
    finally:
        await out.close()
        await sim.close()
    st = sim.emulator.stats
    assert st.sent > 100 and st.replies > 100 and st.safety_stops == 0 and st.commands_applied > 10
    assert sim.emulator.latency_summary_ms()["n"] > 100
