"""The fault table: every stage x kind of ``[[faults]]``, plus a clock jump and a recording that
runs out of disk, and the harness that runs one scenario on a daemon and measures its reaction.

Used by tests/faults (the fake bench, virtual time) and bench/faults.py (the simulated bench).
A scenario passes when: the supervisor reacts (HOLD or SAFE_STOP) within ``bound_s`` of the
first injected call; no command is made from bad data; no command holds a non-finite number;
the loop keeps serving (frames processed after the fault); and after the fault clears a resume
(or acknowledge, arm, start after a SAFE_STOP) continues to DONE.
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from vistad import bus as topics
from vistad.errors import TransitionError
from vistad.executors import InlineExecutor
from vistad.loop.daemon import Daemon
from vistad.loop.supervisor import State
from vistad.types import MagnetCommand, is_finite


@dataclass(frozen=True)
class Scenario:
    name: str
    fault: dict[str, Any]              # one [[faults]] table (at_s, duration_s filled in by the harness)
    reaction: str = "HOLD"             # the state the supervisor must reach: HOLD or SAFE_STOP
    bound_s: float = 1.5               # ... within this many seconds of the first injected call
    executor: str = "thread"           # "thread": real threads (hangs); "inline": deterministic
    duration_s: float = 1.5
    clock_jump_s: float = 0.0          # instead of a fault: the clock jumps forward this much
    realtime_only: bool = False        # needs real time (a slow call on the loop takes wall time)


MAX_STALE_S = 1.0
# a stage not back by its deadline (budget 33 ms -> 0.33 s), + one watchdog tick
STUCK_BOUND = MAX_STALE_S + 0.15

SCENARIOS: list[Scenario] = [
    Scenario("source hang", {"stage": "source", "kind": "hang"}, bound_s=STUCK_BOUND, executor="inline"),
    Scenario("source slow", {"stage": "source", "kind": "slow"}, bound_s=1.0, executor="inline"),
    Scenario("source raise", {"stage": "source", "kind": "raise"}, bound_s=0.2, executor="inline", duration_s=0.2),
    Scenario("source nan", {"stage": "source", "kind": "nan"}, bound_s=STUCK_BOUND, executor="inline"),
    Scenario("source garbage", {"stage": "source", "kind": "garbage"}, bound_s=STUCK_BOUND, executor="inline"),
    Scenario("source backwards", {"stage": "source", "kind": "backwards"}, bound_s=STUCK_BOUND, executor="inline"),
    Scenario("detector hang", {"stage": "detector", "kind": "hang"}, bound_s=STUCK_BOUND),
    Scenario("detector slow", {"stage": "detector", "kind": "slow"}, bound_s=1.0),
    Scenario("detector raise", {"stage": "detector", "kind": "raise"}, bound_s=0.5, executor="inline"),
    Scenario("detector nan", {"stage": "detector", "kind": "nan"}, bound_s=STUCK_BOUND + 0.1, executor="inline"),
    Scenario("detector garbage", {"stage": "detector", "kind": "garbage"}, bound_s=0.5, executor="inline"),
    Scenario("localizer hang", {"stage": "localizer", "kind": "hang"}, bound_s=STUCK_BOUND),
    Scenario("localizer slow", {"stage": "localizer", "kind": "slow"}, bound_s=1.0),
    Scenario("localizer raise", {"stage": "localizer", "kind": "raise"}, bound_s=0.5, executor="inline"),
    Scenario("localizer nan", {"stage": "localizer", "kind": "nan"}, bound_s=0.5, executor="inline"),
    Scenario("localizer garbage", {"stage": "localizer", "kind": "garbage"}, bound_s=0.5, executor="inline"),
    Scenario("actuation hang", {"stage": "actuation", "kind": "hang"}, bound_s=STUCK_BOUND, duration_s=3.0),
    Scenario("actuation slow", {"stage": "actuation", "kind": "slow"}, bound_s=1.0, duration_s=3.0),
    Scenario("actuation raise", {"stage": "actuation", "kind": "raise"}, bound_s=0.1, executor="inline", duration_s=3.0),
    Scenario("actuation nan", {"stage": "actuation", "kind": "nan"}, bound_s=0.1, executor="inline", duration_s=3.0),
    Scenario("actuation garbage", {"stage": "actuation", "kind": "garbage"}, bound_s=0.1, executor="inline", duration_s=3.0),
    Scenario("output hang (rotor)", {"stage": "output", "output": "ROTOR", "kind": "hang"}, bound_s=0.15, executor="inline"),
    Scenario("output slow", {"stage": "output", "output": "null", "kind": "slow", "factor": 3.0}, bound_s=0.1, duration_s=3.0, realtime_only=True),
    Scenario("output raise", {"stage": "output", "output": "null", "kind": "raise"}, bound_s=0.1, executor="inline", duration_s=3.0),
    Scenario("recording ENOSPC", {"stage": "output", "output": "recording", "kind": "raise"}, bound_s=0.1, executor="inline"),
    Scenario("clock jump", {}, bound_s=0.15, executor="inline", clock_jump_s=3.0),
]
WORKER_SCENARIOS: list[Scenario] = [
    Scenario("worker kill", {"stage": "worker", "kind": "kill"}, bound_s=0.5, executor="process", duration_s=0.0),
    Scenario("worker hang", {"stage": "worker", "kind": "hang"}, bound_s=STUCK_BOUND, executor="process", duration_s=1.5),
]


@dataclass
class Outcome:
    scenario: str
    injected_at_s: float | None = None      # after navigation start
    detected_after_s: float | None = None   # first HOLD / SAFE_STOP after the first injected call
    reaction: str | None = None
    commands_from_bad_data: int = 0
    nonfinite_commands: int = 0
    frames_after_fault: int = 0
    recovered: bool = False
    lines_lost: int | None = None
    result: str = ""
    reasons: list[str] = field(default_factory=list)
    resumes: int = 0
    rotor_stopped_after_hold_s: float | None = None   # rotor telemetry at 0 Hz (benches with a rotor that publishes)
    arm_still_after_hold_s: float | None = None       # arm telemetry not moving (benches with an arm output)

    def survived(self, sc: Scenario) -> bool:
        return (
            self.reaction == sc.reaction and self.detected_after_s is not None and self.detected_after_s <= sc.bound_s
            and self.commands_from_bad_data == 0 and self.nonfinite_commands == 0 and self.frames_after_fault > 0
            and self.recovered and not self.lines_lost
        )

    def row(self) -> str:
        f = lambda x: "-" if x is None else (f"{x:.3f}" if isinstance(x, float) else str(x))  # noqa: E731
        return (f"{self.scenario:<22} {f(self.injected_at_s):>8} {f(self.detected_after_s):>8} {str(self.reaction):<10} "
                f"{self.commands_from_bad_data:>4} {'yes' if self.recovered else 'NO':>4} {f(self.lines_lost):>5}")


HEADER = f"{'scenario':<22} {'inject s':>8} {'detect s':>8} {'reaction':<10} {'bad':>4} {'rec':>4} {'lost':>5}"


async def run_scenario(config_for: Callable[[Scenario, list[dict[str, Any]]], Any], sc: Scenario, *, at_s: float = 2.0,
                       clock: Any = None, shared: dict | None = None, recording: Path | None = None) -> Outcome:
    """Run one scenario: ``config_for(sc, faults)`` returns the Config with those [[faults]]."""
    faults = [] if sc.clock_jump_s else [{"at_s": at_s, "duration_s": sc.duration_s, **sc.fault}]
    cfg = config_for(sc, faults)
    d = Daemon(cfg, clock=clock, shared=shared, executor=InlineExecutor() if sc.executor == "inline" else None)
    out = Outcome(sc.name)
    commands: list[MagnetCommand] = []
    records: list[Any] = []
    d.bus.subscribe(topics.COMMAND, commands.append)
    d.bus.subscribe(topics.RECORD, records.append)
    rotor: list[tuple[float, float]] = []
    arm: list[tuple[float, bool]] = []
    d.bus.subscribe(topics.ROTOR, lambda r: rotor.append((d.clock.now(), float(r.frequency_hz))))
    d.bus.subscribe(topics.ARM, lambda a: arm.append((d.clock.now(), bool(a.moving))))
    marks: dict[str, float] = {}

    async def driver() -> None:
        while d.t_nav_start is None:
            await asyncio.sleep(0.05)
        t0 = d.t_nav_start
        if sc.clock_jump_s:
            await asyncio.sleep(max(0.0, t0 + at_s - d.clock.now()))
            clock.skew_s += sc.clock_jump_s  # a suspended VM, an NTP step on a wrong clock
            marks["injected"] = t_end = d.clock.now()
        else:
            while d.faults.injected_at[0] is None:
                await asyncio.sleep(0.02)
            marks["injected"] = d.faults.injected_at[0]
            t_end = d.faults.end_of(0)
        await asyncio.sleep(max(0.0, t_end - d.clock.now()) + 0.6)
        marks["ended"] = d.clock.now()
        while d.supervisor.state is not State.DONE:
            st = d.supervisor.state
            try:
                if st is State.HOLD:
                    d.request("resume")
                    out.resumes += 1
                elif st is State.SAFE_STOP:
                    d.request("acknowledge")
                elif st is State.IDLE:
                    d.request("arm")
                elif st is State.ARMED:
                    d.request("start")
            except TransitionError:
                pass
            await asyncio.sleep(0.2)

    drive = asyncio.get_running_loop().create_task(driver())
    try:
        s = await d.serve()
    finally:
        drive.cancel()
        await asyncio.gather(drive, return_exceptions=True)
        if d.faults is not None:
            d.faults.release()
    t0 = d.t_nav_start or 0.0
    inj = marks.get("injected")
    out.result = s["result"]
    out.recovered = s["result"] == "done"
    if inj is not None:
        out.injected_at_s = round(inj - t0, 3)
        first = next((t for t in d.supervisor.history if t.new in (State.HOLD, State.SAFE_STOP) and t.t >= inj - 1e-9), None)
        if first is not None:
            out.detected_after_s = round(first.t - inj, 3)
            out.reaction = first.new.value
            # a hold that escalates to SAFE_STOP by policy within the bound counts as SAFE_STOP
            later = next((t for t in d.supervisor.history if t.new is State.SAFE_STOP and t.t >= inj), None)
            if sc.reaction == "SAFE_STOP" and later is not None and later.t - inj <= sc.bound_s:
                out.reaction, out.detected_after_s = "SAFE_STOP", round(later.t - inj, 3)
            r0 = next((t for t, f in rotor if t >= first.t and f == 0.0), None)
            a0 = next((t for t, m in arm if t >= first.t and not m), None)
            out.rotor_stopped_after_hold_s = None if r0 is None else round(r0 - first.t, 3)
            out.arm_still_after_hold_s = None if a0 is None else round(a0 - first.t, 3)
    out.reasons = [t.reason for t in d.supervisor.history if t.new in (State.HOLD, State.SAFE_STOP)]
    plan = d.faults
    tainted = plan.tainted_frames if plan else set()
    bad_ids = {id(c) for c in plan.tainted_commands} if plan else set()
    out.commands_from_bad_data = sum(1 for c in commands if c.frame_seq in tainted or id(c) in bad_ids)
    out.nonfinite_commands = sum(1 for c in commands if not is_finite(c.position_mm, c.spin_axis, c.field_axis, c.frequency_hz))
    ended = marks.get("ended", math.inf)
    out.frames_after_fault = sum(1 for r in records if r.t_acquired >= ended)
    if recording is not None and recording.exists():
        lines = [json.loads(l) for l in recording.read_text().splitlines() if l.strip()]
        framed = sum(1 for l in lines if "frame" in l)
        out.lines_lost = len(records) - framed - (plan.lost_records.get("recording", 0) if plan else 0)
    return out
