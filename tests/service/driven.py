"""Test plugins for the live tests: a frame source whose robot moves only while the rotor spins
(so pausing really stops progress, as on a bench), and the rotor that drives it. They meet in
``ctx.shared["drive"]``; the straight test twin and its affine registration come from
tests/core/fakes.py (u = 2x + 20, v = 64)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tests.core.fakes import H, W
from vistad.hookspecs import hookimpl
from vistad.types import Frame


def _drive(ctx) -> dict:
    return ctx.shared.setdefault("drive", {"rotating": False, "sense": 1, "commands": 0})


class DrivenSource:
    """A dark spot on the straight twin at s (mm), advancing ``speed_mm_s`` along the commanded
    sense only while the rotor rotates."""

    name = "driven"
    kind = "source"

    @dataclass(frozen=True)
    class Options:
        fps: float = 15.0
        speed_mm_s: float = 4.0
        start_mm: float = 2.0

    def __init__(self, options, ctx) -> None:
        self.o = options
        self.ctx = ctx
        self.paced = True
        self.s_mm = options.start_mm
        self.xray_on_time_s = 0.0
        self.dose_mgy = 0.0
        self.drive = _drive(ctx)

    async def frames(self):
        clock = self.ctx.clock
        t0 = clock.now()
        i = 0
        while True:
            await clock.sleep_until(t0 + i / self.o.fps)
            if self.drive["rotating"]:
                self.s_mm = float(np.clip(self.s_mm + self.drive["sense"] * self.o.speed_mm_s / self.o.fps, 0.0, 100.0))
            img = np.full((H, W), 200, np.uint8)
            u, v = int(round(2 * self.s_mm + 20)), 64
            img[v - 2 : v + 3, max(0, u - 2) : u + 3] = 20
            self.xray_on_time_s += 1.0 / self.o.fps
            self.dose_mgy += 0.002
            yield Frame(seq=i, t_acquired=clock.now(), image=img, source="driven", truth={"s_mm": self.s_mm})
            i += 1

    async def close(self) -> None:
        return None


class DrivenRotor:
    """Spins when told; the DrivenSource's robot moves only then."""

    name = "drivenrotor"
    kind = "rotor"
    simulated = True  # nothing physical: start = "auto" is allowed

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, options, ctx) -> None:
        self.drive = _drive(ctx)

    async def start(self):
        return None

    def submit(self, command):
        self.drive["commands"] += 1
        self.drive["rotating"] = bool(command.rotating)
        self.drive["sense"] = int(command.sense)

    def record(self, record):
        return None

    def hold(self, reason):
        self.drive["rotating"] = False

    def ready(self):
        return True

    def stats(self):
        return {"commands": self.drive["commands"]}

    async def close(self):
        self.drive["rotating"] = False


@hookimpl
def vistad_register_sources():
    return [DrivenSource]


@hookimpl
def vistad_register_rotors():
    return [DrivenRotor]
