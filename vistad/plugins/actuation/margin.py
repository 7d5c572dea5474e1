"""Rotation plus the paper's translational stall margin (VISTA step 8).

Drives exactly like ``rotation``. In addition, while driving (rotating, not paused, goal not yet
reached) it watches the arc-length progress toward the goal over a sliding window of
``stall_window_s`` (on the states' acquisition times). Progress below ``stall_progress_mm`` over
a full window is a **stall**: the magnet is shifted ``shift_mm`` (25 mm: magnet centre to edge)
along the intended direction of travel, t_i * sense, so its gradient pulls the robot forward.
The spin axis is recomputed for the shifted magnet, Omega = spin_axis_for(robot - magnet, t_i),
so the field at the robot still rotates about t_i (reason ``stall_margin``, ``margin_mm`` =
``shift_mm``).

The shift is undone (back to the actuator milestone pose, reason ``margin_released``) once
progress resumes: the milestone index changes, or the robot advanced at least
``stall_progress_mm`` over the window that followed the shift. A shift that did not restore
progress within its window is a failed attempt: the magnet returns to the milestone pose
(reason ``margin_retry``) and a new stall may shift it again. After ``max_attempts`` failed
attempts in one stall episode (an episode ends when the robot gets past the milestone where it
stalled, or progresses over a full window; a milestone lost against the leg's sense during an
episode is a failed attempt, not progress: a robot pushed back is held) the strategy reports a HOLD fault, issues a
command that stops rotation (the arm stays where it is, reason ``stalled``) and pauses;
``resume`` starts afresh from the milestone pose.

Progress is measured on ``NavState.s_mm``: a localizer that reports a piecewise-constant s
(only the milestone's s) makes any milestone cell that takes longer than the window look like
a stall, which then costs a shift but no harm.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from vistad.hookspecs import hookimpl
from vistad.plugins.actuation.base import Phase, Target, aimed_target
from vistad.plugins.actuation.rotation import RotationActuation
from vistad.types import Fault, FaultLevel, MagnetCommand, NavState

log = structlog.get_logger(__name__)

# the setback rule's median window (s): ~9 states at 30 fps, so one outlier frame is outvoted;
# short against the push-backs it catches (5-12 mm/s: 0.3 s is 1.5-3.6 mm of s)
SETBACK_MEDIAN_S = 0.3


class MarginActuation(RotationActuation):
    """Event-driven rotation with the 25 mm translational margin on stalls."""

    name = "margin"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options(RotationActuation.Options):
        """The ``[actuation.margin]`` table: the shared actuation options plus stall handling."""

        shift_mm: float = field(default=25.0, metadata={"min": 0.0, "max": 60.0, "help": "magnet shift along the direction of travel on a stall (mm)"})
        stall_progress_mm: float = field(default=1.0, metadata={"min": 0.0, "help": "progress toward the goal below this over the window is a stall (mm)"})
        stall_window_s: float = field(default=2.0, metadata={"min": 0.05, "help": "window over which progress is measured (s)"})
        max_attempts: int = field(default=3, metadata={"min": 1, "help": "failed margin attempts in one stall before a HOLD fault"})
        max_setback_mm: float = field(default=30.0, metadata={"min": 1.0, "max": 60.0, "help": "a robot that has lost more than this (mm of s, median of 0.3 s) from the farthest point it reached in the current leg is a HOLD (pushed back down the vessel: never chased pose by pose); the largest setback over 90 helix, sinusoid and flow bench runs: 4.8 mm (docs/placement.md); at most 60 (12x that: larger would switch the rule off)"})

    @classmethod
    def commanded_poses(cls, options: "MarginActuation.Options", twin: Any, config: Any) -> list:
        """Each milestone's actuator pose and its ``shift_mm`` stall shift (and the release
        back), both senses (vistad.protocols.DeclaresPoses)."""
        from vistad.cell.check import plan_poses

        return plan_poses(twin, options, float(options.shift_mm))

    def __init__(self, options: "MarginActuation.Options", ctx) -> None:
        super().__init__(options, ctx)
        self.options: MarginActuation.Options = options
        self.stalls = 0             # stall episodes begun
        self.margin_shifts = 0      # shift commands issued
        self.failed_attempts = 0    # shifts that did not restore progress
        self._history: deque[tuple[float, float]] = deque()   # (t, s_mm) of fresh states
        self._shift: Target | None = None
        self._shift_t = 0.0
        self._shift_s_mm = 0.0
        self._attempts = 0          # failed attempts in the current episode
        self._episode_at: int | None = None   # milestone where the current stall episode began
        self._best_progress_mm: float | None = None   # the farthest s * sense reached in this leg (mm)
        self.max_setback_mm = 0.0   # the largest setback seen (mm of s, against a leg's sense)
        # rev16c F1: set by the strategy's own HOLD (setback, stall); only the resume after it
        # (the operator's: the daemon never resumes past a sticky actuation HOLD) counts afresh
        self._strategy_held = False
        self._s_recent: deque[tuple[float, float, bool]] = deque()   # (t, s_mm, sure) for the setback (F3)

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "margin_shifts": self.margin_shifts, "stalls": self.stalls,
                "failed_attempts": self.failed_attempts, "max_setback_mm": round(self.max_setback_mm, 3)}

    # -- hooks ------------------------------------------------------------------------------
    def _reset_progress(self, state: NavState, resumed: bool = False) -> None:
        # rev16c F1: a resume is also the daemon's AUTOMATIC one (an auto-clearing HOLD, e.g. a
        # stale detection, went away): it must not wipe the leg's farthest point or the stall
        # episode, or a robot pushed back while detections drop out is chased down the vessel.
        # Only a new leg, or the (operator's) resume after this strategy's own HOLD, counts afresh.
        keep = resumed and not self._strategy_held
        self._strategy_held = False
        self._shift_was, self._shift = self._shift, None   # the resume drives the milestone pose, not a shift
        self._history.clear()             # the window restarts: no progress while held is no stall
        self._history.append((state.t, state.s_mm))
        self._s_recent.clear()            # the leg's (or the resume's) first states start the median
        if keep and self._shift_was is not None and self._leg_sense is not None:
            # a stall shift the HOLD interrupted: judged as at its window's end (else frequent
            # automatic resumes would restart the episode's attempts for ever)
            progress = (state.s_mm - self._shift_s_mm) * int(self._leg_sense)
            if progress >= self.options.stall_progress_mm:
                self._end_episode(state, "progress after shift")
            else:
                self.failed_attempts += 1
                self._attempts += 1
                log.warning("margin_attempt_failed", milestone=self._milestone, attempt=self._attempts,
                            why=f"interrupted by a HOLD after {progress:.3f} mm progress", frame_seq=state.seq)
        if keep:
            log.info("progress_kept", why="resume within the leg", best_progress_mm=self._best_progress_mm,
                     attempts=self._attempts, frame_seq=state.seq)
            return
        self._attempts = 0
        self._episode_at = None
        self._best_progress_mm = None   # a new leg, the resume after a setback/stall HOLD: counts from here

    def _setback(self, state: NavState, now: float) -> MagnetCommand | None | bool:
        """rev16 F3: the robot's loss (mm of s, against the leg's sense) from the farthest point
        it reached in this leg; beyond ``max_setback_mm`` a HOLD (its command, or None), else
        False. A robot pushed back down the vessel is held, not followed down it; ``resume``
        (the operator's) counts afresh from where the robot is then."""
        if self._leg_sense is None:
            return False
        # rev16c F3: from the median s of the last SETBACK_MEDIAN_S of states, so that one
        # mis-localised frame (ahead or behind) neither sets the farthest point nor is a setback;
        # the farthest point only from states the localizer is sure of (not uncertain/ambiguous)
        sure = not (state.uncertain or state.ambiguous)
        rec = self._s_recent
        rec.append((float(state.t), float(state.s_mm), sure))
        while rec and rec[0][0] < float(state.t) - SETBACK_MEDIAN_S:
            rec.popleft()
        sense = int(self._leg_sense)
        p = float(np.median([x[1] for x in rec])) * sense
        ps = [x[1] for x in rec if x[2]]
        if ps:
            p_sure = float(np.median(ps)) * sense
            if self._best_progress_mm is None or p_sure > self._best_progress_mm:
                self._best_progress_mm = p_sure
        if self._best_progress_mm is None or p >= self._best_progress_mm:
            return False
        lost = self._best_progress_mm - p
        self.max_setback_mm = max(self.max_setback_mm, lost)
        if lost <= self.options.max_setback_mm:
            return False
        best_s = self._best_progress_mm * int(self._leg_sense)
        reason = (f"robot pushed back: s = {p * sense:.1f} mm (median of {SETBACK_MEDIAN_S:g} s) is {lost:.1f} mm behind the farthest point of this leg "
                  f"(s = {best_s:.1f} mm; max_setback_mm {self.options.max_setback_mm:g})")
        log.error("setback_hold", s_mm=round(float(state.s_mm), 3), best_s_mm=round(best_s, 3), lost_mm=round(lost, 3),
                  frame_seq=state.seq)
        self.ctx.report_fault(Fault(source=f"actuation.{self.name}", reason=reason, level=FaultLevel.HOLD, t=float(now),
                                    detail={"s_mm": float(state.s_mm), "best_s_mm": best_s, "lost_mm": lost}))
        self.phase = Phase.PAUSED
        self._strategy_held = True
        return self._held_for_setback(state, now)

    def _held_for_setback(self, state: NavState, now: float) -> MagnetCommand | None:
        """The HOLD's command: rotation off where the arm is (planned also drops a route under way)."""
        return self._halt(state, now, "pushed_back")

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if self._milestone is None:
            return self._begin(state, now, "start")
        held = self._setback(state, now)
        if held is not False:
            return held
        if self._episode_at is not None and self._attempts >= self.options.max_attempts:
            return self._give_up(state, now)   # the last attempt was one a HOLD interrupted (F1)
        sense = int(self._leg_sense)
        if state.milestone != self._milestone:
            shifted = self._shift is not None
            if (state.milestone - self._milestone) * sense < 0 and self._episode_at is not None:
                # rev16 F3: a milestone lost against the leg's sense during a stall episode is not
                # progress: it is a failed attempt (a robot pushed back is HELD after max_attempts,
                # the arm does not follow it back down the vessel)
                held = self._count_failed(state, now, "pushed back a milestone")
                if held is not False:
                    return held
            self._shift = None   # the new milestone's pose replaces any shift
            if self._episode_at is not None and (state.milestone - self._episode_at) * sense > 0:
                self._end_episode(state, "milestone advanced")
            if shifted:
                self._history.clear()   # the window restarts at the released pose
            self._record(state)
            return self._milestone_event(state, now, "margin_released" if shifted else "milestone")
        self._record(state)
        if self._shift is None:
            progress = self._window_progress(state)
            if progress is None:
                return None
            if progress < self.options.stall_progress_mm:
                return self._shift_magnet(state, now, progress)
            if self._episode_at is not None:
                self._end_episode(state, "progress over the window")
            return None
        if state.t - self._shift_t < self.options.stall_window_s:
            return None
        progress = (state.s_mm - self._shift_s_mm) * sense
        if progress >= self.options.stall_progress_mm:
            self._end_episode(state, "progress after shift")
            return self._release(state, now, "margin_released")
        held = self._count_failed(state, now, f"{progress:.3f} mm progress after the shift")
        if held is not False:
            return held
        return self._release(state, now, "margin_retry")

    def _count_failed(self, state: NavState, now: float, why: str) -> MagnetCommand | None | bool:
        """One failed attempt of the stall episode: the HOLD's command (or None) after
        ``max_attempts``, else False (go on)."""
        self.failed_attempts += 1
        self._attempts += 1
        log.warning("margin_attempt_failed", milestone=self._milestone, attempt=self._attempts, why=why, frame_seq=state.seq)
        if self._attempts >= self.options.max_attempts:
            return self._give_up(state, now)
        return False

    # -- stall handling ---------------------------------------------------------------------
    def _record(self, state: NavState) -> None:
        """Append a sample; keep the newest sample at or before (t - window) as the reference."""
        h = self._history
        h.append((state.t, state.s_mm))
        t_ref = state.t - self.options.stall_window_s
        while len(h) >= 2 and h[1][0] <= t_ref:
            h.popleft()

    def _window_progress(self, state: NavState) -> float | None:
        """Progress toward the goal (mm) over the last window; None before a full window."""
        t0, s0 = self._history[0]
        if t0 > state.t - self.options.stall_window_s:
            return None
        return (state.s_mm - s0) * int(self._leg_sense)

    def _shift_magnet(self, state: NavState, now: float, progress_mm: float) -> MagnetCommand:
        i = self._milestone
        assert i is not None and self._leg_sense is not None
        base = self._pose(i, state, self._leg_sense)   # the strategy's pose (planned: its stretch's)
        if self._episode_at is None:
            self._episode_at = i
            self.stalls += 1
        magnet = self._shifted(base.position_mm, np.asarray(state.position_mm, dtype=float), base.field_axis, int(self._leg_sense))
        self._shift = aimed_target(np.asarray(state.position_mm), magnet, base.field_axis,
                                   like_spin_axis=base.spin_axis, margin_mm=self.options.shift_mm)
        self._shift_t = state.t
        self._shift_s_mm = state.s_mm
        self.margin_shifts += 1
        log.info("stall_detected", milestone=i, attempt=self._attempts + 1, progress_mm=round(progress_mm, 3),
                 window_s=self.options.stall_window_s, shift_mm=self.options.shift_mm, frame_seq=state.seq)
        return self._issue(self._shift, state, now, self._leg_sense, True, "stall_margin")

    def _shifted(self, magnet_mm: np.ndarray, robot_mm: np.ndarray, field_axis: np.ndarray, sense: int) -> np.ndarray:
        """The stall shift: ``shift_mm`` along the direction of travel (twin mm)."""
        return np.asarray(magnet_mm, dtype=float) + self.options.shift_mm * sense * np.asarray(field_axis, dtype=float)

    def _release(self, state: NavState, now: float, reason: str) -> MagnetCommand:
        self._shift = None
        self._history.clear()
        self._history.append((state.t, state.s_mm))
        assert self._milestone is not None and self._leg_sense is not None
        return self._issue(self._pose(self._milestone, state, self._leg_sense), state, now, self._leg_sense, True, reason)

    def _end_episode(self, state: NavState, why: str) -> None:
        log.info("stall_cleared", milestone=self._milestone, stalled_at=self._episode_at,
                 failed_attempts=self._attempts, why=why, frame_seq=state.seq)
        self._episode_at = None
        self._attempts = 0

    def _give_up(self, state: NavState, now: float) -> MagnetCommand | None:
        i = self._milestone
        reason = f"stalled: no progress after {self._attempts} margin attempts at milestone {i}"
        log.error("stall_hold", milestone=i, attempts=self._attempts, frame_seq=state.seq)
        self.ctx.report_fault(Fault(source="actuation.margin", reason=reason, level=FaultLevel.HOLD, t=float(now),
                                    detail={"milestone": i, "attempts": self._attempts, "s_mm": state.s_mm}))
        # Held, not finished: the operator may resume once the cause is cleared.
        self.phase = Phase.PAUSED
        self._strategy_held = True
        return self._halt(state, now, "stalled")


@hookimpl
def vistad_register_actuations():
    return [MarginActuation]
