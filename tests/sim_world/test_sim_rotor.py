"""The "sim" and "null" rotor plugins (kind "rotor")."""

from __future__ import annotations

import asyncio
import math

import pytest

from vistad import bus as topics
from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.outputs.null_rotor import NullRotor
from vistad.plugins.outputs.sim_rotor import SimRotor
from vistad.protocols import Output, PluginContext
from vistad.sim.world import World
from vistad.types import FaultLevel, MagnetCommand, RotorTelemetry, Sense


def command(freq: float = 5.0, sense: int = 1, motor_sign: int = 1, rotating: bool = True, seq: int = 1):
    return MagnetCommand(
        seq=seq, t_issued=0.0, frame_seq=0, milestone=0, position_mm=(0.0, 0.0, 90.0),
        spin_axis=(-1.0, 0.0, 0.0), field_axis=(1.0, 0.0, 0.0), sense=Sense(sense) if sense in (1, -1) else sense,
        frequency_hz=freq, rotating=rotating, motor_sign=motor_sign,
    )


class Harness:
    def __init__(self, cls, settings=None, **opts):
        self.clock = ManualClock()
        self.bus = Bus()
        self.faults = []
        self.seen: list[RotorTelemetry] = []
        self.bus.subscribe(topics.ROTOR, self.seen.append)
        self.ctx = PluginContext(clock=self.clock, bus=self.bus, report_fault=self.faults.append,
                                 settings=settings or {"sim": {"phantom": "straight", "start_s_mm": 20.0}})
        self.rotor = cls(cls.Options(**opts), self.ctx)

    async def run_for(self, seconds: float, dt: float = 0.005) -> None:
        for _ in range(round(seconds / dt)):
            self.clock.advance(dt)
            for _ in range(3):
                await asyncio.sleep(0)

    @property
    def latest(self) -> RotorTelemetry:
        return self.bus.latest(topics.ROTOR)


async def test_protocol_and_sign_convention():
    h = Harness(NullRotor)
    assert isinstance(h.rotor, Output)
    assert (NullRotor.kind, NullRotor.name, SimRotor.kind, SimRotor.name) == ("rotor", "null", "rotor", "sim")
    await h.rotor.start()
    assert h.latest == RotorTelemetry(t=0.0, frequency_hz=0.0, sign=1, on=False)
    for sense, motor_sign, sign in [(1, 1, 1), (-1, 1, -1), (1, -1, -1), (-1, -1, 1)]:
        h.rotor.submit(command(5.0, sense, motor_sign))
        assert (h.latest.frequency_hz, h.latest.sign, h.latest.on) == (5.0, sign, True)  # null: no ramp
    assert h.rotor.ready()
    h.rotor.record(None)  # no-op
    await h.rotor.close()
    assert h.latest.frequency_hz == 0.0 and not h.latest.on


async def test_null_rotor_publishes_at_the_configured_rate():
    h = Harness(NullRotor, publish_hz=50.0)
    await h.rotor.start()
    n0 = len(h.seen)
    await h.run_for(1.0)
    assert len(h.seen) - n0 == 50
    ts = [x.t for x in h.seen[n0:]]
    assert ts[1] - ts[0] == pytest.approx(0.02)
    await h.rotor.close()
    n1 = len(h.seen)
    await h.run_for(0.2)
    assert len(h.seen) == n1  # the task is gone


async def test_sim_rotor_ramps_up_and_holds_down_fast():
    h = Harness(SimRotor, spin_up_hz_s=25.0, hold_decel_hz_s=100.0)
    await h.rotor.start()
    h.rotor.submit(command(5.0))
    assert h.latest.frequency_hz == 0.0 and h.latest.on  # published at the change, not yet spinning
    await h.run_for(0.1)
    assert h.rotor.stats()["frequency_hz"] == pytest.approx(2.5)
    await h.run_for(0.1)
    assert h.rotor.stats()["frequency_hz"] == pytest.approx(5.0)  # 0.2 s spin-up
    await h.run_for(0.02)
    assert h.latest.frequency_hz == pytest.approx(5.0)
    h.rotor.hold("test")
    await h.run_for(0.03)
    assert h.rotor.stats()["frequency_hz"] == pytest.approx(2.0)
    await h.run_for(0.03)
    assert h.latest.frequency_hz == 0.0 and not h.latest.on
    st = h.rotor.stats()
    assert st["holds"] == 1 and st["commands"] == 1 and st["published"] > 10
    await h.rotor.close()


async def test_sim_rotor_reversal_passes_through_zero():
    h = Harness(SimRotor, spin_up_hz_s=25.0)
    await h.rotor.start()
    h.rotor.submit(command(5.0, sense=1))
    await h.run_for(0.3)
    h.rotor.submit(command(5.0, sense=-1))
    await h.run_for(0.1)
    st = h.rotor.stats()
    assert (st["frequency_hz"], st["sign"]) == (pytest.approx(2.5), 1)
    await h.run_for(0.2)
    st = h.rotor.stats()
    assert (st["frequency_hz"], st["sign"]) == (pytest.approx(2.5), -1)
    await h.run_for(0.22)
    assert (h.latest.frequency_hz, h.latest.sign, h.latest.on) == (pytest.approx(5.0), -1, True)
    # a non-rotating command runs down at the spin-up rate and turns the motor off
    h.rotor.submit(command(5.0, sense=-1, rotating=False))
    await h.run_for(0.25)
    assert h.latest.frequency_hz == 0.0 and not h.latest.on
    await h.rotor.close()


async def test_bad_commands_are_rejected_and_high_ones_clamped():
    h = Harness(SimRotor, max_frequency_hz=10.0, spin_up_hz_s=1000.0)
    await h.rotor.start()
    h.rotor.submit(command(5.0))
    await h.run_for(0.02)
    for bad in (command(math.nan), command(-1.0), command(5.0, motor_sign=0)):
        h.rotor.submit(bad)
    assert h.rotor.stats()["rejected"] == 3
    assert len(h.faults) == 3 and all(f.level is FaultLevel.WARN for f in h.faults)
    await h.run_for(0.02)
    assert h.latest.frequency_hz == 5.0  # unchanged
    h.rotor.submit(command(50.0))
    await h.run_for(0.03)
    assert h.latest.frequency_hz == pytest.approx(10.0) and h.rotor.stats()["clamped"] == 1
    await h.rotor.close()


async def test_sim_rotor_drives_the_world():
    h = Harness(SimRotor)
    await h.rotor.start()
    world = h.ctx.shared["sim.world"]
    assert isinstance(world, World)
    world.set_magnet(0.0, (20.0, 0.0, 90.0), (-1.0, 0.0, 0.0))
    h.rotor.submit(command(5.0))
    await h.run_for(1.0, dt=0.01)
    s1 = world.advance_to(1.0)
    assert s1 > 20.0 + 5.0
    h.rotor.hold("stop")
    await h.run_for(0.5, dt=0.01)
    s2 = world.advance_to(1.5)
    await h.run_for(1.0, dt=0.01)
    assert world.advance_to(2.5) == pytest.approx(s2, abs=0.01)
    await h.rotor.close()
