"""Plugins defined only in the tests: a synthetic frame source, a darkest-pixel detector, a
straight-line localizer and a milestone-stepping actuation, plus the straight test twin."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vistad.hookspecs import hookimpl
from vistad.twin.magnet import spin_axis_for
from vistad.twin.model import ActuatorMilestone, Twin, milestone_tangents
from vistad.types import Detection, Frame, MagnetCommand, NavState, Sense

W, H = 256, 128
A = [[2.0, 0.0, 0.0, 20.0], [0.0, 2.0, 0.0, 64.0]]  # u = 2x + 20, v = 2y + 64 (px per mm = 2)


def straight_twin(length_mm: float = 100.0, spacing_mm: float = 5.0) -> Twin:
    s = np.arange(0.0, length_mm + 1e-9, 0.25)
    c = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    ms = np.arange(0.0, length_mm + 1e-9, spacing_mm)
    m = np.stack([ms, np.zeros_like(ms), np.zeros_like(ms)], axis=1)
    t = milestone_tangents(m)
    acts = []
    for mi, ti in zip(m, t):
        pos = mi + np.array([0.0, 0.0, 90.0])
        acts.append(ActuatorMilestone(pos, spin_axis_for(mi - pos, ti), ti, 1))
    return Twin(centerline_mm=c, milestones_mm=m, milestone_s_mm=ms, tangents=t, spacing_mm=spacing_mm, actuator_milestones=tuple(acts))


def write_bench(tmp: Path, **tables) -> Path:
    """A twin, an affine registration and a config file using the fake plugins."""
    straight_twin().save(tmp / "twin.json")
    (tmp / "reg.json").write_text(json.dumps({"model": "affine", "image_size": [W, H], "A": A, "rms_px": 0.3}))
    base = {
        "daemon": {"loop": "asyncio", "status_interval_s": 1.0},
        "navigation": {"twin": "twin.json", "registration": "reg.json", "start": "auto", "max_stale_s": 1.0},
        "source": {"use": "synthetic"},
        "detector": {"use": "argmin"},
        "localizer": {"use": "line"},
        "actuation": {"use": "stepper"},
        "output": {"use": ["null"]},
        "rotor": {"use": "fakerotor"},
    }
    for k, v in tables.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v
    path = tmp / "vistad.toml"
    path.write_text(_toml(base))
    return path


def _toml(d: dict) -> str:
    from vistad.config import dump_toml

    return dump_toml(d)


class SyntheticSource:
    """A dark spot moving along +x at ``speed_mm_s`` (twin mm), paced on the injected clock."""

    name = "synthetic"
    kind = "source"
    simulated = True  # test bench: [[faults]] allowed

    @dataclass(frozen=True)
    class Options:
        fps: float = 15.0
        frames: int = 0  # 0: endless
        speed_mm_s: float = 8.0
        start_mm: float = 2.0
        bad_every: int = 0  # every Nth frame has the wrong size
        gap_after: int = 0  # stop delivering frames after this many (0: never)

    def __init__(self, options, ctx) -> None:
        self.o = options
        self.ctx = ctx
        self.paced = True
        self.xray_on_time_s = 0.0
        self.dose_mgy = 0.0

    async def frames(self):
        clock = self.ctx.clock
        t0 = clock.now()
        i = 0
        while self.o.frames == 0 or i < self.o.frames:
            await clock.sleep_until(t0 + i / self.o.fps)
            if self.o.gap_after and i >= self.o.gap_after:
                await clock.sleep(3600.0)
            x = min(100.0, self.o.start_mm + self.o.speed_mm_s * (i / self.o.fps))
            img = np.full((H, W), 200, np.uint8)
            u, v = int(round(2 * x + 20)), 64
            img[v - 2 : v + 3, max(0, u - 2) : u + 3] = 20
            if self.o.bad_every and i % self.o.bad_every == self.o.bad_every - 1:
                img = np.zeros((H // 2, W), np.uint8)
            self.xray_on_time_s += 1.0 / self.o.fps
            yield Frame(seq=i, t_acquired=clock.now(), image=img, source="synthetic", truth={"s_mm": x})
            i += 1

    async def close(self) -> None:
        return None


class ArgminDetector:
    """The darkest pixel, if dark enough. ``delay_ms`` pretends the work took that long by
    skewing a SkewClock found in ctx.shared["skew_clock"]; ``fail_every`` raises."""

    name = "argmin"
    kind = "detector"

    @dataclass(frozen=True)
    class Options:
        delay_ms: float = 0.0
        slow_from: int = 0
        slow_count: int = 1_000_000
        fail_every: int = 0

    def __init__(self, options, ctx) -> None:
        self.o = options
        self.ctx = ctx
        self.calls = 0

    def detect(self, image, hint):
        self.calls += 1
        if self.o.fail_every and self.calls % self.o.fail_every == 0:
            raise RuntimeError("synthetic detector failure")
        if self.o.delay_ms and self.o.slow_from <= self.calls - 1 < self.o.slow_from + self.o.slow_count:
            self.ctx.shared["skew_clock"].skew_s += self.o.delay_ms / 1000.0
        idx = int(np.argmin(image))
        v, u = divmod(idx, image.shape[1])
        if image[v, u] > 100:
            return []
        return [Detection(float(u), float(v), 0.9)]


class LineLocalizer:
    """s = (u - 20) / 2 on the straight twin; milestone by the midpoint rule."""

    name = "line"
    kind = "localizer"

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, options, ctx) -> None:
        self.twin = ctx.twin
        self.last: NavState | None = None
        self.t_last_det: float | None = None

    def update(self, frame_seq, t, candidates):
        if not candidates:
            if self.last is None:
                return None
            st = self.last
            return NavState(frame_seq, t, st.milestone, st.s_mm, st.position_mm, st.tangent, 0.0, t - (self.t_last_det or t))
        d = candidates[0]
        s = float(np.clip((d.u_px - 20.0) / 2.0, 0.0, self.twin.length_mm))
        i = self.twin.milestone_of_s(s)
        self.t_last_det = t
        self.last = NavState(frame_seq, t, i, s, tuple(self.twin.point_at(s)), tuple(self.twin.tangents[i]), d.confidence, 0.0, d)
        return self.last

    def hint(self, t):
        return None

    def reset(self):
        self.last = None


class StepperActuation:
    """A command per milestone change toward the last milestone; done there."""

    name = "stepper"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options:
        frequency_hz: float = 5.0

    def __init__(self, options, ctx) -> None:
        self.twin = ctx.twin
        self.o = options
        self.arm_movements = 0
        self.done = False
        self._last = None
        self._seq = 0

    def _cmd(self, state, now, rotating=True, reason="milestone"):
        i = state.milestone
        a = self.twin.actuator_milestones[i]
        self._seq += 1
        move = self._last != i
        if move:
            self.arm_movements += 1
        self._last = i
        return MagnetCommand(self._seq, now, state.seq, i, tuple(a.position_mm), tuple(a.spin_axis), tuple(a.field_axis), Sense.FORWARD, self.o.frequency_hz, rotating, 1, 0.0, move, reason)

    def on_state(self, state, now):
        if state.milestone == self.twin.n_milestones - 1:
            if not self.done:
                self.done = True
                return self._cmd(state, now, rotating=False, reason="done")
            return None
        if state.milestone != self._last:
            return self._cmd(state, now)
        return None

    def request(self, what, state, now, goal=None):
        if state is None or state.milestone is None:
            return None
        if what in ("start", "resume"):
            return self._cmd(state, now)
        if what == "pause":
            return self._cmd(state, now, rotating=False, reason="pause")
        return None

    def stats(self):
        return {"arm_movements": self.arm_movements}


class FakeRotor:
    """Remembers the spin it was told (a rotor for tests that need no physics)."""

    name = "fakerotor"
    kind = "rotor"
    simulated = True  # nothing physical: start = "auto" is allowed

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, options, ctx) -> None:
        self.rotating = False
        self.holds = 0
        self.commands = 0

    async def start(self):
        return None

    def submit(self, command):
        self.commands += 1
        self.rotating = command.rotating

    def record(self, record):
        return None

    def hold(self, reason):
        self.holds += 1
        self.rotating = False

    def ready(self):
        return True

    def stats(self):
        return {"commands": self.commands, "holds": self.holds}

    async def close(self):
        return None


class SkewClock:
    """A loop clock plus an adjustable offset: lets a test detector 'take' virtual time."""

    def __init__(self) -> None:
        from vistad.clock import LoopClock

        self.base = LoopClock()
        self.skew_s = 0.0

    def now(self) -> float:
        return self.base.now() + self.skew_s

    async def sleep(self, delay_s: float) -> None:
        await self.base.sleep(delay_s)

    async def sleep_until(self, deadline_s: float) -> None:
        await self.base.sleep_until(deadline_s - self.skew_s)


@hookimpl
def vistad_register_sources():
    return [SyntheticSource]


@hookimpl
def vistad_register_detectors():
    return [ArgminDetector]


@hookimpl
def vistad_register_localizers():
    return [LineLocalizer]


@hookimpl
def vistad_register_actuations():
    return [StepperActuation]


@hookimpl
def vistad_register_rotors():
    return [FakeRotor]
