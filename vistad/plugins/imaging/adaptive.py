"""``[imaging] use = "adaptive"``: an X-ray pulse only when the navigation state needs one.

At each pulse opportunity of the source (its configured rate, e.g. 15 p/s) the policy fires
when any of these holds, in this order (the first one names the pulse in the stats):

``acquire``   the localizer is not initialized, uncertain or ambiguous;
``retry``     the last pulse gave no measured state (dropped frame, no detection);
``recovery``  within ``full_rate_after_resume_s`` of entering NAVIGATING (start, resume, a HOLD
              that cleared) or ``full_rate_after_reverse_s`` of a reversal;
``command``   one of the ``after_command_pulses`` opportunities after a command (its response);
``floor``     ``1 / floor_hz`` since the last pulse (navigating) or ``1 / idle_hz`` (IDLE, ARMED
              and a HOLD that images can clear: keeps a fresh state for a start);
``uncertainty`` the predicted sigma_s at the opportunity exceeds ``sigma_mm``;
``event``     the predicted s, pushed ``event_sigma`` sigmas + ``event_lead_mm`` + one period
              of travel ahead, reaches a neighbouring milestone midpoint in the direction of the
              PREDICTED motion (both midpoints while the robot barely moves): the milestone
              change (an actuation event) is about to happen and must be SEEN, also when the
              flow pushes the robot back against the commanded sense;
``goal``      the predicted s is within ``near_goal_mm`` of the goal milestone of the current leg
              (topic ``goal``, the actuation's declared ``goal``; the end of the vessel in the
              commanded sense when the actuation declares none);
``stall``     rotating but the measured progress in the commanded sense (signed speed x sense)
              has stayed under ``stall_speed_mm_s`` for ``stall_after_s``: pulses at ``stall_hz``
              so the stall (and the margin's effect) are measured.

Any doubt fires: a non-finite number in the decision (prediction, sigma, speed) is
``uncertainty``, and an exception anywhere in the decision fires too (``fault``) and is reported
once as an ``imaging`` fault (WARN), never left to reach the source's frame loop.
Before all of these, the beam (:mod:`.beam`): nothing fires while PAUSED, in SAFE_STOP, after
DONE or in a HOLD that waits for the operator's resume (counted as ``beam_off``); a resume after
that fires every opportunity (``recovery``) until its first fresh state has come.

Safety: this policy only chooses when to look. The localizer still updates only on images
and the actuation acts only on measured states, so a pulse that does not come (dropped) leaves
the state stale and the supervisor HOLDs as with fixed imaging — never a command from a
prediction. The predictor is the localizer's declared ``predict(t) -> (s_mm, std_mm)``.

Inputs come sideways over the bus (latest NavState, each dispatched MagnetCommand, each
supervisor state), so the policy needs no call from the frame path; ``fire(t)`` runs on the
event loop inside the source's pulse schedule and costs a few microseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import structlog

from vistad import bus as topics
from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.imaging.beam import Beam
from vistad.protocols import PluginContext, Predictor
from vistad.types import Fault, FaultLevel, MagnetCommand, NavState

log = structlog.get_logger(__name__)

NOT_DRIVING = frozenset({"IDLE", "ARMED", "HOLD"})  # with the beam on (PAUSED, SAFE_STOP: off)
REASONS = ("acquire", "retry", "recovery", "command", "floor", "uncertainty", "event", "goal", "stall", "fault")


class AdaptiveImaging:
    """Prediction-driven pulse gating on a twin-constrained, predicting localizer (kalman)."""

    name = "adaptive"
    kind = "imaging"
    requires_prediction: ClassVar[bool] = True
    requires_pulse_requests: ClassVar[bool] = True

    @dataclass(frozen=True)
    class Options:
        floor_hz: float = field(default=2.5, metadata={"min": 0.2, "help": "pulses per second at least, while navigating (1/floor_hz must stay well under navigation.max_stale_s)"})
        idle_hz: float = field(default=2.0, metadata={"min": 0.2, "help": "pulses per second while IDLE, ARMED or in a HOLD that images can clear, to keep the state fresh for a start or resume (1/idle_hz must stay well under navigation.max_stale_s; none while PAUSED, SAFE_STOP or a HOLD that waits for resume)"})
        sigma_mm: float = field(default=1.0, metadata={"min": 0.0, "help": "fire when the predicted sigma of s exceeds this (mm)"})
        event_sigma: float = field(default=1.0, metadata={"min": 0.0, "help": "an expected milestone change: sigmas of s added ahead of the prediction"})
        event_lead_mm: float = field(default=0.0, metadata={"min": 0.0, "help": "an expected milestone change: distance added ahead of the prediction (mm)"})
        after_command_pulses: int = field(default=1, metadata={"min": 0, "help": "opportunities fired right after each command, to see its response"})
        full_rate_after_resume_s: float = field(default=1.0, metadata={"min": 0.0, "help": "every opportunity fires this long after start, resume or a cleared HOLD (s)"})
        full_rate_after_reverse_s: float = field(default=1.0, metadata={"min": 0.0, "help": "every opportunity fires this long after a reversal (s)"})
        near_goal_mm: float = field(default=5.0, metadata={"min": 0.0, "help": "every opportunity fires this close to the end being driven to (mm)"})
        stall_speed_mm_s: float = field(default=0.5, metadata={"min": 0.0, "help": "a stall is suspected below this measured speed while rotating (mm/s)"})
        stall_after_s: float = field(default=0.5, metadata={"min": 0.0, "help": "... for this long (s)"})
        stall_hz: float = field(default=7.5, metadata={"min": 0.1, "help": "pulses per second while a stall is suspected"})

    def __init__(self, options: "AdaptiveImaging.Options", ctx: PluginContext) -> None:
        if ctx.twin is None:
            raise InputError('[imaging] use = "adaptive" needs a twin (navigation.twin): it predicts milestone changes on it')
        o = options
        for key in ("floor_hz", "idle_hz", "stall_hz"):
            v = getattr(o, key)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"[imaging.adaptive] {key} = {v!r}, expected a positive number")
        self.options = o
        self.ctx = ctx
        ms = np.asarray(ctx.twin.milestone_s_mm, dtype=float)
        self._mids = [float(x) for x in 0.5 * (ms[:-1] + ms[1:])]
        self._length_mm = float(ctx.twin.length_mm)
        self._milestone_s = [float(x) for x in ms]
        self._goal_s: float | None = None    # s of the current leg's goal milestone (topic GOAL)
        self._predictor: Predictor | None = None
        self._state: NavState | None = None
        self._sense = 0                      # +1 / -1 from the last command, 0 before any
        self._rotating = False
        self._t_last_fire = -math.inf
        self._t_prev_opportunity: float | None = None
        self._period_s = 0.0                 # the source's pulse interval, learned from fire() calls
        self._awaiting: float | None = None  # time of a fired pulse whose measured state has not come
        self._full_until = -math.inf
        self._full_reason = "recovery"
        self._command_pulses = 0
        self._slow_since: float | None = None
        self.fired = 0
        self.skipped = 0
        self.beam_off = 0
        self.by_reason = {r: 0 for r in REASONS}
        self.errors = 0                      # decisions that raised (each fired, the first reported)
        self.beam = Beam(ctx.bus, self._on_mode)
        self._unsubscribe = [
            ctx.bus.subscribe(topics.STATE, self._on_state),
            ctx.bus.subscribe(topics.COMMAND, self._on_command),
            ctx.bus.subscribe(topics.GOAL, self._on_goal),
            self.beam.close,
        ]

    # -- wiring ------------------------------------------------------------------------------
    def bind(self, predictor: Predictor | None) -> None:
        if predictor is None:
            raise InputError('[imaging] use = "adaptive" needs a localizer that predicts (kalman)')
        self._predictor = predictor

    def close(self) -> None:
        for unsub in self._unsubscribe:
            unsub()
        self._unsubscribe = []

    # -- bus inputs (on the loop) -------------------------------------------------------------
    def _on_state(self, state: NavState) -> None:
        self._state = state
        if state.detection is not None and self._awaiting is not None and state.t >= self._awaiting - 1e-9:
            self._awaiting = None
        # progress in the commanded sense: a robot pushed backwards by the flow is stalled too
        progress = state.speed_mm_s * self._sense if self._sense else abs(state.speed_mm_s)
        if not progress >= self.options.stall_speed_mm_s and state.detection is not None:  # NaN: slow
            if self._slow_since is None:
                self._slow_since = state.t
        elif state.detection is not None:
            self._slow_since = None

    def _on_command(self, cmd: MagnetCommand) -> None:
        now = self.ctx.clock.now()
        sense = int(cmd.sense)
        if self._sense and sense != self._sense:
            self._full(now + self.options.full_rate_after_reverse_s, "recovery")
        self._sense = sense
        self._rotating = bool(cmd.rotating)
        self._command_pulses = self.options.after_command_pulses
        self._slow_since = None  # a new command: judge the response afresh

    def _on_goal(self, goal: Any) -> None:
        ok = isinstance(goal, (int, np.integer)) and not isinstance(goal, bool) and 0 <= goal < len(self._milestone_s)
        self._goal_s = self._milestone_s[int(goal)] if ok else None

    @property
    def _mode(self) -> str:
        return self.beam.mode

    def _on_mode(self, old: str, mode: str) -> None:
        if self._mode == "NAVIGATING" and old != "NAVIGATING":
            self._full(self.ctx.clock.now() + self.options.full_rate_after_resume_s, "recovery")
            self._slow_since = None
        if self._mode != "NAVIGATING":
            self._command_pulses = 0

    def _full(self, until: float, reason: str) -> None:
        if until > self._full_until:
            self._full_until, self._full_reason = until, reason

    # -- the decision ---------------------------------------------------------------------------
    def fire(self, t: float) -> bool:
        """At a pulse opportunity at clock time ``t``: fire (True) or skip (False)."""
        if self._t_prev_opportunity is not None and t > self._t_prev_opportunity:
            self._period_s = t - self._t_prev_opportunity
        self._t_prev_opportunity = t
        if not self.beam.on():
            self.skipped += 1
            self.beam_off += 1
            return False
        try:
            reason = self._reason(t)
        except Exception as e:  # a bug or a bad predictor must not reach the source: look instead
            reason = "fault"
            self.errors += 1
            if self.errors == 1:
                log.error("imaging_decision_failed", error=f"{type(e).__name__}: {e}")
                self.ctx.report_fault(Fault("imaging", f"adaptive imaging's decision raised {type(e).__name__}: {e}; "
                                            "firing every opportunity it fails", FaultLevel.WARN, t))
        if reason is None:
            self.skipped += 1
            return False
        self.fired += 1
        self.by_reason[reason] += 1
        self._t_last_fire = t
        self._awaiting = t
        if self._command_pulses > 0:
            self._command_pulses -= 1
        return True

    def _reason(self, t: float) -> str | None:
        o = self.options
        mode = self._mode
        if mode == "DONE":
            return None
        if self.beam.resuming is not None:
            return "recovery"  # the beam was off: the resume waits for this image
        st = self._state
        pred = self._predictor
        if st is None or not st.initialized or st.uncertain or st.ambiguous or pred is None:
            return "acquire"
        since = t - self._t_last_fire
        if self._awaiting is not None:
            return "retry"
        if mode in NOT_DRIVING:
            return "floor" if since >= 1.0 / o.idle_hz - 1e-9 else None
        if t < self._full_until:
            return self._full_reason
        if self._command_pulses > 0:
            return "command"
        if since >= 1.0 / o.floor_hz - 1e-9:
            return "floor"
        try:
            s_p, std = pred.predict(t)
        except RuntimeError:
            return "acquire"
        s_p, std, v = float(s_p), float(std), float(st.speed_mm_s)
        if not all(math.isfinite(x) for x in (s_p, std, v, st.s_mm, st.t)) or std > o.sigma_mm:
            return "uncertainty"  # NaN compares False everywhere below: doubt means look
        if st.s_std_mm is not None and not math.isfinite(st.s_std_mm):
            return "uncertainty"
        i = st.milestone
        if not isinstance(i, (int, np.integer)) or not 0 <= i <= len(self._mids):
            return "uncertainty"
        # the direction of the predicted motion, not the commanded sense (the flow may push the
        # robot back); barely moving: either neighbouring midpoint may be crossed next
        moved = s_p - st.s_mm
        slow = abs(v) < o.stall_speed_mm_s
        up = slow or (moved > 0 if moved != 0 else v > 0)
        down = slow or not up
        margin = o.event_sigma * std + o.event_lead_mm
        if up and i < len(self._mids) and s_p + margin + max(v, 0.0) * self._period_s >= self._mids[i]:
            return "event"
        if down and i > 0 and s_p - margin - max(-v, 0.0) * self._period_s <= self._mids[i - 1]:
            return "event"
        sense = self._sense or (1 if v >= 0 else -1)
        goal_s = self._goal_s if self._goal_s is not None else (self._length_mm if sense > 0 else 0.0)
        if abs(goal_s - s_p) <= o.near_goal_mm:
            return "goal"
        if self._rotating and self._slow_since is not None and st.t - self._slow_since >= o.stall_after_s:
            if since >= 1.0 / o.stall_hz - 1e-9:
                return "stall"
        return None

    def max_interval_s(self) -> float:
        """The longest gap while the beam is on: 1/floor_hz navigating, 1/idle_hz waiting for a
        start or resume (a state that goes stale there makes the start impossible)."""
        return max(1.0 / self.options.floor_hz, 1.0 / self.options.idle_hz)

    def stats(self) -> dict[str, Any]:
        return {"pulses_fired": self.fired, "pulses_skipped": self.skipped, "beam_off": self.beam_off,
                "by_reason": dict(self.by_reason), "errors": self.errors}


@hookimpl
def vistad_register_imaging() -> list[type]:
    return [AdaptiveImaging]
