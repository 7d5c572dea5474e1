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

The plan comes from ``plan`` (a PLAN.json made by ``vistad twin plan`` for this twin, read
strictly: every key typed, NaN/Infinity refused by key, its twin, length, cell, band, workspace
and vessel clearance compared with the effective config) or, without it, is made at start-up
from the twin, the effective ``[safety]`` band, workspace and ``max_step_mm``, and the
``[output.fri]`` cell transform (``anchor = "base"``), which takes seconds (a helix: ~15 s on
one core).

**Moves.** Every command passes :meth:`PlannedActuation._issue`: a move whose straight magnet
path comes nearer the vessel than ``route_clearance_mm`` or the robot than ``min_distance_mm``,
leaves the workspace or is longer than ``max_step_mm`` goes through waypoints (split, or a route
precomputed at start-up with :func:`vistad.twin.plan.route`, re-checked for the robot's
position), commanded one by one with the rotation off, each once the arm's telemetry shows it
arrived; a move with no allowed way is a HOLD and no command. The first move starts from the
arm's measured pose (telemetry), else the start posture the config implies. The cell check
checks the same poses (:meth:`PlannedActuation.commanded_poses`, a
:class:`vistad.protocols.DeclaresPoses`). At run time a robot outside its pose's feasible range
(outside transits) is a WARN, and a HOLD after ``outside_hold_s`` or beyond ``outside_hold_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from vistad.errors import ConfigError, InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.actuation.base import Phase, Target
from vistad.plugins.actuation.margin import MarginActuation
from vistad.types import Fault, FaultLevel, MagnetCommand, NavState, Sense

log = structlog.get_logger(__name__)


class PlannedActuation(MarginActuation):
    """Fixed magnet poses per stretch of s (a placement plan), with margin's stall handling."""

    name = "planned"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options(MarginActuation.Options):
        """The ``[actuation.planned]`` table: margin's options plus the plan."""

        plan: str | None = field(default=None, metadata={"path": True, "help": "PLAN.json from `vistad twin plan` (relative to the config); unset: plan at start-up"})
        retention: float = field(default=0.95, metadata={"min": 0.5, "max": 0.999, "help": "field retention the start-up plan keeps"})
        guard_mm: float = field(default=0.5, metadata={"min": 0.0, "help": "going back, the pose changes this far inside its feasible range's end"})
        transit_pause: bool = field(default=False, metadata={"help": "stop the rotation while the arm travels between poses (measured: costs the helix ~12 s at 50 mm/s, 30 deg/s and saves no movement)"})
        transit_mm_s: float = field(default=50.0, metadata={"min": 1.0, "help": "magnet speed assumed for the transit time (the FRI output's v_max_mm_s)"})
        transit_deg_s: float = field(default=30.0, metadata={"min": 1.0, "help": "spin-axis turn rate assumed for the transit time (the FRI output's w_max_deg_s)"})
        transit_settle_s: float = field(default=0.5, metadata={"min": 0.0, "help": "added to the transit time (acceleration, settling)"})
        keep_after_transit_s: float = field(default=1.0, metadata={"min": 0.0, "help": "after a pose change the pose is kept, even for a robot set back out of its range, until this long after the arm's arrival"})
        route_clearance_mm: float = field(default=40.0, metadata={"min": 0.0, "help": "on the way between poses (and from the arm's start) the magnet centre stays this far from the vessel centerline (the magnet's 25 mm half-size and the phantom's wall); moves that would pass nearer go through checked waypoints"})
        arrival_tol_mm: float = field(default=3.0, metadata={"min": 0.1, "help": "a routed move's next waypoint is commanded once the arm's measured magnet is this near the last one (with telemetry)"})
        max_reroutes: int = field(default=5, metadata={"min": 0, "help": "a routed move whose next step the robot's own motion made unsafe is routed again from where the arm and the robot are, at most this often per move; then a HOLD"})
        arrival_timeout_s: float = field(default=5.0, metadata={"min": 0.1, "help": "a waypoint not reached this long after its transit time is a HOLD"})
        outside_hold_mm: float = field(default=15.0, metadata={"min": 0.0, "help": "run-time check: a robot this far outside its pose's feasible range (mm) is a HOLD at once"})
        outside_hold_s: float = field(default=2.0, metadata={"min": 0.0, "help": "run-time check: a robot outside its pose's feasible range this long (s, outside transits) is a HOLD; a WARN when it leaves"})

    def __init__(self, options: "PlannedActuation.Options", ctx) -> None:
        super().__init__(options, ctx)
        self.options: PlannedActuation.Options = options
        self.plan = self._make_plan(options, self.twin, ctx.effective_config, ctx.resolve_path, ctx.config_path)
        self._check_switching(options.guard_mm)
        self._check_limits(ctx.effective_config, options.plan or "the start-up plan")
        self._pose_index: int | None = None
        self.pose_changes = 0
        self.transits = 0
        self._transit_until: float | None = None   # rotation resumes at this time (s, the states' clock)
        self._window_from: float | None = None     # no stall window before the arm arrives (s, the states' clock)
        self._keep_until: float | None = None      # no switch back to the pose behind before this (s, the states' clock)
        # routed moves: the waypoints still to command, the command they lead to, when the next is due
        self._limits, self._start_pose_mm, self._routes = self._routing(options, self.twin, ctx.effective_config, self.plan)
        self._check_shift(options, options.plan or "the start-up plan")
        self._vias: list[Target] = []
        self._route_final: tuple[Target, Sense, bool, str] | None = None
        self._via_until: float | None = None
        self._via_deadline: float | None = None
        self._route_from: np.ndarray | None = None
        out = (ctx.effective_config or {}).get("output") or {}
        self._has_arm = "fri" in (out.get("use") or [])   # an arm output: never a move from an unknown pose
        self._routing_now = False
        self._rerouting = False                    # _issue called by _reroute (keeps the move's re-route count)
        self._in_request = False                   # inside request(): on the event loop, no route search
        self._deferred: str | None = None          # a request whose move needs a route search: on the next fresh state
        self._reroutes = 0                         # re-routes of the routed move under way
        self._keep_reroutes = False                # the next _issue is a resume's: keep _reroutes
        self.routed_moves = 0
        self.reroutes = 0
        self._stopped_outside = False              # the rotation is off: the robot is outside the pose's feasible range
        self._outside_since: float | None = None   # the robot left its pose's feasible range at (s, the states' clock)
        log.info("plan_ready", poses=len(self.plan.poses), worst_mismatch_deg=round(self.plan.worst_mismatch_deg, 3),
                 source=options.plan or "start-up", plan_s=round(self.plan.plan_s, 2))

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "poses": len(self.plan.poses), "pose_changes": self.pose_changes,
                "pose": self._pose_index, "transits": self.transits, "routed_moves": self.routed_moves,
                "reroutes": self.reroutes}

    # -- the plan and the moves it needs (shared with the cell check: commanded_poses) -------------
    @staticmethod
    def _make_plan(options: "PlannedActuation.Options", twin: Any, effective: dict[str, Any] | None, resolve, config_path=None):
        """The plan: a PLAN.json read strictly and compared with the effective config (cell,
        band, workspace, the twin), or made from the twin and the effective config."""
        from vistad.twin.plan import Plan, PlanExpect, PlanOptions, options_from_config, options_from_tables, plan_twin

        base = PlanOptions(retention=options.retention)
        try:
            if effective is None and config_path is not None:
                from vistad.config import load_config

                try:   # the whole config the file makes (its defaults filled in), not only its tables
                    effective = load_config(Path(config_path)).effective()
                except (ConfigError, InputError):
                    effective = None
            if effective is not None:
                # every layer and --set, defaults filled in: the same band, workspace and cell
                # that the validator and the fri output use (not just the last file)
                popts = options_from_tables(effective, base, source="the effective config")
            elif config_path is not None:
                popts = options_from_config(config_path, base)
            else:
                popts = base
            if options.plan is not None:
                safety = (effective or {}).get("safety")
                compare = isinstance(safety, dict)
                if not compare:
                    # no config (replay, tests): the validator's defaults are the limits
                    from vistad.options import options_to_dict
                    from vistad.safety import SafetyOptions

                    safety = options_to_dict(SafetyOptions())
                    popts = replace(popts, min_distance_mm=float(safety["min_distance_mm"]),
                                    max_distance_mm=float(safety["max_distance_mm"]))
                expect = PlanExpect(popts, np.asarray(safety["workspace_min_mm"], float), np.asarray(safety["workspace_max_mm"], float),
                                    np.asarray(twin.centerline_mm, float), float(options.route_clearance_mm), compare_config=compare)
                return Plan.load(resolve(options.plan), twin=twin, expect=expect)
            return plan_twin(twin, popts)
        except InputError as e:
            raise ConfigError(f"[actuation.planned]: {e}") from None

    @staticmethod
    def _routing(options: "PlannedActuation.Options", twin: Any, effective: dict[str, Any] | None, plan) -> tuple:
        """(RouteLimits, the arm's assumed start magnet position, the precomputed routes): the
        approach from the start posture to the first pose and every pose change whose straight
        move is not allowed, both senses (robot at the switch point +- the hysteresis). None,
        None, {} without a [safety] table (no config: nothing to check against). ConfigError when
        a needed route does not exist: such a plan must not start."""
        from vistad.twin.plan import RouteLimits, route

        safety = (effective or {}).get("safety")
        if not isinstance(safety, dict):
            return None, None, {}
        lim = RouteLimits.of(twin, safety, options.route_clearance_mm)
        start = _start_magnet_mm(effective)
        routes: dict[tuple, list[np.ndarray]] = {}
        c = np.asarray(twin.centerline_mm, dtype=float)
        try:
            if start is not None:
                j0 = plan.pose_index(0.0, None)
                routes[("start", j0)] = route(start, plan.poses[j0].position_mm, c[0], lim, start_commanded=False)
            for j, sw in enumerate(plan.switch_s_mm):
                for sense, a, b in ((1, j, j + 1), (-1, j + 1, j)):
                    robot = np.asarray(twin.point_at(sw + sense * plan.hysteresis_mm), dtype=float)
                    routes[(a, b)] = route(plan.poses[a].position_mm, plan.poses[b].position_mm, robot, lim)
        except InputError as e:
            raise ConfigError(f"[actuation.planned]: {e}; re-plan, or lower route_clearance_mm") from None
        return lim, start, routes

    @classmethod
    def commanded_poses(cls, options: "PlannedActuation.Options", twin: Any, config: Any) -> list:
        """Every magnet pose the strategy can command (vistad.protocols.DeclaresPoses), in trip
        order: the approach's waypoints from the start posture, then per pose (forward, then the
        return trip) the pose, its stall shifts (``shift_mm`` along the tangent every <= 10 mm of
        s over its feasible range, spin re-aimed at the robot, and the release back) and the
        waypoints of the move to the next pose; then per leg the releases from a shift into the
        next stretch (shift -> waypoints -> next pose)."""
        from vistad.plugins.actuation.base import aimed_target
        from vistad.protocols import CommandedPose

        effective = config.effective()
        plan = cls._make_plan(options, twin, effective, config.resolve, config.path)
        lim, start, routes = cls._routing(options, twin, effective, plan)
        c = np.asarray(twin.centerline_mm, dtype=float)
        ms = np.asarray(twin.milestone_s_mm, dtype=float)

        def milestone(s: float) -> int:
            return int(np.argmin(np.abs(ms - s)))

        out: list = []

        def add(label, s, leg, kind, P, W, robot):
            out.append(CommandedPose(label, milestone(s), float(s), leg, kind, np.asarray(P, float), np.asarray(W, float),
                                     np.asarray(robot, float)))

        def shift(j, s, sense, leg, tag):
            p = plan.poses[j]
            robot, t = np.asarray(twin.point_at(s), float), twin.tangent_at(s)
            magnet = p.position_mm + options.shift_mm * sense * t
            if lim is not None:
                magnet = _clear_shift(p.position_mm, robot, t, sense, options.shift_mm, lim)
            tg = aimed_target(robot, magnet, t, like_spin_axis=p.spin_axis, margin_mm=options.shift_mm)
            add(f"p{j} {tag} s{s:.0f} {'+' if sense > 0 else '-'}{options.shift_mm:g}mm", s, leg, "shift",
                tg.position_mm, tg.spin_axis, robot)

        n = len(plan.poses)
        for leg, sense, order in (("forward", 1, list(range(n))), ("return", -1, list(range(n - 1, -1, -1)))):
            tag = "fwd" if sense > 0 else "ret"
            for k, j in enumerate(order):
                p = plan.poses[j]
                if k == 0:
                    s_at = 0.0 if sense > 0 else plan.length_mm
                    if sense > 0:
                        for w in routes.get(("start", j), []):
                            add(f"approach p{j} via", s_at, leg, "via", w, p.spin_axis, c[0])
                else:
                    prev = order[k - 1]
                    s_at = plan.switch_s_mm[min(prev, j)] + sense * plan.hysteresis_mm
                    for w in routes.get((prev, j), []):
                        add(f"p{prev}->p{j} {tag} via", s_at, leg, "via", w, p.spin_axis, twin.point_at(s_at))
                add(f"p{j} {tag}", s_at, leg, "pose", p.position_mm, p.spin_axis, twin.point_at(s_at))
                if options.shift_mm > 0.0:
                    # a stall shift can happen anywhere in the pose's feasible range (rev16 F5):
                    # sampled every <= 10 mm of s over all of it
                    lo, hi = p.feasible_from_mm, p.feasible_to_mm
                    for s in np.linspace(lo, hi, max(3, int(np.ceil((hi - lo) / 10.0)) + 1)):
                        shift(j, s, sense, leg, tag)
                        add(f"p{j} {tag}", s, leg, "pose", p.position_mm, p.spin_axis, twin.point_at(s))
            if options.shift_mm > 0.0:
                # the robot crosses into the next stretch while the magnet is shifted: the release
                # goes from the shift straight (or through the move's waypoints) to the next pose
                for k in range(1, len(order)):
                    prev, j = order[k - 1], order[k]
                    q = plan.poses[prev]
                    s_at = plan.switch_s_mm[min(prev, j)] + sense * plan.hysteresis_mm
                    shift(prev, float(np.clip(s_at, q.feasible_from_mm, q.feasible_to_mm)), sense, leg, tag)
                    for w in routes.get((prev, j), []):
                        add(f"p{prev}->p{j} {tag} via", s_at, leg, "via", w, plan.poses[j].spin_axis, twin.point_at(s_at))
                    add(f"p{j} {tag}", s_at, leg, "pose", plan.poses[j].position_mm, plan.poses[j].spin_axis, twin.point_at(s_at))
        return out

    def _reset_progress(self, state: NavState, resumed: bool = False) -> None:
        # rev16c F1: the re-route count of the move survives a resume within the leg (the
        # daemon's automatic one too), as margin's record does; cleared with it otherwise
        self._keep_reroutes = resumed and not self._strategy_held
        if not self._keep_reroutes:
            self._reroutes = 0
        super()._reset_progress(state, resumed)
        self._transit_until = None
        self._window_from = None
        self._keep_until = None

    def _transit_s(self, cmd: MagnetCommand, last: MagnetCommand | None) -> float:
        """How long the arm takes from ``last``'s pose to ``cmd``'s at the transit speeds (s)."""
        if cmd is None or last is None or not cmd.arm_move:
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
        # one pose per call (rev16 F5): a robot that crossed a short stretch meanwhile gets the
        # poses one after the other (each move precomputed and declared), never a skip
        if ahead > 0:
            if j < n - 1 and s_mm > plan.switch_s_mm[j] + h:
                return j + 1
            if not keep and j > 0 and s_mm < plan.poses[j].feasible_from_mm + g:
                return j - 1
        else:
            if j > 0 and s_mm < plan.switch_s_mm[j - 1] - h:
                return j - 1
            if not keep and j < n - 1 and s_mm > plan.poses[j].feasible_to_mm - g:
                return j + 1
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

    def _shift_worst(self, shift_mm: float) -> tuple[str | None, tuple]:
        """The stall shift ``shift_mm`` (along the tangent, both senses, into the band) checked at
        every 1 mm of s over every pose's feasible range, vectorised: (why the worst one is not
        allowed, (pose, s, sense)) or (None, ()). Allowed: ``route_clearance_mm`` from the vessel,
        inside the band, one step of at most ``max_step_mm`` from the pose."""
        lim, tw = self._limits, self.twin
        rows, where = [], []
        for j, p in enumerate(self.plan.poses):
            ss = np.arange(p.feasible_from_mm, p.feasible_to_mm + 1e-9, 1.0)
            for s_mm in ss:
                robot, t = np.asarray(tw.point_at(s_mm), float), np.asarray(tw.tangent_at(s_mm), float)
                for sense in (1, -1):
                    rows.append((p.position_mm, robot, t, sense))
                    where.append((j, float(s_mm), sense))
        P = np.array([r[0] for r in rows], float)
        R = np.array([r[1] for r in rows], float)
        T = np.array([r[2] for r in rows], float)
        sg = np.array([r[3] for r in rows], float)[:, None]
        Q = P + shift_mm * sg * T
        v = Q - R
        d = np.linalg.norm(v, axis=1)
        lo, hi = lim.min_distance_mm + 2.0, lim.max_distance_mm - 2.0     # as _into_band
        f = np.where(d > 1e-9, np.clip(d, lo, hi) / np.maximum(d, 1e-9), 1.0)
        Q = R + v * f[:, None]
        vd = np.concatenate([lim.vessel_distance(Q[k:k + 512]) for k in range(0, len(Q), 512)])
        step = np.linalg.norm(Q - P, axis=1)
        k = int(np.argmin(vd))
        if vd[k] < self.options.route_clearance_mm - 0.05:
            return (f"{vd[k]:.1f} mm from the vessel (route_clearance_mm {self.options.route_clearance_mm:g})", where[k])
        k = int(np.argmax(step))
        if step[k] > lim.max_step_mm + 1e-6:
            return (f"{step[k]:.1f} mm from the pose in one step ([safety] max_step_mm {lim.max_step_mm:g})", where[k])
        return None, ()

    def _check_shift(self, options: "PlannedActuation.Options", source: str) -> None:
        """Refuse, at start-up, a ``shift_mm`` whose stall shift would leave the vessel clearance,
        the band or one validated step somewhere in a pose's feasible range (run time also
        shortens a shift that would, :func:`_clear_shift`; a configured shift it cannot honour is
        a configuration error, not a silent change). Names the largest shift that holds."""
        if self._limits is None or options.shift_mm <= 0.0:
            return
        why, where = self._shift_worst(options.shift_mm)
        if why is None:
            return
        j, s_mm, sense = where
        ok = 0.0
        for b in np.arange(np.floor(options.shift_mm * 2.0) / 2.0 - 0.5, 0.0, -0.5):
            if self._shift_worst(float(b))[0] is None:
                ok = float(b)
                break
        leg = "forward" if sense > 0 else "return"
        raise ConfigError(f"[actuation.planned] key 'shift_mm' = {options.shift_mm:g}: with {source}, the stall shift of pose {j} "
                          f"at s = {s_mm:.1f} mm ({leg} leg) would put the magnet {why}; expected at most {ok:g} mm "
                          f"(the largest shift that keeps the clearance, the band and max_step_mm over every pose's feasible range)")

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

    def _shift_magnet(self, state: NavState, now: float, progress_mm: float) -> MagnetCommand | None:
        """Margin's stall shift, not while the robot is outside its pose's feasible range (the
        rotation is off then, rev16 F6: a shift would be an arm movement for nothing)."""
        if self._pose_index is not None:
            p = self.plan.poses[self._pose_index]
            if not p.feasible_from_mm <= state.s_mm <= p.feasible_to_mm:
                return None
        return super()._shift_magnet(state, now, progress_mm)

    def _shifted(self, magnet_mm: np.ndarray, robot_mm: np.ndarray, field_axis: np.ndarray, sense: int) -> np.ndarray:
        """Margin's stall shift, kept inside the distance band: a plan pose far from the robot
        at its stretch's end, shifted away from it, would leave the band (measured on the flow
        plan: 130.7 and 141.6 mm for a 130 mm band; the validator refuses such a command), and
        shortened until the magnet keeps ``route_clearance_mm`` from the vessel (rev16 F2: a 45 mm
        shift on the helix put the magnet centre 21 mm from another turn)."""
        if self._limits is None:
            return super()._shifted(magnet_mm, robot_mm, field_axis, sense)
        return _clear_shift(magnet_mm, robot_mm, field_axis, sense, self.options.shift_mm, self._limits)

    # -- routed moves ----------------------------------------------------------------------
    def _issue(self, target: Target, state: NavState | None, now: float, sense: Sense, rotating: bool,
               reason: str, counted: bool = True) -> MagnetCommand | None:
        """Every command passes here: a move whose straight path is not allowed (too near the
        vessel or the robot, longer than max_step_mm) becomes a route through checked waypoints,
        commanded one by one with the rotation off (the robot waits), counted as one arm
        movement; a move with no allowed route is not made (a HOLD)."""
        if rotating and state is not None and self._pose_index is not None:
            p = self.plan.poses[self._pose_index]
            if not p.feasible_from_mm <= state.s_mm <= p.feasible_to_mm:
                # rev16 F6: the pose's field was checked only over its feasible range; a robot set
                # back out of it (during a transit or the keep window) gets no rotating command
                # for it: the rotation stops until it is back (or the pose changes)
                if not self._stopped_outside:
                    log.warning("rotation_stopped_outside", pose=self._pose_index, s_mm=round(float(state.s_mm), 3),
                                feasible_mm=[round(p.feasible_from_mm, 1), round(p.feasible_to_mm, 1)], reason=reason)
                rotating, self._stopped_outside = False, True
            else:
                self._stopped_outside = False
        if self._routing_now or self._limits is None:
            return super()._issue(target, state, now, sense, rotating, reason, counted)
        self._vias, self._route_final, self._via_until = [], None, None   # a new target replaces a route under way
        if not self._rerouting and not self._keep_reroutes:
            self._reroutes = 0
        self._keep_reroutes = False
        if state is None:
            if not self._differs(target):
                return super()._issue(target, state, now, sense, rotating, reason, counted)
            # nothing to check the move against: not made
            log.error("move_refused", why="no navigation state to check the move against")
            self.ctx.report_fault(Fault(source="actuation.planned", reason="move refused: no navigation state to check it against",
                                        level=FaultLevel.HOLD, t=float(now)))
            self.phase = Phase.PAUSED
            self._strategy_held = True
            return None
        robot = np.asarray(state.position_mm, dtype=float)
        P1 = np.asarray(target.position_mm, dtype=float)
        start = self._arm_start()
        if not self._differs(target):
            # the same pose as the last command: a move only if the arm is not there (braked
            # short by a HOLD, still in flight); then its straight way from where it IS is checked
            if not (isinstance(start, tuple) and start[2]) or self._limits.segment_problem(start[0], P1, robot, check_step=False) is None:
                return super()._issue(target, state, now, sense, rotating, reason, counted)
        if start is None:
            if self._has_arm:
                return self._refuse_move(state, now, "the arm's magnet pose is not known yet (no telemetry, no start posture)")
            # no arm output: nothing moves, there is no arm pose to route from
            return super()._issue(target, state, now, sense, rotating, reason, counted)
        if start is False:
            return self._refuse_move(state, now, "the arm's measured magnet pose is not finite")
        P0, W0, measured = start
        v_end = float(self._limits.vessel_distance(P1)[0])
        if v_end < self.options.route_clearance_mm - 1e-6 and self._differs(target):
            return self._refuse_move(state, now, f"the target {np.round(P1, 1).tolist()} mm is {v_end:.1f} mm from the vessel "
                                                 f"(route_clearance_mm {self.options.route_clearance_mm:g})")
        last_P = np.asarray(self._last.position_mm, dtype=float) if self._last is not None else None
        vias = self._find_route(P0, last_P, P1, robot, search=not self._in_request)
        if vias is None and self._in_request:
            # request() runs on the event loop: no route search there (6-12 ms worst on a
            # quiet machine since rev16c F2, far more loaded; the FRI link needs a reply every
            # few ms). No command now; the next fresh state (on the stage
            # thread) drives again from where the robot and the arm are then, searching if needed
            self._deferred = reason if reason in ("start", "resume", "reverse", "goal") else "resume"
            log.info("move_deferred", reason=reason, why="no precomputed way from where the arm is; searched on the next state",
                     start_mm=np.round(P0, 1).tolist(), target_mm=np.round(P1, 1).tolist())
            return None
        if vias is None:
            return self._refuse_move(state, now, f"no allowed way for the magnet from {np.round(P0, 1).tolist()} to "
                                                 f"{np.round(P1, 1).tolist()} mm with the robot at "
                                                 f"{np.round(robot, 1).tolist()} mm (vessel clearance, band, workspace, max_step_mm)")
        if not vias:
            return super()._issue(target, state, now, sense, rotating, reason, counted)
        W1 = np.asarray(target.spin_axis, dtype=float)
        if float(np.dot(W0, W1)) < 0.0:
            W0 = -W0
        chain = [P0] + vias + [np.asarray(target.position_mm, dtype=float)]
        seg = np.array([np.linalg.norm(b - a) for a, b in zip(chain[:-1], chain[1:])])
        frac = np.cumsum(seg)[:-1] / max(float(seg.sum()), 1e-9)
        self._vias = [Target(v, _slerp_axis(W0, W1, float(f)), np.asarray(target.field_axis, dtype=float), target.motor_sign)
                      for v, f in zip(vias, frac)]
        self._route_final = (target, sense, rotating, reason)
        self._route_from = np.asarray(P0, dtype=float)   # where the arm is before the route's first step
        self.routed_moves += 1
        log.info("move_routed", waypoints=len(vias), reason=reason, start_mm=np.round(P0, 1).tolist(),
                 target_mm=np.round(np.asarray(target.position_mm), 1).tolist())
        return self._route_step(state, now, first_counted=counted)

    def _route_step(self, state: NavState, now: float, first_counted: bool = False) -> MagnetCommand | None:
        """Command the next waypoint (rotation off) or, after the last, the route's target."""
        lim = self._limits
        last = self._last
        robot = np.asarray(state.position_mm, dtype=float)
        # where the arm is: measured (telemetry), else the previous step's target, or for the
        # first step where it started; the validator's step limit applies from the last command
        m = self._measured()
        if m is not None:
            frm = m
        else:
            frm = np.asarray(last.position_mm, dtype=float) if last is not None and not first_counted else self._route_from
        last_P = np.asarray(last.position_mm, dtype=float) if last is not None else None

        def problem(P: np.ndarray) -> str | None:
            if last_P is not None and float(np.linalg.norm(P - last_P)) > lim.max_step_mm + 1e-6:
                return f"{float(np.linalg.norm(P - last_P)):.1f} mm from the last command in one step (max_step_mm {lim.max_step_mm:g})"
            return lim.segment_problem(frm, P, robot, check_step=False) if frm is not None else None

        self._routing_now = True
        try:
            if self._vias:
                v = self._vias.pop(0)
                why = lim.waypoint_problem(np.asarray(v.position_mm), robot) or problem(np.asarray(v.position_mm, dtype=float))
                if why:
                    # the robot moved while the arm was on its way (measured on the sinusoid: the
                    # static field pulls it 25 mm down the vessel during one routed move): the
                    # rest of the route was checked for where it WAS; route again from here
                    return self._reroute(state, now, f"waypoint {np.round(v.position_mm, 1).tolist()} mm: {why}")
                sense = self._route_final[1] if self._route_final else (self._leg_sense or Sense.FORWARD)
                cmd = super()._issue(v, state, now, sense, False, "route", first_counted)
                self._via_until = now + self._step_s(frm, cmd)
                self._via_deadline = self._via_until + self.options.arrival_timeout_s
                return cmd
            final = self._route_final
            assert final is not None
            target, sense, rotating, reason = final
            self._route_final, self._via_until = None, None
            why = problem(np.asarray(target.position_mm, dtype=float)) or self._target_problem(target, robot)
            if why:
                self._route_final = final
                return self._reroute(state, now, f"the last step to {np.round(target.position_mm, 1).tolist()} mm: {why}")
            cmd = super()._issue(target, state, now, sense, rotating, reason, False)
            t = self._step_s(frm, cmd)
            self._window_from = now + t      # the stall window starts once the arm is there
            self._keep_until = state.t + t + self.options.keep_after_transit_s
            self._history.clear()
            self._history.append((state.t, state.s_mm))
            return cmd
        finally:
            self._routing_now = False

    def _target_problem(self, target: Target, robot: np.ndarray) -> str | None:
        """Why a route's target is not allowed for the robot where it is NOW (the band, as the
        validator checks it), or None; only for a target that moves the arm."""
        if not self._differs(target):
            return None
        d = float(np.linalg.norm(np.asarray(target.position_mm, dtype=float) - robot))
        lim = self._limits
        if not lim.min_distance_mm <= d <= lim.max_distance_mm:
            return f"{d:.1f} mm from the robot, outside {lim.min_distance_mm:g}..{lim.max_distance_mm:g} mm"
        return None

    def _reroute(self, state: NavState, now: float, why: str) -> MagnetCommand | None:
        """The next step of a routed move is not allowed for where the robot is now: route again
        from the arm's MEASURED pose with the robot where it is, to the same target if it is
        still allowed there, else to the pose for the robot's s now (one pose on, as
        :meth:`_track` goes); at most ``max_reroutes`` times per move, then (or with no allowed
        way) a HOLD and no command. Never a command checked only for where the robot was."""
        final = self._route_final
        self._vias, self._route_final, self._via_until = [], None, None
        if final is None:
            return self._refuse_move(state, now, why)
        if self._reroutes >= self.options.max_reroutes:
            return self._refuse_move(state, now, f"{why} (after {self._reroutes} re-routes of this move, max_reroutes)")
        self._reroutes += 1
        self.reroutes += 1
        target, sense, rotating, reason = final
        robot = np.asarray(state.position_mm, dtype=float)
        if self._target_problem(target, robot) is not None and self._milestone is not None:
            target = self._pose(self._milestone, state, sense)
        bad = self._target_problem(target, robot)
        if bad:
            # rev16c F5: the re-pick can be the same pose (the keep window, the hysteresis): a
            # clear planned HOLD, never a command only the validator would stop
            return self._refuse_move(state, now, f"{why}; the pose for the robot's s now "
                                                 f"({np.round(np.asarray(target.position_mm), 1).tolist()} mm) is {bad}")
        log.warning("move_rerouted", why=why, attempt=self._reroutes, s_mm=round(float(state.s_mm), 3),
                    target_mm=np.round(np.asarray(target.position_mm), 1).tolist(), frame_seq=state.seq)
        # rev16c F6: where the arm starts this move, as _route_step has it: measured, else the
        # last command (no telemetry), so the stall window starts once the arm can be there
        frm = self._measured()
        if frm is None and self._last is not None:
            frm = np.asarray(self._last.position_mm, dtype=float)
        self._rerouting = True
        self._routing_now = False
        try:
            cmd = self._issue(target, state, now, sense, rotating, reason, counted=False)
        finally:
            self._rerouting = False
            self._routing_now = True
        if cmd is not None and not self._vias and self._route_final is None and self.phase is Phase.ACTIVE:
            # the target straight from here: the route's end, as _route_step's last step
            t = self._step_s(frm, cmd)
            self._window_from = now + t
            self._keep_until = state.t + t + self.options.keep_after_transit_s
            self._history.clear()
            self._history.append((state.t, state.s_mm))
        return cmd

    def _step_s(self, frm: np.ndarray | None, cmd: MagnetCommand | None) -> float:
        """The time (s) the arm takes from ``frm`` to ``cmd``'s pose at the transit speeds."""
        if cmd is None:
            return 0.0
        o = self.options
        d = 0.0 if frm is None else float(np.linalg.norm(np.asarray(cmd.position_mm) - frm))
        return d / o.transit_mm_s + o.transit_settle_s

    def _arrived(self) -> bool:
        """The arm's measured magnet is at the last waypoint (within ``arrival_tol_mm``), or
        there is no telemetry to tell (then the transit time alone decides)."""
        from vistad import bus as topics

        arm = self.ctx.bus.latest(topics.ARM)
        last = self._last
        if arm is None or arm.magnet_position_mm is None or last is None:
            return True
        P = np.asarray(arm.magnet_position_mm, dtype=float)
        return bool(np.all(np.isfinite(P))) and float(np.linalg.norm(P - np.asarray(last.position_mm))) <= self.options.arrival_tol_mm

    def _measured(self) -> np.ndarray | None:
        """The arm's measured magnet position (twin mm, its telemetry), None without finite telemetry."""
        from vistad import bus as topics

        arm = self.ctx.bus.latest(topics.ARM)
        if arm is None or arm.magnet_position_mm is None:
            return None
        P = np.asarray(arm.magnet_position_mm, dtype=float)
        return P if bool(np.all(np.isfinite(P))) else None

    def _arm_start(self):
        """(magnet position, spin axis, is-measured) the next move starts from: the arm's
        MEASURED pose (its telemetry: the arm moves from where it is, which after a HOLD or
        during a move is not the last command), else the last command, else the start posture
        the config implies; None when none is known, False when the telemetry is not finite."""
        from vistad import bus as topics

        last = self._last
        arm = self.ctx.bus.latest(topics.ARM)
        if arm is not None and arm.magnet_position_mm is not None:
            P = np.asarray(arm.magnet_position_mm, dtype=float)
            W = np.asarray(arm.magnet_spin_axis if arm.magnet_spin_axis is not None else
                           (last.spin_axis if last is not None else (0.0, 0.0, 1.0)), dtype=float)
            if not (np.all(np.isfinite(P)) and np.all(np.isfinite(W)) and np.linalg.norm(W) > 0.5):
                return False
            return P, W / np.linalg.norm(W), True
        if last is not None:
            return np.asarray(last.position_mm, dtype=float), np.asarray(last.spin_axis, dtype=float), False
        if self._start_pose_mm is not None:
            return np.asarray(self._start_pose_mm, dtype=float), np.array([0.0, 0.0, 1.0]), False
        return None

    def request(self, what: str, state: NavState | None, now: float, goal: int | None = None) -> MagnetCommand | None:
        """The base class's requests; on the event loop, so no route search (see _issue): a move
        that needs one is deferred to the next fresh state. A new request replaces a deferred one."""
        self._deferred = None
        self._in_request = True
        try:
            return super().request(what, state, now, goal)
        finally:
            self._in_request = False

    def _find_route(self, P0: np.ndarray, last_P: np.ndarray | None, P1: np.ndarray, robot: np.ndarray,
                    search: bool = True) -> list[np.ndarray] | None:
        """Waypoints for the move P0 -> P1 with the robot at ``robot`` ([] for the straight move),
        or None when no checked way exists. ``P0`` is where the arm is; ``last_P`` the last
        command (the validator limits the first step from it), None before the first. Tried in
        order (cheap first: the hot path): the straight move, the straight move split into
        max_step_mm steps, a route precomputed at start-up to this target (from P0, from any of
        its waypoints on (the arm stopped part-way), or through the pose it started from), each
        with its waypoints ``band_margin_mm`` inside the distance band (the robot may move before
        a waypoint is commanded: each is re-checked then, :meth:`_route_step`); then a route
        computed now from P0 (its waypoints lie that far inside the band by construction); last
        the cheap ways again with the waypoints anywhere in the band."""
        lim = self._limits

        def ok(chain: list[np.ndarray], margin: float) -> bool:
            if last_P is not None and float(np.linalg.norm(chain[1] - last_P)) > lim.max_step_mm + 1e-6:
                return False
            for w in chain[1:-1]:
                if lim.waypoint_problem(w, robot, margin):
                    return False
            return all(lim.segment_problem(a, b, robot, check_step=k > 0) is None
                       for k, (a, b) in enumerate(zip(chain[:-1], chain[1:])))

        from vistad.twin.plan import _split, route

        if ok([P0, P1], 0.0):
            return []
        chains = [[P0] + _split(P0, P1, lim.max_step_mm)]
        for (a, b), W in self._routes.items():
            if np.linalg.norm(self.plan.poses[b].position_mm - P1) > 1e-6:
                continue
            Q = self._start_pose_mm if a == "start" else self.plan.poses[a].position_mm
            W = [np.asarray(w, dtype=float) for w in W]
            chains += [[P0] + W[k:] + [P1] for k in range(len(W) + 1)]
            if Q is not None:
                chains.append([P0, np.asarray(Q, dtype=float)] + W + [P1])
        chains = [[c[0]] + [w for w in c[1:] if np.linalg.norm(w - P0) > 1e-6] for c in chains]
        chains = [c for c in chains if len(c) >= 2]
        margin = min(lim.band_margin_mm, 0.25 * (lim.max_distance_mm - lim.min_distance_mm))
        for chain in chains:
            if ok(chain, margin):
                return chain[1:-1]
        if search:   # never on the event loop (request()): worst ~12 ms quiet (twin.plan.route), more loaded
            try:
                W = [np.asarray(w, dtype=float) for w in route(P0, P1, robot, lim, start_commanded=False)]
                if ok([P0] + W + [P1], 0.0):
                    return W
            except InputError:
                pass
        for chain in chains:
            if ok(chain, 0.0):
                return chain[1:-1]
        return None

    def _refuse_move(self, state: NavState, now: float, why: str) -> MagnetCommand | None:
        """A move that cannot be made safely: a HOLD fault, rotation off where the arm is, paused
        (the operator resumes once the cause is cleared); no motion command."""
        log.error("move_refused", why=why, frame_seq=state.seq)
        self._vias, self._route_final, self._via_until = [], None, None
        self.ctx.report_fault(Fault(source="actuation.planned", reason=f"move refused: {why}", level=FaultLevel.HOLD,
                                    t=float(now), detail={"s_mm": float(state.s_mm)}))
        self.phase = Phase.PAUSED
        self._strategy_held = True   # the operator's resume after it counts afresh (F1)
        self._routing_now = True
        try:
            return self._halt(state, now, "move_refused")
        finally:
            self._routing_now = False

    def _check_inside(self, state: NavState, now: float) -> MagnetCommand | None:
        """Run-time check (rev15 #12): the robot inside its pose's feasible range. Outside it:
        a WARN when it leaves; a HOLD when it stays out ``outside_hold_s`` or is more than
        ``outside_hold_mm`` out. Not while the arm travels (the robot may be set back then)."""
        j = self._pose_index
        if j is None or (self._window_from is not None and now < self._window_from) or self._vias or self._route_final:
            return None
        p = self.plan.poses[j]
        out = max(p.feasible_from_mm - state.s_mm, state.s_mm - p.feasible_to_mm)
        if out <= 0.0:
            self._outside_since = None
            return None
        o = self.options
        if self._outside_since is None:
            self._outside_since = state.t
            log.warning("outside_stretch", pose=j, s_mm=round(state.s_mm, 3), out_mm=round(out, 3), frame_seq=state.seq)
            self.ctx.report_fault(Fault(source="actuation.planned", level=FaultLevel.WARN, t=float(now),
                                        reason=f"robot at s = {state.s_mm:.1f} mm is outside pose {j}'s feasible range "
                                               f"{p.feasible_from_mm:.1f}..{p.feasible_to_mm:.1f} mm",
                                        detail={"pose": j, "s_mm": float(state.s_mm)}))
        if out > o.outside_hold_mm or state.t - self._outside_since >= o.outside_hold_s:
            reason = (f"robot at s = {state.s_mm:.1f} mm outside pose {j}'s feasible range {p.feasible_from_mm:.1f}.."
                      f"{p.feasible_to_mm:.1f} mm for {state.t - self._outside_since:.1f} s ({out:.1f} mm out)")
            log.error("outside_stretch_hold", pose=j, s_mm=round(state.s_mm, 3), frame_seq=state.seq)
            self.ctx.report_fault(Fault(source="actuation.planned", reason=reason, level=FaultLevel.HOLD, t=float(now),
                                        detail={"pose": j, "s_mm": float(state.s_mm)}))
            self._outside_since = None
            self.phase = Phase.PAUSED
            self._strategy_held = True
            return self._halt(state, now, "outside_stretch")
        return None

    def _held_for_setback(self, state: NavState, now: float) -> MagnetCommand | None:
        self._vias, self._route_final, self._via_until = [], None, None
        self._transit_until = None
        self._routing_now = True
        try:
            return self._halt(state, now, "pushed_back")
        finally:
            self._routing_now = False

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if self._milestone is not None:
            # rev16 F3: also while the arm travels or routes (a robot the flow pushes back then)
            held = self._setback(state, now)
            if held is not False:
                return held
        if self._deferred is not None:
            # a request's move that needed a route search: driven again here, off the event loop
            why, self._deferred = self._deferred, None
            return self._begin(state, now, why)
        if self._vias or self._route_final is not None:
            if self._via_until is not None and now < self._via_until:
                return None            # the arm is on its way to a waypoint; the robot waits
            if not self._arrived():
                # the next step starts where the arm IS (a step from elsewhere is not the checked one)
                if self._via_deadline is not None and now > self._via_deadline:
                    return self._refuse_move(state, now, f"the arm did not reach the waypoint {np.round(self._last.position_mm, 1).tolist()} mm "
                                                         f"within {self.options.arrival_timeout_s:g} s of its transit time")
                return None
            return self._route_step(state, now)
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
        if self._stopped_outside and self._milestone is not None and self._leg_sense is not None and self._pose_index is not None:
            p = self.plan.poses[self._pose_index]
            if p.feasible_from_mm <= state.s_mm <= p.feasible_to_mm and self._track(state.s_mm, state.t) == self._pose_index \
                    and state.milestone == self._milestone:
                return self._issue(self._pose(self._milestone, state, self._leg_sense), state, now, self._leg_sense, True, "back_inside")
        if self._milestone is not None:
            # a stretch change comes first, also when the milestone changed in the same frame:
            # the milestone's event (legs, goal) follows once the arm is there
            j = self._track(state.s_mm, state.t)
            if j == self._pose_index:
                held = self._check_inside(state, now)
                if held is not None or self.phase is not Phase.ACTIVE:
                    return held
            if j != self._pose_index:
                self._outside_since = None
                log.info("stretch_left", frm=self._pose_index, to=j, s_mm=round(state.s_mm, 3), frame_seq=state.seq)
                self._record(state)
                if self._episode_at is not None:
                    if (j - self._pose_index) * int(self._leg_sense) < 0:
                        # rev16 F3: a switch BACK during a stall episode is a failed attempt
                        held = self._count_failed(state, now, "pushed back a stretch")
                        if held is not False:
                            return held
                    else:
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


def _into_band(P: np.ndarray, robot: np.ndarray, lim) -> np.ndarray:
    """``P`` moved along its line to the robot into the distance band less 2 mm (twin mm)."""
    v = np.asarray(P, dtype=float) - robot
    d = float(np.linalg.norm(v))
    lo, hi = lim.min_distance_mm + 2.0, lim.max_distance_mm - 2.0
    if d < 1e-9 or lo <= d <= hi:
        return np.asarray(P, dtype=float)
    return robot + v * (min(max(d, lo), hi) / d)


def _clear_shift(P: np.ndarray, robot: np.ndarray, field_axis: np.ndarray, sense: int, shift_mm: float, lim) -> np.ndarray:
    """The stall shift of pose ``P`` (twin mm): ``shift_mm`` along ``sense * field_axis``, into
    the band (:func:`_into_band`), shortened (in 5 % steps) until the magnet keeps the vessel
    clearance ``lim.clearance_mm``; ``P`` itself (no shift) when no length does."""
    P = np.asarray(P, dtype=float)
    t = np.asarray(field_axis, dtype=float)
    for f in np.linspace(1.0, 0.0, 21)[:-1]:
        Q = _into_band(P + f * shift_mm * sense * t, robot, lim)
        if float(lim.vessel_distance(Q)[0]) >= lim.clearance_mm:
            return Q
    return P


def _slerp_axis(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """The unit axis a fraction ``f`` of the way from ``a`` to ``b`` (great circle)."""
    c = float(np.clip(np.dot(a, b), -1.0, 1.0))
    ang = float(np.arccos(c))
    if ang < 1e-9:
        return np.asarray(b, dtype=float)
    v = (np.sin((1 - f) * ang) * np.asarray(a) + np.sin(f * ang) * np.asarray(b)) / np.sin(ang)
    return v / np.linalg.norm(v)


def _start_magnet_mm(effective: dict[str, Any] | None) -> np.ndarray | None:
    """Where the magnet is (twin mm) with the arm at the start posture the config implies: the
    ``[output.fri]`` transforms (``anchor``) and ``[cell] start_q_deg``; None without an fri
    output (no arm) or with a CELL.json (the run-time telemetry is used then)."""
    from vistad.cell.options import DEFAULT_START_Q_DEG
    from vistad.io import kinematics
    from vistad.io.transforms import pose_from_config

    out = (effective or {}).get("output") or {}
    fri = out.get("fri") if "fri" in (out.get("use") or []) else None
    if not isinstance(fri, dict) or fri.get("cell") or "base_from_twin" not in fri:
        return None
    T = np.asarray(pose_from_config(fri["base_from_twin"], "[output.fri] base_from_twin").matrix)
    if fri.get("anchor", "connection") != "base":
        return np.linalg.inv(T)[:3, 3]    # the twin frame is anchored at the magnet's start pose
    F = np.asarray(pose_from_config(fri.get("flange_to_magnet", {"position_mm": [0, 0, 0]}), "[output.fri] flange_to_magnet").matrix)
    q = np.radians(np.asarray(((effective or {}).get("cell") or {}).get("start_q_deg", DEFAULT_START_Q_DEG), dtype=float))
    return (np.linalg.inv(T) @ kinematics.fk(q) @ F)[:3, 3]


@hookimpl
def vistad_register_actuations():
    return [PlannedActuation]
