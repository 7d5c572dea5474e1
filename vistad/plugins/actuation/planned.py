"""``planned``: the magnet follows a field-aware placement plan (:mod:`vistad.twin.plan`).

A plan is a few fixed magnet poses, each holding the field's rotation axis AT THE ROBOT within
the retention tolerance of the vessel tangent over a stretch of s. The arm moves only when the
robot leaves its pose's stretch: ahead (in the leg's sense) once s passes the switch point by the
plan's hysteresis, behind only once s leaves the pose's feasible range (a robot set back while
the arm travels between two far-apart poses must not send the arm back: measured on the flow
bench, that flip-flopped every 1.4 s). Never on a milestone change alone. Milestone changes
still issue a command (no arm movement: the pose stays inside the deadband) so that legs, the
goal and the declared field axis (the tangent at the robot) stay current.

While the arm travels between two poses (the transit time from ``transit_mm_s`` /
``transit_deg_s``) the stall window does not run: the field on the way is nobody's, the robot
makes no progress, and a stall declared then shifts the magnet from a pose it has not reached
(measured on the helix: 100-115 mm moves take 2.3-2.9 s, longer than the 2 s window, and cost a
shift and a release, two arm movements, per transit). The window restarts when the arm arrives.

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
        guard_mm: float = field(default=0.5, metadata={"min": 0.0, "help": "going back, the pose changes this far inside its feasible range's end"})
        transit_pause: bool = field(default=False, metadata={"help": "stop the rotation while the arm travels between poses (measured: costs the helix ~12 s at 50 mm/s, 30 deg/s and saves no movement)"})
        transit_mm_s: float = field(default=50.0, metadata={"min": 1.0, "help": "magnet speed assumed for the transit time (the FRI output's v_max_mm_s)"})
        transit_deg_s: float = field(default=30.0, metadata={"min": 1.0, "help": "spin-axis turn rate assumed for the transit time (the FRI output's w_max_deg_s)"})
        transit_settle_s: float = field(default=0.5, metadata={"min": 0.0, "help": "added to the transit time (acceleration, settling)"})
        keep_after_transit_s: float = field(default=1.0, metadata={"min": 0.0, "help": "after a pose change the pose is kept, even for a robot set back out of its range, until this long after the arm's arrival"})

    def __init__(self, options: "PlannedActuation.Options", ctx) -> None:
        super().__init__(options, ctx)
        self.options: PlannedActuation.Options = options
        from vistad.twin.plan import Plan, PlanOptions, options_from_config, options_from_tables, plan_twin

        try:
            if options.plan is not None:
                self.plan = Plan.load(ctx.resolve_path(options.plan), twin=self.twin)
            else:
                base = PlanOptions(retention=options.retention)
                if ctx.effective_config is not None:
                    # every layer and --set, defaults filled in: the same band, workspace and cell
                    # that the validator and the fri output use (not just the last file)
                    popts = options_from_tables(ctx.effective_config, base, source="the effective config")
                elif ctx.config_path is not None:
                    popts = options_from_config(ctx.config_path, base)
                else:
                    popts = base
                self.plan = plan_twin(self.twin, popts)
        except InputError as e:
            raise ConfigError(f"[actuation.planned]: {e}") from None
        self._check_switching(options.guard_mm)
        self._check_limits(ctx.effective_config, options.plan or "the start-up plan")
        self._pose_index: int | None = None
        self.pose_changes = 0
        self.transits = 0
        self._transit_until: float | None = None   # rotation resumes at this time (s, the states' clock)
        self._window_from: float | None = None     # no stall window before the arm arrives (s, the states' clock)
        self._keep_until: float | None = None      # no switch back to the pose behind before this (s, the states' clock)
        log.info("plan_ready", poses=len(self.plan.poses), worst_mismatch_deg=round(self.plan.worst_mismatch_deg, 3),
                 source=options.plan or "start-up", plan_s=round(self.plan.plan_s, 2))

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "poses": len(self.plan.poses), "pose_changes": self.pose_changes,
                "pose": self._pose_index, "transits": self.transits}

    def _reset_progress(self, state: NavState) -> None:
        super()._reset_progress(state)
        self._transit_until = None
        self._window_from = None
        self._keep_until = None

    def _transit_s(self, cmd: MagnetCommand, last: MagnetCommand | None) -> float:
        """How long the arm takes from ``last``'s pose to ``cmd``'s at the transit speeds (s)."""
        if last is None or not cmd.arm_move:
            return 0.0
        o = self.options
        d = float(np.linalg.norm(np.asarray(cmd.position_mm) - np.asarray(last.position_mm)))
        a = float(np.degrees(np.arccos(np.clip(abs(float(np.dot(cmd.spin_axis, last.spin_axis))), -1.0, 1.0))))
        return max(d / o.transit_mm_s, a / o.transit_deg_s) + o.transit_settle_s

    # -- hooks ------------------------------------------------------------------------------
    def _pose(self, milestone: int, state: NavState, sense: Sense) -> Target:
        j = self._track(state.s_mm, state.t)
        if self._pose_index is not None and j != self._pose_index:
            self.pose_changes += 1
        self._pose_index = j
        p = self.plan.poses[j]
        spin, sign = np.asarray(p.spin_axis, dtype=float), int(p.motor_sign)
        last = self._last
        if last is not None and float(np.dot(spin, last.spin_axis)) < 0.0:
            spin, sign = -spin, -sign   # the same line: never ask the arm for a half turn
        return Target(np.asarray(p.position_mm, dtype=float), spin, self.twin.tangent_at(state.s_mm), sign)

    def _track(self, s_mm: float, t: float | None = None) -> int:
        """The pose for arc length ``s_mm`` at time ``t`` (the states' clock). Ahead (in the leg's
        sense) the pose changes once s passes the switch point by the hysteresis; behind, only
        once s leaves the current pose's feasible range (less ``guard_mm``), and not before
        ``keep_after_transit_s`` after the arm arrived at the pose. So a robot set back while the
        arm travels to the next pose (the field is nobody's during the transit) does not send
        the arm back (measured on the helix: set back 5 mm into the 1 mm that the last pose's
        range reaches behind its stretch, the arm went back and forth between the last two
        poses three times)."""
        plan, j = self.plan, self._pose_index
        if j is None:
            return plan.pose_index(s_mm, None)
        ahead = int(self._leg_sense) if self._leg_sense is not None else 1
        keep = t is not None and self._keep_until is not None and t < self._keep_until
        h, g, n = plan.hysteresis_mm, self.options.guard_mm, len(plan.poses)
        # one direction per call, never undoing a move made in the same call; with the switching
        # checked at start-up (_check_switching) a move ahead also never undoes on the next frame
        if ahead > 0:
            j0 = j
            while j < n - 1 and s_mm > plan.switch_s_mm[j] + h:
                j += 1
            if j == j0 and not keep:
                while j > 0 and s_mm < plan.poses[j].feasible_from_mm + g:
                    j -= 1
        else:
            j0 = j
            while j > 0 and s_mm < plan.switch_s_mm[j - 1] - h:
                j -= 1
            if j == j0 and not keep:
                while j < n - 1 and s_mm > plan.poses[j].feasible_to_mm - g:
                    j += 1
        return j

    def _check_limits(self, effective: dict[str, Any] | None, source: str) -> None:
        """Refuse, at start-up, a plan whose poses the command validator would refuse mid-run:
        a magnet-robot distance outside the effective [safety] band, a pose outside the
        workspace (a PLAN.json made with another config, or edited)."""
        safety = (effective or {}).get("safety")
        if not isinstance(safety, dict):
            return
        lo, hi = float(safety["min_distance_mm"]), float(safety["max_distance_mm"])
        wmin, wmax = np.asarray(safety["workspace_min_mm"], float), np.asarray(safety["workspace_max_mm"], float)
        for j, p in enumerate(self.plan.poses):
            d0, d1 = (float(x) for x in p.distance_mm)
            if not (lo - 1e-6 <= d0 and d1 <= hi + 1e-6):
                raise ConfigError(f"[actuation.planned] {source}: pose {j} keeps the magnet {d0:.1f}..{d1:.1f} mm from the robot, "
                                  f"outside [safety] min_distance_mm..max_distance_mm = {lo:g}..{hi:g} mm; re-plan with this config "
                                  f"(`vistad twin plan TWIN.json -c CONFIG -o PLAN.json`)")
            P = np.asarray(p.position_mm, float)
            if not (np.all(np.isfinite(P)) and np.all(P >= wmin - 1e-6) and np.all(P <= wmax + 1e-6)):
                raise ConfigError(f"[actuation.planned] {source}: pose {j} at {np.round(P, 1).tolist()} mm is outside the "
                                  f"[safety] workspace {wmin.tolist()}..{wmax.tolist()} mm; re-plan with this config")

    def _check_switching(self, guard_mm: float) -> None:
        """Refuse a plan (or a guard_mm) under which the pose would flip back and forth: past a
        switch point by the hysteresis, s must already be inside the next pose's range by more
        than the guard (and likewise going back), else the 'ahead' and 'behind' rules undo each
        other on every frame at a fixed s."""
        plan, h, g = self.plan, self.plan.hysteresis_mm, guard_mm
        for j, sw in enumerate(plan.switch_s_mm):
            nxt, cur = plan.poses[j + 1], plan.poses[j]
            if not nxt.feasible_from_mm + g < sw + h:
                raise ConfigError(f"[actuation.planned]: pose {j + 1} is feasible only from s = {nxt.feasible_from_mm:.2f} mm, "
                                  f"but the switch to it is at {sw:.2f} + {h:g} mm (hysteresis) and guard_mm = {g:g}: "
                                  f"the pose would flip back and forth; lower guard_mm or re-plan")
            if not cur.feasible_to_mm - g > sw - h:
                raise ConfigError(f"[actuation.planned]: pose {j} is feasible only up to s = {cur.feasible_to_mm:.2f} mm, "
                                  f"but the switch back to it is at {sw:.2f} - {h:g} mm (hysteresis) and guard_mm = {g:g}: "
                                  f"the pose would flip back and forth; lower guard_mm or re-plan")

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if self._transit_until is not None:
            if now < self._transit_until:
                return None            # the arm is on its way; nothing else happens meanwhile
            self._transit_until = None
            self._history.clear()      # the stall window restarts with the rotation
            self._history.append((state.t, state.s_mm))
            assert self._milestone is not None and self._leg_sense is not None
            if state.milestone == self._milestone:
                return self._issue(self._pose(self._milestone, state, self._leg_sense), state, now, self._leg_sense,
                                   True, "transit_done")
            return super()._on_fresh_state(state, now)   # a milestone changed meanwhile: its event
        if self._window_from is not None:
            if now < self._window_from:
                self._history.clear()      # the stall window starts once the arm is at the pose
            else:
                self._window_from = None
        if self._milestone is not None:
            # a stretch change comes first, also when the milestone changed in the same frame:
            # the milestone's event (legs, goal) follows once the arm is there
            j = self._track(state.s_mm, state.t)
            if j != self._pose_index:
                log.info("stretch_left", frm=self._pose_index, to=j, s_mm=round(state.s_mm, 3), frame_seq=state.seq)
                self._record(state)
                if self._episode_at is not None:
                    self._end_episode(state, "next stretch")
                if not self.options.transit_pause:
                    last = self._last
                    cmd = self._release(state, now, "stretch")   # margin's release: the new pose, no shift
                    transit = self._transit_s(cmd, last)
                    if transit > 0.0:
                        self._window_from = now + transit
                        self._keep_until = state.t + transit + self.options.keep_after_transit_s
                        self.transits += 1
                    return cmd
                self._shift = None
                assert self._leg_sense is not None
                last = self._last
                target = self._pose(self._milestone, state, self._leg_sense)
                cmd = self._issue(target, state, now, self._leg_sense, False, "stretch")
                transit = self._transit_s(cmd, last)
                if transit > 0.0:
                    self._transit_until = now + transit
                    self._keep_until = state.t + transit + self.options.keep_after_transit_s
                    self.transits += 1
                    return cmd
                return self._issue(target, state, now, self._leg_sense, True, "stretch")
        return super()._on_fresh_state(state, now)


@hookimpl
def vistad_register_actuations():
    return [PlannedActuation]
