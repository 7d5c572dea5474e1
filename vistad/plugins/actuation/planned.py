"""``planned``: the magnet follows a field-aware placement plan (:mod:`vistad.twin.plan`).

A plan is a few fixed magnet poses, each holding the field's rotation axis AT THE ROBOT within
the retention tolerance of the vessel tangent over a stretch of s. The arm moves only when the
robot leaves its pose's stretch: from pose j to j+1 once s passes the switch point s_j by the
plan's hysteresis (and back symmetrically), never on a milestone change alone. Milestone changes
still issue a command (no arm movement: the pose stays inside the deadband) so that legs, the
goal and the declared field axis (the tangent at the robot) stay current.

Everything else is ``margin``'s, reused by inheritance: the 25 mm stall shift along the
direction of travel from the current pose (spin re-aimed at the robot), its release and retry,
the HOLD after ``max_attempts``, pause/resume/reverse/goal and the return trip.

The plan comes from ``plan`` (a PLAN.json made by ``vistad twin plan`` for this twin; its
twin fingerprint must match) or, without it, is made at start-up from the twin, the config
file's ``[safety]`` band, workspace and ``max_step_mm``, and its ``[output.fri]`` cell
transform (``anchor = "base"``), which takes seconds (a helix: ~15 s on one core).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from vistad.errors import ConfigError, InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.actuation.base import Target
from vistad.plugins.actuation.margin import MarginActuation
from vistad.types import MagnetCommand, NavState, Sense

log = structlog.get_logger(__name__)


class PlannedActuation(MarginActuation):
    """Fixed magnet poses per stretch of s (a placement plan), with margin's stall handling."""

    name = "planned"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options(MarginActuation.Options):
        """The ``[actuation.planned]`` table: margin's options plus the plan."""

        plan: str | None = field(default=None, metadata={"help": "PLAN.json from `vistad twin plan` (relative to the config); unset: plan at start-up"})
        retention: float = field(default=0.95, metadata={"min": 0.5, "max": 0.999, "help": "field retention the start-up plan keeps"})

    def __init__(self, options: "PlannedActuation.Options", ctx) -> None:
        super().__init__(options, ctx)
        self.options: PlannedActuation.Options = options
        from vistad.twin.plan import Plan, PlanOptions, options_from_config, plan_twin

        try:
            if options.plan is not None:
                self.plan = Plan.load(ctx.resolve_path(options.plan), twin=self.twin)
            else:
                base = PlanOptions(retention=options.retention)
                popts = options_from_config(ctx.config_path, base) if ctx.config_path is not None else base
                self.plan = plan_twin(self.twin, popts)
        except InputError as e:
            raise ConfigError(f"[actuation.planned]: {e}") from None
        self._pose_index: int | None = None
        self.pose_changes = 0
        log.info("plan_ready", poses=len(self.plan.poses), worst_mismatch_deg=round(self.plan.worst_mismatch_deg, 3),
                 source=options.plan or "start-up", plan_s=round(self.plan.plan_s, 2))

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "poses": len(self.plan.poses), "pose_changes": self.pose_changes,
                "pose": self._pose_index}

    # -- hooks ------------------------------------------------------------------------------
    def _pose(self, milestone: int, state: NavState, sense: Sense) -> Target:
        j = self.plan.pose_index(state.s_mm, self._pose_index)
        if self._pose_index is not None and j != self._pose_index:
            self.pose_changes += 1
        self._pose_index = j
        p = self.plan.poses[j]
        spin, sign = np.asarray(p.spin_axis, dtype=float), int(p.motor_sign)
        last = self._last
        if last is not None and float(np.dot(spin, last.spin_axis)) < 0.0:
            spin, sign = -spin, -sign   # the same line: never ask the arm for a half turn
        return Target(np.asarray(p.position_mm, dtype=float), spin, self.twin.tangent_at(state.s_mm), sign)

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if self._milestone is not None and state.milestone == self._milestone:
            j = self.plan.pose_index(state.s_mm, self._pose_index)
            if j != self._pose_index:
                log.info("stretch_left", frm=self._pose_index, to=j, s_mm=round(state.s_mm, 3), frame_seq=state.seq)
                self._record(state)
                if self._episode_at is not None:
                    self._end_episode(state, "next stretch")
                return self._release(state, now, "stretch")   # margin's release: the new pose, no shift
        return super()._on_fresh_state(state, now)


@hookimpl
def vistad_register_actuations():
    return [PlannedActuation]
