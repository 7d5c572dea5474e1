"""Fake plugins and helpers for the fault-review regressions (tests/faults/test_fault_review.py):
each plugin reproduces one way a stage, an output or an operator request can go wrong (a plugin
bug, a slow plan, a rotor that cannot stop, a detector call that never returns)."""
from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass

import numpy as np

from tests.core import fakes
from tests.core.fakes import ArgminDetector, LineLocalizer, StepperActuation
from vistad.config import load_config, read_toml
from vistad.executors import InlineExecutor
from vistad.hookspecs import hookimpl
from vistad.loop.daemon import Daemon
from vistad.types import Detection


def bench(tmp_path, faults=None, extra_plugins=None, **tables):
    """The fake bench of tests/core with these plugins registered (and ``faults``)."""
    import tests.faults.review as me

    path = fakes.write_bench(tmp_path, **tables)
    raw = read_toml(path)
    if faults:
        raw["faults"] = faults
    return load_config(path, raw=raw, extra_plugins=extra_plugins or (fakes, me))


def daemon(cfg, inline=True, **kw):
    import tests.faults.review as me

    kw.setdefault("extra_plugins", (fakes, me))
    return Daemon(cfg, executor=InlineExecutor() if inline else None, **kw)


async def wait_for_state(d, state, timeout_s=30.0, step_s=0.01):
    t_end = d.clock.now() + timeout_s
    while d.supervisor.state is not state:
        if d.clock.now() > t_end:
            raise AssertionError(f"never reached {state}, at {d.supervisor.state}")
        await asyncio.sleep(step_s)

class FlakyOutput:
    """submit raises from the Nth command on (an arm output whose socket went away, ENOSPC, ...)."""

    name = "flaky"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        fail_from: int = 3
        fail_start: bool = False

    def __init__(self, options, ctx) -> None:
        self.o = options
        self.commands = 0

    async def start(self):
        if self.o.fail_start:
            raise OSError(98, "Address already in use")

    def submit(self, command):
        self.commands += 1
        if self.commands >= self.o.fail_from:
            raise OSError(104, "Connection reset by peer")

    def record(self, record):
        return None

    def hold(self, reason):
        return None

    def ready(self):
        return True

    def stats(self):
        return {"commands": self.commands}

    async def close(self):
        return None


class RaisingStepper(StepperActuation):
    """The fake stepper whose request() raises for the named requests (a plugin bug)."""

    name = "raisingstepper"

    @dataclass(frozen=True)
    class Options:
        frequency_hz: float = 5.0
        raise_on: str = "stop,pause"

    def request(self, what, state, now, goal=None):
        if what in self.o.raise_on.split(","):
            raise RuntimeError(f"actuation bug in request({what!r})")
        return super().request(what, state, now, goal)


GATE = {"enter": threading.Event(), "release": threading.Event(), "armed": False}


class GatedStepper(StepperActuation):
    """The fake stepper whose on_state blocks (on a thread) once GATE['armed'] is set."""

    name = "gatedstepper"

    def on_state(self, state, now):
        cmd = super().on_state(state, now)   # computed while navigating ...
        if GATE["armed"] and cmd is not None:
            GATE["armed"] = False
            GATE["enter"].set()
            GATE["release"].wait(10.0)       # ... and returned a little later (a slow plan)
        return cmd


class UncertainLine(LineLocalizer):
    """The line localizer that marks its states uncertain after ``uncertain_after_s`` (detections
    still there: the localizer itself says its estimate cannot be trusted)."""

    name = "uncertainline"

    @dataclass(frozen=True)
    class Options:
        uncertain_after_s: float = 1.5

    def __init__(self, options, ctx) -> None:
        super().__init__(options, ctx)
        self.o = options
        self.t0 = None

    def update(self, frame_seq, t, candidates):
        st = super().update(frame_seq, t, candidates)
        self.t0 = t if self.t0 is None else self.t0
        if st is not None and t - self.t0 >= self.o.uncertain_after_s:
            import dataclasses
            st = dataclasses.replace(st, uncertain=True)
        return st


@hookimpl
def vistad_register_outputs():
    return [FlakyOutput]


@hookimpl
def vistad_register_actuations():
    return [RaisingStepper, GatedStepper]


@hookimpl
def vistad_register_localizers():
    return [UncertainLine]


class SlowStepper(StepperActuation):
    """The fake stepper whose planning takes ``delay_ms`` (on the injected SkewClock) whenever it
    makes a command: well under the actuation deadline (0.33 s), far over the 33 ms budget."""

    name = "slowstepper"

    @dataclass(frozen=True)
    class Options:
        frequency_hz: float = 5.0
        delay_ms: float = 250.0

    def __init__(self, options, ctx) -> None:
        super().__init__(options, ctx)
        self.ctx = ctx

    def on_state(self, state, now):
        cmd = super().on_state(state, now)
        if cmd is not None:
            self.ctx.shared["skew_clock"].skew_s += self.o.delay_ms / 1000.0
        return cmd


@hookimpl(specname="vistad_register_actuations")
def _more_actuations():
    return [SlowStepper]


class NaNTimeLine(LineLocalizer):
    """The line localizer with a bug: its states carry t = NaN (everything else is right)."""

    name = "nantimeline"

    def update(self, frame_seq, t, candidates):
        import dataclasses
        st = super().update(frame_seq, t, candidates)
        return None if st is None else dataclasses.replace(st, t=float("nan"))


@hookimpl(specname="vistad_register_localizers")
def _more_localizers():
    return [NaNTimeLine]


class MalformedStepper(StepperActuation):
    """A stepper whose commands have a 2-vector position (a plugin bug, not a wrong type)."""

    name = "malformedstepper"

    def on_state(self, state, now):
        import dataclasses
        cmd = super().on_state(state, now)
        if cmd is not None and cmd.seq >= 2:
            cmd = dataclasses.replace(cmd, position_mm=cmd.position_mm[:2])
        return cmd


class HintRaisingLine(LineLocalizer):
    """The line localizer whose hint() raises after a few frames (a plugin bug)."""

    name = "hintraisingline"

    def hint(self, t):
        if self.last is not None and self.last.seq >= 20:
            raise ZeroDivisionError("hint bug")
        return None


@hookimpl(specname="vistad_register_actuations")
def _even_more_actuations():
    return [MalformedStepper]


@hookimpl(specname="vistad_register_localizers")
def _even_more_localizers():
    return [HintRaisingLine]


class BadStatsOutput(FlakyOutput):
    """An output whose stats() has a bug; records whether it was closed."""

    name = "badstats"
    closed = []

    @dataclass(frozen=True)
    class Options:
        fail_from: int = 10**9
        fail_start: bool = False

    def stats(self):
        return ["not", "a", "mapping"]

    async def close(self):
        BadStatsOutput.closed.append(True)


@hookimpl(specname="vistad_register_outputs")
def _more_outputs():
    return [BadStatsOutput]


from tests.core.fakes import FakeRotor  # noqa: E402


class BadHoldRotor(FakeRotor):
    """A rotor whose hold() fails (the drive does not answer the quick stop): it keeps spinning."""

    name = "badholdrotor"

    def hold(self, reason):
        raise OSError(110, "quick stop not acknowledged")


@hookimpl(specname="vistad_register_rotors")
def _more_rotors():
    return [BadHoldRotor]


from vistad.plugins.actuation.rotation import RotationActuation  # noqa: E402


class GatedRotation(RotationActuation):
    """The built-in rotation actuation whose on_state blocks after computing a command (a slow
    plan), once GATE['armed'] is set."""

    name = "gatedrotation"

    def on_state(self, state, now):
        cmd = super().on_state(state, now)
        if GATE["armed"] and cmd is not None:
            GATE["armed"] = False
            GATE["enter"].set()
            GATE["release"].wait(10.0)
        return cmd


@hookimpl(specname="vistad_register_actuations")
def _gated_rotation():
    return [GatedRotation]


NEVER = threading.Event()  # never set: a detector call that never returns


class HangDetector(ArgminDetector):
    """A detector that blocks for good from its Nth call (a C call that never returns), not
    the fault wrapper (which shutdown releases)."""

    name = "hangdet"

    @dataclass(frozen=True)
    class Options:
        hang_from: int = 20

    def detect(self, image, hint):
        self.calls += 1
        if self.calls >= self.o.hang_from:
            NEVER.wait()
        idx = int(np.argmin(image))
        v, u = divmod(idx, image.shape[1])
        return [] if image[v, u] > 100 else [Detection(float(u), float(v), 0.9)]


@hookimpl(specname="vistad_register_detectors")
def _hang_detectors():
    return [HangDetector]
