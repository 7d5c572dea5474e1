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
              of travel ahead, reaches the next milestone midpoint in the direction of travel:
              the milestone change (an actuation event) is about to happen and must be SEEN;
``goal``      the predicted s is within ``near_goal_mm`` of the end of the vessel being driven to;
``stall``     rotating but the measured speed has stayed under ``stall_speed_mm_s`` for
              ``stall_after_s``: pulses at ``stall_hz`` so the stall (and the margin's effect)
              are measured.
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
from vistad.types import MagnetCommand, NavState

log = structlog.get_logger(__name__)

NOT_DRIVING = frozenset({"IDLE", "ARMED", "HOLD"})  # with the beam on (PAUSED, SAFE_STOP: off)
REASONS = ("acquire", "retry", "recovery", "command", "floor", "uncertainty", "event", "goal", "stall")


class AdaptiveImaging:
    """Prediction-driven pulse gating on a twin-constrained, predicting localizer (kalman)."""

    name = "adaptive"
    kind = "imaging"
    requires_prediction: ClassVar[bool] = True
    requires_pulse_requests: ClassVar[bool] = True

    @dataclass(frozen=True)
    class Options:
        floor_hz: float = field(default=2.5, metadata={"min": 0.2, "help": "pulses per second at least, while navigating (1/floor_hz must stay well under navigation.max_stale_s)"})
        idle_hz: float = field(default=2.0, metadata={"min": 0.0, "help": "pulses per second while IDLE, ARMED or in a HOLD that images can clear (none while PAUSED, SAFE_STOP or a HOLD that waits for resume)"})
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
        for key in ("floor_hz", "stall_hz"):
            v = getattr(o, key)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"[imaging.adaptive] {key} = {v!r}, expected a positive number")
        self.options = o
        self.ctx = ctx
        ms = np.asarray(ctx.twin.milestone_s_mm, dtype=float)
        self._mids = [float(x) for x in 0.5 * (ms[:-1] + ms[1:])]
        self._length_mm = float(ctx.twin.length_mm)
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
        self.beam = Beam(ctx.bus, self._on_mode)
        self._unsubscribe = [
            ctx.bus.subscribe(topics.STATE, self._on_state),
            ctx.bus.subscribe(topics.COMMAND, self._on_command),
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
        if abs(state.speed_mm_s) < self.options.stall_speed_mm_s and state.detection is not None:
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
        reason = self._reason(t)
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
            return "floor" if o.idle_hz > 0 and since >= 1.0 / o.idle_hz - 1e-9 else None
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
        if not (math.isfinite(s_p) and math.isfinite(std)) or std > o.sigma_mm:
            return "uncertainty"
        sense = self._sense or (1 if st.speed_mm_s >= 0 else -1)
        reach = o.event_sigma * std + o.event_lead_mm + abs(st.speed_mm_s) * self._period_s
        i = st.milestone
        assert i is not None
        if sense > 0 and i < len(self._mids) and s_p + reach >= self._mids[i]:
            return "event"
        if sense < 0 and i > 0 and s_p - reach <= self._mids[i - 1]:
            return "event"
        goal_s = self._length_mm if sense > 0 else 0.0
        if abs(goal_s - s_p) <= o.near_goal_mm:
            return "goal"
        if self._rotating and self._slow_since is not None and st.t - self._slow_since >= o.stall_after_s:
            if since >= 1.0 / o.stall_hz - 1e-9:
                return "stall"
        return None

    def max_interval_s(self) -> float:
        return 1.0 / self.options.floor_hz

    def stats(self) -> dict[str, Any]:
        return {"pulses_fired": self.fired, "pulses_skipped": self.skipped, "beam_off": self.beam_off, "by_reason": dict(self.by_reason)}


@hookimpl
def vistad_register_imaging() -> list[type]:
    return [AdaptiveImaging]
