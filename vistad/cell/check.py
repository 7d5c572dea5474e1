"""``vistad cell check``: is every magnet pose the plan can ask for reachable, and safe to reach?

The plan (twin frame) is what the actuation DECLARES it can command
(:class:`vistad.protocols.DeclaresPoses`, ``commanded_poses``): for the milestone strategies each
milestone's actuator pose (the twin's ``actuator_milestones``, or the actuation's standoff
fallback) and, for ``margin``, each ``shift_mm`` stall shift along the direction of travel; for
``planned`` the plan's poses (a PLAN.json or the start-up plan), their stall shifts and the
waypoints of its routed moves (the approach from the start posture). An actuation that declares
no poses fails the check. Both travel senses are checked
always: the forward trip to the last milestone and the return trip to the first (the operator's
``reverse`` may ask for it whatever ``return_to_start`` says), each milestone visited in order
with its shift excursion (to the shifted pose and back).

Commands become magnet poses in the base frame as the ``fri`` output makes them: through
``base_from_twin`` (the config's ``anchor``), with the orientation the minimal turn aligning the
magnet's +z with the spin axis (the output's ``allow_axis_flip``). Each pose is then checked:

* **reach within limits minus a margin**: an IK solution (:func:`vistad.io.kinematics.ik`) with
  every joint at least ``[cell] joint_margin_deg`` inside the command limits and the smallest
  singular value of the (rotation-weighted) task Jacobian at least ``[cell] min_singular_mm``
  (manipulability: below it the IK damps and tracking degrades). Tried first from the previous
  pose's configuration (continuity), then, if that one is too near a limit, from the start
  posture and a few fixed perturbations of it and, with ``free_twist``, at other turns about the
  magnet axis; the feasible solution nearest the previous configuration is kept;
* the magnet-to-robot distance inside ``[safety] min_distance_mm .. max_distance_mm`` (the robot
  at the milestone) and the magnet inside the ``[safety]`` workspace box (twin frame);
* the links (shoulder-elbow-wrist-flange-magnet, with ``link_radius_mm`` / ``magnet_radius_mm``)
  above the ``[cell]`` table plane and outside every keep-out box (base frame), on the pose and on
  the joint-space way to it from the previous configuration, with every joint inside the margin
  on the way (no limit crossing).

And every move, as the output will make it: the straight magnet path from the previous pose is
followed in ``path_step_mm`` steps by the output's own incremental IK
(:func:`vistad.io.kinematics.ik_step`: seeded with the previous joints, inside the joint box of
``v_max * joint_velocity_margin`` over the time the Cartesian speed limits give the step, the
nullspace pull toward the start posture, ``free_twist``). It must keep track (else the output
would HOLD with an IK failure); the largest joint step, the joint that makes it, and the time
at the configured speed limits (Cartesian ``v_max_mm_s`` / ``w_max_deg_s`` or the joints' v_max
times ``joint_velocity_margin``, whichever is slower) come from this path. Where the output's
path comes nearer a limit than the margin although a configuration with the margin exists, the
report WARNS (the output's IK does not seek the margin; it stays inside the limits themselves).

:func:`check_cell` returns a :class:`CellReport`; ``report.ok`` is False when any pose or move
fails, and ``report.failures`` names every one (the daemon refuses to arm on it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vistad.cell.options import CellOptions
from vistad.errors import InputError
from vistad.io import kinematics
from vistad.io.transforms import Pose, min_rotation_aligning, pose_from_config
from vistad.protocols import CommandedPose, capability

_Z = np.array([0.0, 0.0, 1.0])
_JOINTS = tuple(f"A{i}" for i in range(1, 8))
_LO = kinematics.JOINT_LIMITS_RAD[:, 0]
_HI = kinematics.JOINT_LIMITS_RAD[:, 1]
_SAMPLE_MM = 20.0   # spacing of the clearance points along a link
_NEAR_RAD = math.radians(30.0)   # a solution this close to the previous configuration ends the search


# One magnet pose the plan can ask for (twin frame): what the actuation declares (its
# ``commanded_poses``, vistad.protocols.DeclaresPoses).
PlanPose = CommandedPose


@dataclass
class PoseResult:
    pose: PlanPose
    reached: bool
    q_rad: np.ndarray
    joint_margin_deg: float
    tightest_joint: str
    singular_mm: float
    distance_mm: float
    workspace_margin_mm: float
    table_clearance_mm: float | None
    keep_out_clearance_mm: float | None
    failures: list[str] = field(default_factory=list)


@dataclass
class MoveResult:
    """The motion into ``to``'s pose from the pose before it."""

    frm: str
    to: str
    max_joint_step_deg: float
    joint: str
    time_s: float
    path_joint_margin_deg: float
    output_path_joint_margin_deg: float   # the same on the fri output's own IK path
    config_step_deg: float = 0.0          # the largest joint change between the configurations found
    failures: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class CellFailure:
    """A pose (or the motion to it) that fails; ``reasons`` say every check it fails."""

    pose: str
    milestone: int
    reasons: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.pose}: " + "; ".join(self.reasons)


@dataclass
class CellReport:
    """The outcome of :func:`check_cell`. ``ok`` is False when any failure was found."""

    poses: list[PoseResult]
    moves: list[MoveResult]
    failures: list[CellFailure]
    skipped: str | None = None      # why nothing was checked (no arm output in the config)
    warnings: list[str] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failures

    def table(self) -> str:
        """The per-pose table as text (one line per pose, with the move into it)."""
        head = (f"{'pose':<24} {'reach':>5} {'jmargin':>8} {'joint':>5} {'sigma':>7} {'dist':>6} "
                f"{'wsbox':>6} {'table':>7} {'keepout':>7} {'step':>6} {'t_s':>5} {'outIK':>6}  result")
        units = (f"{'':<24} {'':>5} {'deg':>8} {'':>5} {'mm/rad':>7} {'mm':>6} {'mm':>6} {'mm':>7} "
                 f"{'mm':>7} {'deg':>6} {'s':>5} {'deg':>6}")
        lines = [head, units]
        moves = {m.to: m for m in self.moves}

        def num(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        for r in self.poses:
            m = moves.get(r.pose.label)
            bad = r.failures + (m.failures if m else [])
            lines.append(
                f"{r.pose.label:<24} {'yes' if r.reached else 'NO':>5} {r.joint_margin_deg:>8.1f} {r.tightest_joint:>5} "
                f"{r.singular_mm:>7.0f} {r.distance_mm:>6.1f} {r.workspace_margin_mm:>6.1f} "
                f"{num(r.table_clearance_mm, '7.0f'):>7} {num(r.keep_out_clearance_mm, '7.0f'):>7} "
                f"{num(m.max_joint_step_deg if m else None, '6.1f'):>6} {num(m.time_s if m else None, '5.2f'):>5} "
                f"{num(m.output_path_joint_margin_deg if m else None, '6.1f'):>6}  "
                f"{'ok' if not bad else 'FAIL'}")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "skipped": self.skipped,
            "warnings": self.warnings,
            "failures": [{"pose": f.pose, "milestone": f.milestone, "reasons": list(f.reasons)} for f in self.failures],
            "poses": [{
                "pose": r.pose.label, "milestone": r.pose.milestone, "s_mm": round(r.pose.s_mm, 3), "leg": r.pose.leg,
                "kind": r.pose.kind, "reached": r.reached, "joint_margin_deg": round(r.joint_margin_deg, 3),
                "tightest_joint": r.tightest_joint, "singular_mm": round(r.singular_mm, 2),
                "distance_mm": round(r.distance_mm, 3), "workspace_margin_mm": round(r.workspace_margin_mm, 3),
                "table_clearance_mm": None if r.table_clearance_mm is None else round(r.table_clearance_mm, 2),
                "keep_out_clearance_mm": None if r.keep_out_clearance_mm is None else round(r.keep_out_clearance_mm, 2),
                "q_deg": [round(math.degrees(x), 3) for x in r.q_rad], "failures": r.failures,
            } for r in self.poses],
            "moves": [{"from": m.frm, "to": m.to, "max_joint_step_deg": round(m.max_joint_step_deg, 3), "joint": m.joint,
                       "time_s": round(m.time_s, 3), "path_joint_margin_deg": round(m.path_joint_margin_deg, 3),
                       "output_path_joint_margin_deg": round(m.output_path_joint_margin_deg, 3),
                       "config_step_deg": round(m.config_step_deg, 3),
                       "failures": m.failures} for m in self.moves],
        }


# -- the plan -------------------------------------------------------------------------------------
def commanded_poses(config: Any, twin: Any) -> list[PlanPose]:
    """The poses the config's actuation declares it can command (vistad.protocols.DeclaresPoses),
    in the order a trip visits them. InputError for an actuation that declares none (its poses
    are unknown: nothing could be checked) or whose plan cannot be made or read."""
    from vistad.errors import ConfigError

    sel = config.slots["actuation"]
    cls = sel.info.cls
    if not capability(cls, "actuation", "declares_poses"):
        raise InputError(f"[actuation] use = {sel.name!r}: the strategy does not declare the magnet poses it can command "
                         "(vistad.protocols.DeclaresPoses); the cell check cannot check them")
    try:
        poses = list(cls.commanded_poses(sel.options, twin, config))
    except ConfigError as e:
        raise InputError(str(e)) from None
    if not poses:
        raise InputError(f"[actuation] use = {sel.name!r}: declares no magnet pose; nothing to check")
    return poses


def plan_poses(twin: Any, actuation_options: Any, shift_mm: float) -> list[PlanPose]:
    """Every pose a milestone strategy (``rotation``, ``margin``) can ask for, in the order the
    trip visits them (module docstring): their ``commanded_poses``."""
    from vistad.plugins.actuation.base import Target, aimed_target
    from vistad.twin.actuator import ActuatorOptions, actuator_milestones

    acts = twin.actuator_milestones
    if not acts:
        # the actuation's own fallback (vistad.plugins.actuation.base.EventActuation)
        acts, _ = actuator_milestones(twin.milestones_mm, twin.tangents, twin.milestone_s_mm,
                                      ActuatorOptions(distance_mm=actuation_options.standoff_mm,
                                                      approach=tuple(actuation_options.standoff_direction)))
    targets = [Target.of_milestone(a) for a in acts]
    n = len(targets)
    s = np.asarray(twin.milestone_s_mm, dtype=float)
    out: list[PlanPose] = []
    for leg, sense, order in (("forward", 1, range(n)), ("return", -1, range(n - 1, -1, -1))):
        tag = "fwd" if sense > 0 else "ret"
        for i in order:
            base = targets[i]
            robot = np.asarray(twin.milestones_mm[i], dtype=float)
            home = PlanPose(f"m{i} {tag}", i, float(s[i]), leg, "milestone", base.position_mm, base.spin_axis, robot)
            out.append(home)
            if shift_mm > 0.0:
                magnet = base.position_mm + shift_mm * sense * base.field_axis
                t = aimed_target(robot, magnet, base.field_axis, like_spin_axis=base.spin_axis, margin_mm=shift_mm)
                out.append(PlanPose(f"m{i} {tag} {'+' if sense > 0 else '-'}{shift_mm:g}mm", i, float(s[i]), leg,
                                    "shift", t.position_mm, t.spin_axis, robot))
                out.append(home)   # the release back to the milestone pose
    return out


# -- geometry helpers -------------------------------------------------------------------------------
def _body_points(frames: np.ndarray, M_magnet: np.ndarray, link_r: float, magnet_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Clearance points (base mm) along shoulder-elbow-wrist-flange-magnet and their radii."""
    chain = [frames[1, :3, 3], frames[3, :3, 3], frames[5, :3, 3], frames[7, :3, 3], M_magnet[:3, 3]]
    pts, rad = [], []
    for a, b in zip(chain[:-1], chain[1:]):
        k = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / _SAMPLE_MM)))
        for u in np.linspace(0.0, 1.0, k, endpoint=False):
            pts.append(a + u * (b - a))
            rad.append(link_r)
    pts.append(chain[-1])
    rad.append(magnet_r)
    return np.array(pts), np.array(rad)


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance (mm) of points (K, 3) to an axis-aligned box: negative inside."""
    outside = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
    inside = np.minimum(p - lo, hi - p).min(axis=1)
    return np.where(inside > 0.0, -inside, outside)


def _joint_margin(q: np.ndarray) -> tuple[float, int]:
    m = np.minimum(q - _LO, _HI - q)
    j = int(np.argmin(m))
    return math.degrees(float(m[j])), j


class _Arm:
    """The FRI output's view of the cell: frames, limits and the IK step it runs."""

    def __init__(self, fri: Any, cell: CellOptions, M_base_twin: np.ndarray, M_flange_magnet: np.ndarray) -> None:
        self.fri = fri
        self.cell = cell
        self.M_bt = M_base_twin
        self.M_fm = M_flange_magnet
        self.M_mf = np.linalg.inv(M_flange_magnet)
        self.q_rest = cell.start_q_rad
        self.free_axis = (M_flange_magnet[:3, :3] @ _Z) if getattr(fri, "free_twist", False) else None
        # with a free twist the IK turns about the magnet's own axis (as the fri output does), so an
        # off-axis magnet stays on target while the wrist twists
        self.tool_point_mm = M_flange_magnet[:3, 3].copy() if self.free_axis is not None else None
        self.vscale = float(fri.joint_velocity_margin)
        self.v_mm_s = float(fri.v_max_mm_s)
        self.w_rad_s = math.radians(float(fri.w_max_deg_s))
        self.boxes = cell.boxes()
        # IK seeds besides the previous configuration: the start posture and a few fixed
        # perturbations of it (deterministic, so the check gives the same answer every run)
        rng = np.random.default_rng(0)
        self.seeds = [self.q_rest] + [np.clip(self.q_rest + rng.normal(0.0, 0.6, 7), _LO, _HI) for _ in range(3)]

    def magnet(self, q: np.ndarray) -> np.ndarray:
        return kinematics.fk(q) @ self.M_fm

    def singular_mm(self, q: np.ndarray) -> float:
        frames = kinematics.fk_all(q)
        J = kinematics.jacobian(q).copy()
        if self.free_axis is not None:
            a = frames[-1][:3, :3] @ self.free_axis
            J[3:] = J[3:] - np.outer(a, a @ J[3:])
        J[3:] *= kinematics.ROT_WEIGHT_MM
        s = np.linalg.svd(J, compute_uv=False)
        return float(s[4] if self.free_axis is not None else s[5])

    def clearances(self, q: np.ndarray) -> tuple[float | None, float | None, str]:
        """(table clearance, keep-out clearance, the nearest box's name), mm, base frame."""
        if self.cell.table_point_mm is None and not self.boxes:
            return None, None, ""
        frames = kinematics.fk_all(q)
        pts, rad = _body_points(frames, frames[-1] @ self.M_fm, self.cell.link_radius_mm, self.cell.magnet_radius_mm)
        table = None
        if self.cell.table_point_mm is not None:
            n = np.asarray(self.cell.table_normal, dtype=float)
            n = n / np.linalg.norm(n)
            table = float(np.min((pts - np.asarray(self.cell.table_point_mm)) @ n - rad))
        keep, name = None, ""
        for b in self.boxes:
            c = float(np.min(_box_distance(pts, b.min_mm, b.max_mm) - rad))
            if keep is None or c < keep:
                keep, name = c, b.name
        return table, keep, name

    def solve(self, M_magnet: np.ndarray, q_prev: np.ndarray) -> tuple[np.ndarray, bool]:
        """A configuration for the magnet pose ``M_magnet`` (base): within the joint limits minus
        the margin and clear of singularities if one is found, nearest ``q_prev`` among those.

        Tried first from ``q_prev`` (continuity); then from the start configuration and, with
        ``free_twist``, at other turns about the magnet axis (the redundancy the output may use).
        Returns (q, reached); q is the best found, or ``q_prev`` when nothing reaches the pose.
        """
        need = self.cell.joint_margin_deg
        twists = (0.0,) if self.free_axis is None else (0.0, 60.0, -60.0, 120.0, -120.0, 180.0)
        best: tuple[tuple, np.ndarray] | None = None
        for tw in twists:
            M = M_magnet.copy()
            if tw:
                M[:3, :3] = M[:3, :3] @ Rotation.from_rotvec(math.radians(tw) * _Z).as_matrix()
            T = M @ self.M_mf
            for k, seed in enumerate((q_prev, *self.seeds)):
                r = kinematics.ik(T, seed, q_prev if k == 0 else seed, max_iter=40, tol_mm=0.01, tol_rad=1e-5)
                if not r.ok:
                    continue
                m = _joint_margin(r.q)[0]
                feasible = m >= need and self.singular_mm(r.q) >= self.cell.min_singular_mm
                step = float(np.max(np.abs(r.q - q_prev)))
                key = (not feasible, step if feasible else -m)
                if best is None or key < best[0]:
                    best = (key, r.q)
                if feasible and (k == 0 and tw == 0.0 or step < _NEAR_RAD):
                    return r.q, True   # the continuous (or a nearby) solution is within the margin
        if best is None:
            return np.asarray(q_prev, dtype=float).copy(), False
        return best[1], True

    def joint_motion(self, q0: np.ndarray, q1: np.ndarray, M_from: np.ndarray, M_to: np.ndarray) -> tuple[float, float, float]:
        """The joint-space move q0 -> q1: (time s at the speed limits, the smallest joint margin
        (deg) and table/keep-out clearance (mm, inf if none) on the way)."""
        dq = np.asarray(q1) - np.asarray(q0)
        t_joint = float(np.max(np.abs(dq) / (kinematics.JOINT_VMAX_RAD_S * self.vscale)))
        dist = float(np.linalg.norm(M_to[:3, 3] - M_from[:3, 3]))
        ang = float((Rotation.from_matrix(M_to[:3, :3]) * Rotation.from_matrix(M_from[:3, :3]).inv()).magnitude())
        t_cart = max(dist / self.v_mm_s, ang / self.w_rad_s)
        k = max(1, int(math.ceil(math.degrees(float(np.max(np.abs(dq)))) / 2.0)))
        margin, clear = math.inf, math.inf
        for u in np.linspace(0.0, 1.0, k + 1)[1:]:
            q = q0 + u * dq
            margin = min(margin, _joint_margin(q)[0])
            for c in self.clearances(q)[:2]:
                if c is not None:
                    clear = min(clear, c)
        return max(t_joint, t_cart), margin, clear

    def follow(self, q0: np.ndarray, M_from: np.ndarray, M_to: np.ndarray) -> tuple[np.ndarray, bool, float, float, float, float]:
        """Track the straight magnet path M_from -> M_to (lerp + slerp) with the output's IK step.

        Returns (q at the end, tracked, residual mm at the end, time s, the smallest joint margin
        on the way (deg), the smallest table/keep-out clearance on the way (mm, inf if none)).
        """
        p0, p1 = M_from[:3, 3], M_to[:3, 3]
        R = Rotation.from_matrix(np.stack([M_from[:3, :3], M_to[:3, :3]]))
        dist = float(np.linalg.norm(p1 - p0))
        ang = float((R[1] * R[0].inv()).magnitude())
        k = max(1, int(math.ceil(max(dist / self.cell.path_step_mm, math.degrees(ang) / 1.0))))
        us = np.linspace(1.0 / k, 1.0, k)
        Rs = Slerp([0.0, 1.0], R)(us).as_matrix()   # one call for the whole path (scipy per call costs ~0.3 ms)
        dt = max(dist / self.v_mm_s, ang / self.w_rad_s) / k
        dt = max(dt, 1e-3)
        q = np.asarray(q0, dtype=float)
        t_total = 0.0
        worst_margin = math.inf
        worst_clear = math.inf
        vmax = kinematics.JOINT_VMAX_RAD_S * self.vscale
        residual = 0.0
        for u, Ru in zip(us, Rs):
            M = np.eye(4)
            M[:3, :3] = Ru
            M[:3, 3] = p0 + u * (p1 - p0)
            step = kinematics.ik_step(M @ self.M_mf, q, self.q_rest, dt, self.vscale, iterations=5,
                                      track_tol_mm=float(self.fri.track_tol_mm), track_tol_deg=float(self.fri.track_tol_deg),
                                      nullspace_gain_per_s=float(self.fri.nullspace_gain_per_s),
                                      free_axis=self.free_axis, tool_point_mm=self.tool_point_mm, keep_on_fail=False)
            qn = np.asarray(step.q_next, dtype=float)
            t_total += max(dt, float(np.max(np.abs(qn - q) / vmax)))
            q = qn
            residual = float(step.residual_mm)
            worst_margin = min(worst_margin, _joint_margin(q)[0])
            if not step.ok:
                return q, False, residual, t_total, worst_margin, worst_clear
        return q, True, residual, t_total, worst_margin, worst_clear


# -- the check ---------------------------------------------------------------------------------------
def check_cell(config: Any, *, twin: Any = None) -> CellReport:
    """Check every pose the plan of ``config`` (a :class:`vistad.config.Config`) can ask for.

    Raises InputError for a config the check cannot read (no twin, a bad cell file). A config
    without an arm output (``fri`` not in ``[output] use``) returns an ok report with ``skipped``
    set: there is no arm to check.
    """
    cell: CellOptions = config.settings.get("cell") or CellOptions()
    fri_sel = next((s for s in config.outputs if s.name == "fri"), None)
    if fri_sel is None:
        return CellReport([], [], [], skipped="no arm output: [output] use has no 'fri'")
    fri = fri_sel.options
    if twin is None:
        if not config.navigation.twin:
            raise InputError(f"{config.path}: [navigation] twin is not set: the cell check needs the plan's twin")
        from vistad.twin.model import Twin

        twin = Twin.load(config.resolve(config.navigation.twin))
    act = config.slots["actuation"].options
    shift = float(getattr(act, "shift_mm", 0.0) or 0.0)   # for the report's settings only
    # a strategy that keeps the magnet off the vessel (planned: route_clearance_mm) is held to it
    # at every declared pose (rev16 F2: a stall shift 21 mm from another turn of the helix)
    clearance = getattr(act, "route_clearance_mm", None)
    centerline = np.asarray(twin.centerline_mm, dtype=float)
    where = f"{config.path}: [output.fri]"
    M_fm = np.array(pose_from_config(fri.flange_to_magnet, f"{where} flange_to_magnet").matrix)
    M_bt = _base_from_twin(config, fri, where, M_fm, cell)
    arm = _Arm(fri, cell, M_bt, M_fm)
    safety = config.safety
    lo_ws = np.asarray(safety.workspace_min_mm, dtype=float)
    hi_ws = np.asarray(safety.workspace_max_mm, dtype=float)

    try:
        poses = commanded_poses(config, twin)
    except InputError as e:
        # the daemon refuses to arm on a failed report: a plan that cannot be checked is not armed
        return CellReport([], [], [CellFailure(f"[actuation] {config.slots['actuation'].name}", -1, (str(e),))],
                          settings={"shift_mm": shift})
    q = cell.start_q_rad.copy()
    if not kinematics.within_limits(q):
        raise InputError(f"{config.path}: [cell] start_q_deg = {list(cell.start_q_deg)}: outside the joint limits")
    M_cur = arm.magnet(q)           # the output's interpolator starts at the measured pose
    R_cur = Rotation.from_matrix(M_cur[:3, :3])
    prev_label = "start"
    results: list[PoseResult] = []
    moves: list[MoveResult] = []
    warnings: list[str] = []
    near_limit: list[tuple[str, float]] = []   # poses the output's own IK reaches near a limit
    failures: dict[str, CellFailure] = {}
    allow_flip = bool(getattr(fri, "allow_axis_flip", True))
    R_bt = M_bt[:3, :3]
    q_trk = q.copy()                # the output's own IK, followed along the Cartesian path
    for pp in poses:
        p_base = R_bt @ pp.magnet_mm + M_bt[:3, 3]
        a_base = R_bt @ (pp.spin_axis / np.linalg.norm(pp.spin_axis))
        R_new, _ = min_rotation_aligning(R_cur, _Z, a_base, allow_flip=allow_flip)
        M_to = np.array(Pose(p_base, R_new).matrix)
        # 1. what the fri output's IK does on the way there (its joints drift with the path)
        q_trk_from = q_trk
        q_trk, tracked, residual, t_trk, trk_margin, _ = arm.follow(q_trk, M_cur, M_to)
        # 2. is there a configuration within limits minus the margin (and clear of singularities)?
        q_end, reached = arm.solve(M_to, q)
        # 3. the joint-space motion from the previous configuration to it
        t_s, path_margin, path_clear = arm.joint_motion(q, q_end, M_cur, M_to)
        # the joint step the arm really makes is the output's (it tracks continuously); the step
        # between the configurations found here can be a reconfiguration the output never does
        dq = np.abs(q_trk - q_trk_from)
        jstep = int(np.argmax(dq))
        mv = MoveResult(prev_label, pp.label, math.degrees(float(dq[jstep])), _JOINTS[jstep], max(t_s, t_trk),
                        path_margin, trk_margin, math.degrees(float(np.max(np.abs(q_end - q)))))
        if reached and path_margin < cell.joint_margin_deg:
            mv.failures.append(f"on the way from {prev_label} a joint comes {path_margin:.1f} deg from its limit (needs {cell.joint_margin_deg:g})")
        if path_clear < 0.0:
            mv.failures.append(f"on the way from {prev_label} the arm enters the table or a keep-out clearance ({path_clear:.0f} mm)")
        if not tracked:
            mv.failures.append(f"the fri output's IK loses track on the way from {prev_label} ({residual:.1f} mm short: "
                               "a joint limit in the way, or the joints too slow for the Cartesian speed limits)")
        elif trk_margin < cell.joint_margin_deg:
            near_limit.append((pp.label, trk_margin))
        # the pose itself
        jm, jj = _joint_margin(q_end)
        dist = float(np.linalg.norm(pp.magnet_mm - pp.robot_mm))
        ws = float(min(np.min(pp.magnet_mm - lo_ws), np.min(hi_ws - pp.magnet_mm)))
        table, keep, box = arm.clearances(q_end)
        res = PoseResult(pp, reached, q_end, jm, _JOINTS[jj], arm.singular_mm(q_end), dist, ws, table, keep)
        if not reached:
            res.failures.append("out of reach: no IK solution for this magnet pose")
        elif jm < cell.joint_margin_deg:
            res.failures.append(f"joint {_JOINTS[jj]} {jm:.1f} deg from its limit (needs {cell.joint_margin_deg:g}; no configuration with more found)")
        if reached and res.singular_mm < cell.min_singular_mm:
            res.failures.append(f"near a singularity (sigma_min {res.singular_mm:.0f} < {cell.min_singular_mm:g} mm/rad)")
        if not safety.min_distance_mm <= dist <= safety.max_distance_mm:
            res.failures.append(f"magnet {dist:.1f} mm from the robot, outside {safety.min_distance_mm:g}..{safety.max_distance_mm:g} mm")
        if ws < 0.0:
            res.failures.append(f"magnet {[round(float(x), 1) for x in pp.magnet_mm]} outside the [safety] workspace box by {-ws:.1f} mm")
        if clearance is not None:
            dv = float(np.sqrt(((centerline - pp.magnet_mm) ** 2).sum(-1).min()))
            if dv < float(clearance) - 0.05:
                res.failures.append(f"magnet centre {dv:.1f} mm from the vessel centerline (route_clearance_mm {float(clearance):g})")
        if table is not None and table < 0.0:
            res.failures.append(f"the arm or magnet is {-table:.0f} mm into the table clearance")
        if keep is not None and keep < 0.0:
            res.failures.append(f"the arm or magnet is {-keep:.0f} mm into keep-out box {box!r}")
        results.append(res)
        moves.append(mv)
        bad = res.failures + mv.failures
        if bad and pp.label not in failures:
            failures[pp.label] = CellFailure(_describe(pp), pp.milestone, tuple(bad))
        # the plan goes on from the pose it asked for; the joints from the configuration found
        q = q_end
        M_cur, R_cur = M_to, R_new
        prev_label = pp.label
    if near_limit:
        labels = list(dict.fromkeys(label for label, _ in near_limit))
        worst = min(m for _, m in near_limit)
        warnings.append(f"the fri output's own IK path comes within {worst:.1f} deg of a joint limit on the way to "
                        f"{len(labels)} pose(s) ({', '.join(labels)}); a configuration with {cell.joint_margin_deg:g} deg "
                        "exists at each, but the output's incremental IK does not seek it")
    # the table lists each distinct pose once (the release back to a milestone pose repeats it)
    unique: dict[str, PoseResult] = {}
    for r in results:
        unique.setdefault(r.pose.label, r)
    move_into = {}
    for m in moves:
        if m.to not in move_into or m.failures:
            move_into[m.to] = m
    return CellReport(list(unique.values()), list(move_into.values()), list(failures.values()),
                      warnings=warnings, settings={"base_from_twin": M_bt.tolist(), "shift_mm": shift,
                                "joint_margin_deg": cell.joint_margin_deg})


_KIND_NAMES = {"milestone": "actuator pose", "pose": "plan pose", "shift": "margin shift", "via": "waypoint of a routed move"}


def _describe(pp: PlanPose) -> str:
    what = _KIND_NAMES.get(pp.kind, pp.kind)
    return f"milestone {pp.milestone} (s = {pp.s_mm:.1f} mm, {pp.leg} trip, {what}, '{pp.label}')"


def _base_from_twin(config: Any, fri: Any, where: str, M_fm: np.ndarray, cell: CellOptions) -> np.ndarray:
    """T_base_twin the way the fri output reads it (``anchor``; a ``cell`` file when the output has one)."""
    # ``cell`` is the fri output's option for a CELL.json (helper h11 adds it): read it when present
    cell_file = getattr(fri, "cell", None)
    if cell_file:
        from vistad.cell.model import load_cell

        T = np.array(load_cell(config.resolve(cell_file)).base_from_twin.matrix)
    else:
        T = np.array(pose_from_config(fri.base_from_twin, f"{where} base_from_twin").matrix)
    if fri.anchor == "base":
        return T
    # anchor = "connection": base_from_twin is relative to the magnet at the start configuration
    return kinematics.fk(cell.start_q_rad) @ M_fm @ T


# -- the margins plot ------------------------------------------------------------------------------
def write_plot(report: CellReport, path: str | Path, cell: CellOptions, safety: Any) -> Path:
    """A PNG of the per-milestone margins along s (matplotlib, Agg): joint margin, manipulability,
    distance-band and workspace margins, clearances; the thresholds dashed; failures marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    rows = report.poses
    panels = [
        ("joint margin (deg)", lambda r: r.joint_margin_deg, cell.joint_margin_deg),
        ("sigma_min (mm/rad)", lambda r: r.singular_mm, cell.min_singular_mm),
        ("distance band margin (mm)", lambda r: min(r.distance_mm - safety.min_distance_mm, safety.max_distance_mm - r.distance_mm), 0.0),
        ("workspace box margin (mm)", lambda r: r.workspace_margin_mm, 0.0),
    ]
    if any(r.table_clearance_mm is not None for r in rows):
        panels.append(("table clearance (mm)", lambda r: r.table_clearance_mm, 0.0))
    if any(r.keep_out_clearance_mm is not None for r in rows):
        panels.append(("keep-out clearance (mm)", lambda r: r.keep_out_clearance_mm, 0.0))
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.0 * len(panels)), sharex=True)
    styles = {("forward", "milestone"): ("o-", "fwd"), ("forward", "shift"): ("^:", "fwd shift"),
              ("return", "milestone"): ("s-", "ret"), ("return", "shift"): ("v:", "ret shift")}
    failed = {f.pose for f in report.failures}
    for ax, (title, get, thr) in zip(np.atleast_1d(axes), panels):
        for key, (style, label) in styles.items():
            sel = [r for r in rows if (r.pose.leg, r.pose.kind) == key]
            if not sel:
                continue
            ax.plot([r.pose.s_mm for r in sel], [get(r) for r in sel], style, ms=3, lw=1, label=label)
        bad = [r for r in rows if r.failures]
        if bad:
            ax.plot([r.pose.s_mm for r in bad], [get(r) for r in bad], "rx", ms=8, label="fails")
        ax.axhline(thr, color="k", ls="--", lw=0.8)
        ax.set_ylabel(title, fontsize=8)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7, ncol=5, loc="best")
    np.atleast_1d(axes)[-1].set_xlabel("arc length s of the milestone (mm)")
    fig.suptitle(f"vistad cell check: {'PASS' if report.ok else f'FAIL ({len(failed)} poses)'}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    try:
        fig.savefig(tmp, dpi=90)
        tmp.replace(path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path
