"""Field-aware magnet placement: the fewest magnet poses that keep the field's rotation axis AT
THE ROBOT on the vessel tangent over the whole path (``vistad twin plan``).

Why: the field of a spinning magnet rotates, at the robot, about omega_h ∝ (1.5 p̂p̂ᵀ - I) Omega
(p = robot - magnet; :mod:`vistad.twin.fieldmodel`), which changes as the robot moves past a
FIXED magnet. A well-chosen pose keeps omega_h within the retention tolerance of the local
tangent over a long stretch of s, so the arm need not move at every milestone.

For each pose the planner chooses the magnet centre P and the spin axis Omega (twin frame, mm)
subject to, at every path sample of its stretch (planner's own dipole model):

* mismatch(omega_h, sense * t) <= tolerance: acos(retention) (cos model: 18.19 deg at 95 %)
  minus ``margin_deg``;
* magnet-robot distance inside [min_distance_mm, max_distance_mm] shrunk by ``band_margin_mm``;
* the weakest rotating field component in the robot's cross-section >= ``min_field_mT`` (the
  step-out floor);
* |axial pull| <= ``max_pull_mN`` (a magnet the robot must leave must not hold it back);
* P inside the workspace box; consecutive poses at most ``max_move_mm`` apart (the command
  validator's ``max_step_mm`` less the stall margin's shift, so a release from a shifted pose to
  the next pose is never a rejected jump);
* with a cell transform: reachable by the LBR Med 7 (damped-least-squares IK of
  :mod:`vistad.io.kinematics`, the magnet's twist about its spin axis free, both spin-axis
  signs) with every joint ``joint_margin_deg`` inside its limits.

**Fewest poses.** Greedy over stretches along s: from the start of the uncovered path, the pose
whose feasible stretch reaches farthest. For covering a line by intervals this greedy choice is
optimal (any cover's k-th interval ends no later than the greedy k-th), so the count is the
fewest given the per-stretch search. The search: a vectorised sweep over candidate positions
(anchors ahead of the stretch start x distances x directions, Omega exact at the anchor), then
the best few extended by SLSQP (minimise the largest normalised violation over the stretch,
epigraph form) with bisection on the stretch end. Consecutive stretches overlap by
``overlap_mm``; the switch point s_j is the middle of the overlap and the strategy changes pose
only ``hysteresis_mm`` past it (forward at s_j + h, backward at s_j - h). Finally each pose is
**centred**: re-optimised to minimise its worst violation over the stretch it actually holds.

The plan reports per pose the stretch, switch points, worst mismatch, distances, field and
joints, and along s (every ``step_mm``) the mismatch and retention cos(theta) of the pose that
holds there (in the hysteresis band, the worse of the two). Written atomically as strict JSON.
"""

from __future__ import annotations

import hashlib
import math
import time
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from scipy.optimize import minimize

from vistad.errors import InputError
from vistad.twin.fieldmodel import evaluate, spin_axes_for, unit
from vistad.twin.model import Twin, write_json_atomic
from vistad.twin.spacing import true_tangents

log = structlog.get_logger(__name__)

PLAN_FORMAT = "vistad-plan"
PLAN_FORMAT_VERSION = 1
_Q_REST_DEG = (0.0, 30.0, 0.0, -90.0, 0.0, 60.0, 0.0)   # the arm's usual start posture


@dataclass(frozen=True)
class PlanOptions:
    """Planner settings (lengths mm, angles deg, fields mT, forces mN; twin frame)."""

    retention: float = 0.95
    margin_deg: float = 1.0
    min_distance_mm: float = 60.0
    max_distance_mm: float = 130.0
    band_margin_mm: float = 5.0
    workspace_min_mm: tuple[float, float, float] | None = None   # None: the twin's box +- 150 mm
    workspace_max_mm: tuple[float, float, float] | None = None
    min_field_mT: float = 8.0
    max_pull_mN: float | None = 0.3
    magnet_moment_Am2: float = 143.0     # 50 mm N52 cube (PHYSICS 2.1)
    robot_moment_Am2: float = 6e-4       # PHYSICS 1.2 estimate
    overlap_mm: float = 6.0
    hysteresis_mm: float = 1.5
    step_mm: float = 1.0
    max_stretch_mm: float = 200.0
    max_move_mm: float = 35.0            # safety max_step_mm 60 less the 25 mm stall shift
    joint_margin_deg: float = 10.0
    base_from_twin: tuple[tuple[float, ...], ...] | None = None     # 4x4 T_base_twin (mm)
    flange_to_magnet: tuple[tuple[float, ...], ...] | None = None   # 4x4 T_flange_magnet (mm)
    q_rest_deg: tuple[float, ...] = _Q_REST_DEG
    free_twist: bool = False             # the FRI output's free_twist (IK leaves the magnet's twist free)

    @property
    def tolerance_deg(self) -> float:
        return math.degrees(math.acos(self.retention)) - self.margin_deg

    def check(self) -> None:
        if not 0.0 < self.retention < 1.0:
            raise InputError(f"plan: retention {self.retention!r}: expected a fraction in (0, 1)")
        if not 0.0 <= self.margin_deg < math.degrees(math.acos(self.retention)):
            raise InputError(f"plan: margin_deg {self.margin_deg!r}: expected 0 <= margin < the tolerance")
        lo, hi = self.min_distance_mm + self.band_margin_mm, self.max_distance_mm - self.band_margin_mm
        if not (0.0 < lo < hi):
            raise InputError(f"plan: distance band {self.min_distance_mm}..{self.max_distance_mm} mm less the "
                             f"{self.band_margin_mm} mm margin is empty; expected min < max")
        if not (self.step_mm > 0 and self.overlap_mm > 2 * self.hysteresis_mm >= 0):
            raise InputError("plan: expected step_mm > 0 and overlap_mm > 2 * hysteresis_mm >= 0")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["tolerance_deg"] = round(self.tolerance_deg, 4)
        for k in ("base_from_twin", "flange_to_magnet"):
            if d[k] is not None:
                d[k] = [[round(float(x), 6) for x in row] for row in d[k]]
        return d


@dataclass(frozen=True)
class PlannedPose:
    """One magnet pose and the stretch of s it holds (twin frame)."""

    position_mm: np.ndarray
    spin_axis: np.ndarray
    motor_sign: int           # +1: a positive motor spin turns the field at the robot about +t
    s_from_mm: float          # the stretch it holds (between its switch points, hysteresis out)
    s_to_mm: float
    feasible_from_mm: float   # where all constraints hold (contains the stretch)
    feasible_to_mm: float
    worst_mismatch_deg: float
    min_field_mT: float
    distance_mm: tuple[float, float]
    max_pull_mN: float
    joints_deg: tuple[float, ...] | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "position_mm": [round(float(x), 4) for x in self.position_mm],
            "spin_axis": [round(float(x), 7) for x in self.spin_axis],
            "motor_sign": int(self.motor_sign),
            "stretch_mm": [round(self.s_from_mm, 3), round(self.s_to_mm, 3)],
            "feasible_mm": [round(self.feasible_from_mm, 3), round(self.feasible_to_mm, 3)],
            "worst_mismatch_deg": round(self.worst_mismatch_deg, 3),
            "min_field_mT": round(self.min_field_mT, 3),
            "distance_mm": [round(self.distance_mm[0], 2), round(self.distance_mm[1], 2)],
            "max_pull_mN": round(self.max_pull_mN, 4),
            "joints_deg": None if self.joints_deg is None else [round(float(q), 3) for q in self.joints_deg],
        }


@dataclass(frozen=True)
class Plan:
    poses: tuple[PlannedPose, ...]
    switch_s_mm: tuple[float, ...]      # len(poses) - 1 switch points
    hysteresis_mm: float
    length_mm: float
    twin_id: str
    profile_s_mm: np.ndarray
    profile_mismatch_deg: np.ndarray
    options: dict[str, Any] = field(default_factory=dict)
    plan_s: float = 0.0

    @property
    def worst_mismatch_deg(self) -> float:
        return float(self.profile_mismatch_deg.max())

    @property
    def min_retention(self) -> float:
        return float(np.cos(np.radians(self.worst_mismatch_deg)))

    def pose_index(self, s_mm: float, current: int | None = None) -> int:
        """The pose holding at ``s_mm``: from ``current``, change only past a switch point by
        the hysteresis (forward at s_j + h, backward at s_j - h); None: the plain rule."""
        sw = np.asarray(self.switch_s_mm, dtype=float)
        if current is None or not 0 <= current < len(self.poses):
            return int(np.searchsorted(sw, s_mm, side="left"))
        h = self.hysteresis_mm
        up = int(np.searchsorted(sw + h, s_mm, side="left"))
        down = int(np.searchsorted(sw - h, s_mm, side="right"))
        if up > current:
            return up
        if down < current:
            return down
        return int(current)

    def to_json(self) -> dict[str, Any]:
        ret = np.cos(np.radians(self.profile_mismatch_deg))
        return {
            "format": PLAN_FORMAT,
            "format_version": PLAN_FORMAT_VERSION,
            "twin_id": self.twin_id,
            "length_mm": round(self.length_mm, 4),
            "rule": "fewest fixed magnet poses keeping the field rotation axis at the robot within tolerance of the "
                    "tangent (greedy farthest-reaching stretches, centred); switch at s_j +- hysteresis",
            "poses": [p.to_json() for p in self.poses],
            "switch_s_mm": [round(s, 3) for s in self.switch_s_mm],
            "hysteresis_mm": self.hysteresis_mm,
            "worst_mismatch_deg": round(self.worst_mismatch_deg, 4),
            "min_retention": round(self.min_retention, 5),
            "retention_along_s": {
                "s_mm": [round(float(s), 3) for s in self.profile_s_mm],
                "mismatch_deg": [round(float(x), 3) for x in self.profile_mismatch_deg],
                "retention": [round(float(x), 5) for x in ret],
                "model": "cos(theta)",
            },
            "options": self.options,
            "plan_s": round(self.plan_s, 3),
        }

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path, twin: Twin | None = None, expect: "PlanExpect | None" = None) -> "Plan":
        """Read a PLAN.json strictly (:meth:`from_json`). NaN/Infinity are read so that the
        error can name their key (they are then refused like any other bad number)."""
        import json

        path = Path(path)
        from vistad import jsonio

        data = jsonio.read_bytes(path, "plan file")
        try:
            raw = json.loads(data.decode("utf-8-sig"))
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a UTF-8 text file; expected a vistad plan (JSON)") from None
        except (json.JSONDecodeError, RecursionError, ValueError) as e:
            raise InputError(f"{path}: cannot read plan file (not JSON: {e})") from None
        return cls.from_json(raw, source=str(path), twin=twin, expect=expect)

    @classmethod
    def from_json(cls, raw: Any, source: str = "<plan>", twin: Twin | None = None,
                  expect: "PlanExpect | None" = None) -> "Plan":
        """A plan from its JSON, every key checked: one line ``SOURCE: key 'K' = V, expected E``
        for a wrong type, a non-finite number (anywhere in the file), a reversed stretch, a
        switch point outside the stretches or [0, L], a plan for another twin (its ``twin_id``,
        its ``length_mm``) and, with ``expect``, another cell or band or a pose outside the
        effective [safety] workspace/band or nearer the vessel than the band's minimum."""
        from vistad.jsonio import Node, _find_nonfinite

        root = Node(raw, source).expect_object("a vistad plan (a JSON object)")
        if root.string("format", None) != PLAN_FORMAT:
            raise InputError(f"{source}: not a vistad plan (expected \"format\": \"{PLAN_FORMAT}\")")
        bad = _find_nonfinite(raw)
        if bad is not None:
            where, value = bad
            key = where.lstrip(".")
            parent = _parent_value(raw, key)
            raise InputError(f"{source}: key '{_short_key(key)}' = {_fmt_json(parent)}, expected finite numbers (JSON has no NaN or Infinity)")
        root.integer("format_version", choices=(PLAN_FORMAT_VERSION,))
        tid = root.string("twin_id")
        if twin is not None and tid != twin_id(twin):
            raise InputError(f"{source}: key 'twin_id' = {tid!r} does not match the twin "
                             f"({twin_id(twin)}); expected a plan made for this twin (vistad twin plan)")
        length = root.number("length_mm", positive=True, unit="mm")
        if twin is not None:
            L = float(twin_length_mm(twin))
            if abs(length - L) > 1e-2:
                raise InputError(f"{source}: key 'length_mm' = {length:g}, expected the twin's length {L:.4f} mm")
        h = root.number("hysteresis_mm", minimum=0.0, maximum=20.0, unit="mm")
        nodes = root.items("poses", min_len=1)
        if not nodes:
            raise InputError(f"{source}: key 'poses' = [], expected at least one pose")
        poses = []
        for n in nodes:
            pos = n.array("position_mm", (3,))
            spin = n.array("spin_axis", (3,))
            norm = float(np.linalg.norm(spin))
            if abs(norm - 1.0) > 1e-3:
                raise InputError(f"{source}: key '{n.key_path('spin_axis')}' = {spin.tolist()}, expected a unit vector (norm {norm:.4f})")
            sign = n.integer("motor_sign", choices=(1, -1))
            if not isinstance(n.value["motor_sign"], int):   # 1.0 is not a sign
                raise InputError(f"{source}: key '{n.key_path('motor_sign')}' = {n.value['motor_sign']!r}, expected 1 or -1")
            a, b = _pair(n, "stretch_mm", 0.0, length)
            fa, fb = _pair(n, "feasible_mm", 0.0, length)
            if not (fa <= a + 2e-3 and b <= fb + 2e-3):
                raise InputError(f"{source}: key '{n.key_path('feasible_mm')}' = {[fa, fb]}, expected a range containing "
                                 f"'{n.key_path('stretch_mm')}' = {[a, b]}")
            d0, d1 = _pair(n, "distance_mm", 0.0, None)
            worst = n.number("worst_mismatch_deg", minimum=0.0, maximum=180.0, unit="deg")
            field_mT = n.number("min_field_mT", minimum=0.0, unit="mT")
            pull = n.number("max_pull_mN", minimum=0.0, unit="mN")
            joints = n.array("joints_deg", (7,), None, allow_null=True)
            poses.append(PlannedPose(pos, spin / norm, int(sign), a, b, fa, fb, worst, field_mT, (d0, d1), pull,
                                     None if joints is None else tuple(float(q) for q in joints)))
        sw_node = root.array("switch_s_mm", (len(poses) - 1,), expected=f"a list of {len(poses) - 1} switch points (one fewer than the poses)") \
            if len(poses) > 1 else np.asarray(root.sequence("switch_s_mm"), dtype=float)
        if len(poses) == 1 and len(sw_node):
            raise InputError(f"{source}: key 'switch_s_mm' = {sw_node.tolist()}, expected [] for a one-pose plan")
        sw = tuple(float(x) for x in sw_node)
        if poses[0].s_from_mm > 2e-3 or poses[-1].s_to_mm < length - 2e-3:
            raise InputError(f"{source}: key 'poses' stretches cover {poses[0].s_from_mm:g}..{poses[-1].s_to_mm:g} mm, "
                             f"expected the whole path 0..{length:g} mm")
        for k, x in enumerate(sw):
            lo_, hi_ = poses[k + 1].s_from_mm, poses[k].s_to_mm
            if not (-2e-3 <= x - h and x + h <= length + 2e-3 and (k == 0 or x > sw[k - 1])):
                raise InputError(f"{source}: key 'switch_s_mm[{k}]' = {x:g}, expected increasing points inside "
                                 f"[hysteresis, length - hysteresis] = [{h:g}, {length - h:g}] mm")
            if not (lo_ - 2e-3 <= x <= hi_ + 2e-3):
                raise InputError(f"{source}: key 'switch_s_mm[{k}]' = {x:g}, expected a point inside the overlap of "
                                 f"'poses[{k}].stretch_mm' and 'poses[{k + 1}].stretch_mm' ({lo_:g}..{hi_:g} mm)")
        prof = root.child("retention_along_s").expect_object()
        ps = prof.array("s_mm", (None,), min_rows=2)
        pm = prof.array("mismatch_deg", (len(ps),), expected=f"a list of {len(ps)} numbers (one per 'retention_along_s.s_mm')")
        opts = root.mapping("options", {}) or {}
        plan = cls(tuple(poses), sw, h, length, tid, ps, pm, dict(opts), root.number("plan_s", 0.0, minimum=0.0))
        if expect is not None:
            expect.check(plan, source)
            if twin is not None:
                expect.check_field(plan, twin, source)
        return plan


def _short_key(key: str) -> str:
    """'poses[1].feasible_mm[0]' -> 'poses[1].feasible_mm' (the key that holds the bad number)."""
    k = key
    while k.endswith("]") and "[" in k:
        k2 = k[: k.rindex("[")]
        if k2.endswith("]") or not k2:
            break
        return k2
    return k


def _parent_value(raw: Any, key: str) -> Any:
    import re

    short = _short_key(key)
    v = raw
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", short):
        v = v[int(part[1:-1])] if part.startswith("[") else v[part]
    return v


def _fmt_json(v: Any) -> str:
    def one(x):
        if isinstance(x, float) and not math.isfinite(x):
            return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
        if isinstance(x, list):
            return "[" + ", ".join(one(y) for y in x) + "]"
        return repr(x)
    r = one(v)
    return r if len(r) <= 80 else r[:77] + "..."


def _pair(n: Any, key: str, lo: float | None, hi: float | None) -> tuple[float, float]:
    """[from, to] with from <= to, both finite, inside [lo, hi] (mm)."""
    v = n.value.get(key) if isinstance(n.value, dict) else None
    rng = f" inside [{lo:g}, {hi:g}] mm" if lo is not None and hi is not None else (f" >= {lo:g} mm" if lo is not None else "")
    want = f"two finite numbers [from, to] with from <= to{rng}"
    if key not in n.value:
        raise InputError(f"{n.source}: missing key '{n.key_path(key)}'")
    ok = isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if ok:
        a, b = float(v[0]), float(v[1])
        tol = 1e-3
        ok = a <= b and (lo is None or a >= lo - tol) and (hi is None or b <= hi + tol)
    if not ok:
        raise InputError(f"{n.source}: key '{n.key_path(key)}' = {_fmt_json(v)}, expected {want}")
    return float(v[0]), float(v[1])


def twin_length_mm(twin: Twin) -> float:
    c = np.asarray(twin.centerline_mm, dtype=float)
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())


@dataclass(frozen=True)
class PlanExpect:
    """What a loaded plan must agree with: the effective config's cell and [safety] limits (twin
    frame, mm). ``vessel_clearance_mm``: no pose nearer the vessel centerline."""

    options: PlanOptions
    workspace_min_mm: np.ndarray
    workspace_max_mm: np.ndarray
    centerline_mm: np.ndarray
    vessel_clearance_mm: float
    compare_config: bool = True   # False: no config to compare the plan's cell and band with (defaults)

    def check(self, plan: "Plan", source: str) -> None:
        o, got = self.options, plan.options
        for key in ("min_distance_mm", "max_distance_mm") if self.compare_config else ():
            v = got.get(key)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and abs(float(v) - getattr(o, key)) <= 1e-6):
                raise InputError(f"{source}: key 'options.{key}' = {v!r}, but the effective config has [safety] {key} = "
                                 f"{getattr(o, key):g}: the plan was made for another distance band; re-plan with this config "
                                 "(`vistad twin plan TWIN.json -c CONFIG -o PLAN.json`)")
        for key in ("base_from_twin", "flange_to_magnet") if self.compare_config else ():
            v, want = got.get(key), getattr(o, key)
            same = (v is None and want is None)
            if v is not None and want is not None:
                try:
                    A = np.asarray(v, dtype=float)
                    same = A.shape == (4, 4) and bool(np.all(np.isfinite(A))) and \
                        float(np.max(np.abs(A - np.asarray(want, dtype=float)))) <= 1e-3
                except (TypeError, ValueError):
                    same = False
            if not same:
                w = None if want is None else [[round(float(x), 6) for x in row] for row in want]
                raise InputError(f"{source}: key 'options.{key}' = {_fmt_json(v)}, but the effective [output.fri] {key} is "
                                 f"{_fmt_json(w)}: the plan was made for another cell; re-plan with this config")
        lo, hi = o.min_distance_mm, o.max_distance_mm
        for j, p in enumerate(plan.poses):
            d0, d1 = p.distance_mm
            if not (lo - 1e-6 <= d0 and d1 <= hi + 1e-6):
                raise InputError(f"{source}: key 'poses[{j}].distance_mm' = {[d0, d1]}, expected inside the effective "
                                 f"[safety] band {lo:g}..{hi:g} mm")
            P = p.position_mm
            if np.any(P < self.workspace_min_mm - 1e-6) or np.any(P > self.workspace_max_mm + 1e-6):
                raise InputError(f"{source}: key 'poses[{j}].position_mm' = {np.round(P, 3).tolist()}, expected inside the "
                                 f"effective [safety] workspace {self.workspace_min_mm.tolist()}..{self.workspace_max_mm.tolist()} mm")
            dv = float(np.sqrt(((self.centerline_mm - P) ** 2).sum(-1).min()))
            if dv < self.vessel_clearance_mm:
                raise InputError(f"{source}: key 'poses[{j}].position_mm' = {np.round(P, 3).tolist()} is {dv:.1f} mm from "
                                 f"the vessel, expected at least {self.vessel_clearance_mm:g} mm (outside the vessel)")
        # the distances the plan claims are checked against the twin: a pose whose stretch the
        # robot crosses nearer than the band's minimum is refused whatever 'distance_mm' says
        s_c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.centerline_mm, axis=0), axis=1))])
        for j, p in enumerate(plan.poses):
            sel = (s_c >= p.feasible_from_mm - 1e-6) & (s_c <= p.feasible_to_mm + 1e-6)
            if not np.any(sel):
                continue
            d = np.linalg.norm(self.centerline_mm[sel] - p.position_mm, axis=1)
            if float(d.min()) < lo - 0.5 or float(d.max()) > hi + 0.5:
                raise InputError(f"{source}: key 'poses[{j}]' keeps the magnet {float(d.min()):.1f}..{float(d.max()):.1f} mm from "
                                 f"the robot over its feasible range {p.feasible_from_mm:g}..{p.feasible_to_mm:g} mm "
                                 f"(the twin's centerline), expected inside the effective [safety] band {lo:g}..{hi:g} mm")


    def check_field(self, plan: "Plan", twin: Twin, source: str) -> None:
        """Re-evaluate the field each pose makes at the robot over its feasible range, with the
        planner's own model (:func:`vistad.twin.fieldmodel.evaluate`, sense = ``motor_sign``) on
        the twin's path (rev16 F4: an edited spin axis or a flipped motor_sign loaded, and the
        run-time check trusted the claimed ``feasible_mm``). Refused, naming the key, when the
        field turns further from the tangent than the effective retention allows (or than the
        pose's stretch claims), or when the plan's retention is not the effective one."""
        o = self.options
        got = plan.options.get("retention")
        if self.compare_config and isinstance(got, (int, float)) and not isinstance(got, bool) and abs(float(got) - o.retention) > 1e-6:
            raise InputError(f"{source}: key 'options.retention' = {got!r}, but the effective [actuation.planned] retention is "
                             f"{o.retention:g}: re-plan with this config")
        step = plan.options.get("step_mm", o.step_mm)
        step = float(step) if isinstance(step, (int, float)) and not isinstance(step, bool) and step > 0 else o.step_mm
        path = _path(twin, step)
        tol = math.degrees(math.acos(o.retention))
        slack = 0.5   # deg: the planner's feasible range ends are sample points of its own path
        for j, p in enumerate(plan.poses):
            sel = (path.s >= p.feasible_from_mm - 1e-6) & (path.s <= p.feasible_to_mm + 1e-6)
            if not np.any(sel):
                continue
            ev = evaluate(p.position_mm[None], p.spin_axis[None], path.c[sel], path.t[sel], magnet_moment_Am2=o.magnet_moment_Am2,
                          robot_moment_Am2=o.robot_moment_Am2, sense=np.array([float(p.motor_sign)]), with_pull=False)
            m = ev["mismatch_deg"][0]
            worst = float(m.max())
            if worst > tol + slack:
                k = int(np.argmax(m))
                key = "motor_sign" if worst > 90.0 else "spin_axis"
                value = int(p.motor_sign) if key == "motor_sign" else np.round(p.spin_axis, 4).tolist()
                raise InputError(f"{source}: key 'poses[{j}].{key}' = {value}: the field at the robot turns up to {worst:.1f} deg "
                                 f"from the tangent over 'poses[{j}].feasible_mm' {p.feasible_from_mm:g}..{p.feasible_to_mm:g} mm "
                                 f"(at s = {float(path.s[sel][k]):.1f} mm), expected <= {tol:.1f} deg (retention {o.retention:g})")
            st = (path.s[sel] >= p.s_from_mm - 1e-6) & (path.s[sel] <= p.s_to_mm + 1e-6)
            if np.any(st) and float(m[st].max()) > p.worst_mismatch_deg + slack:
                raise InputError(f"{source}: key 'poses[{j}].worst_mismatch_deg' = {p.worst_mismatch_deg:g}, but the pose's field "
                                 f"turns up to {float(m[st].max()):.1f} deg from the tangent over its stretch")


def twin_id(twin: Twin) -> str:
    """A short fingerprint of the twin's geometry (the centerline at 0.1 um), so a plan is never
    applied to another vessel."""
    c = np.round(np.asarray(twin.centerline_mm, dtype=float), 4)
    return "sha256:" + hashlib.sha256(c.tobytes()).hexdigest()[:16]


# -- reach the way the FRI output moves -----------------------------------------------------------

class _Tracker:
    """The arm as the FRI output drives it: a lerp/slerp interpolator under its speed limits
    toward each pose (tool +z turned minimally onto the spin axis), a damped-least-squares IK
    step per 10 ms cycle with the joint speed box, the nullspace pulled to the start posture and
    the magnet's twist free. A pose that a one-shot IK reaches may still be unreachable along the
    way (measured: the flow bench's arm stopped 40 mm short of a pose a full IK solved), so
    candidate poses are checked by running this from the previous pose.

    The defaults are the FRI output's (v 50 mm/s, a 250 mm/s^2, w 30 deg/s, alpha 150 deg/s^2,
    joint speed margin 0.8, 3 IK iterations, 1 mm / 1 deg tracking tolerance)."""

    DT_S = 0.01

    def __init__(self, base_from_twin: np.ndarray, flange_to_magnet: np.ndarray, q_start: np.ndarray, margin_rad: float,
                 free_twist: bool = True) -> None:
        from vistad.io import kinematics
        from vistad.io.transforms import Pose

        self.k = kinematics
        self.M_bt = np.asarray(base_from_twin, dtype=float)
        self.M_fm = np.asarray(flange_to_magnet, dtype=float)
        self.M_mf = np.linalg.inv(self.M_fm)
        self.free_twist = free_twist
        self.free = self.M_fm[:3, :3] @ np.array([0.0, 0.0, 1.0]) if free_twist else None
        # with a free twist the IK turns about the magnet's own axis (as the fri output does): a
        # magnet mounted off the flange axis stays on target while the wrist twists
        self.tool_point = self.M_fm[:3, 3].copy() if free_twist else None
        self.rest = np.asarray(q_start, dtype=float)
        self.margin = margin_rad
        self.q = self.rest.copy()
        M = kinematics.fk(self.q) @ self.M_fm
        self.pose = Pose.from_matrix(M)

    def move(self, P_twin: np.ndarray, W_twin: np.ndarray, commit: bool = False, max_s: float = 20.0):
        """Track to the magnet pose (twin frame); the final joints, or None if the IK stalls,
        a joint comes within the margin of a limit, or it takes longer than ``max_s``."""
        from vistad.io.motion import PoseInterpolator
        from vistad.io.transforms import Pose, min_rotation_aligning

        k = self.k
        R_bt = self.M_bt[:3, :3]
        p = R_bt @ np.asarray(P_twin, dtype=float) + self.M_bt[:3, 3]
        a = R_bt @ unit(np.asarray(W_twin, dtype=float))
        R_new, _ = min_rotation_aligning(self.pose.rotation, np.array([0.0, 0.0, 1.0]), a, allow_flip=True)
        interp = PoseInterpolator()
        interp.reset(self.pose)
        interp.set_target(Pose(p, R_new))
        q = self.q.copy()
        for _ in range(int(max_s / self.DT_S)):
            if interp.at_target:
                break
            pose = interp.step(self.DT_S)
            step = k.ik_step(pose.matrix @ self.M_mf, q, self.rest, self.DT_S, 0.8, free_axis=self.free,
                             tool_point_mm=self.tool_point)
            if not step.ok or not k.within_limits(step.q_next, self.margin):
                return None
            q = np.asarray(step.q_next, dtype=float)
        if not interp.at_target:
            return None
        # where the magnet really is: with the twist free the IK tracks the FLANGE position, and a
        # magnet mounted off the flange axis then lands elsewhere (measured: 40 mm on the flow cell)
        M = np.linalg.inv(self.M_bt) @ k.fk(q) @ self.M_fm
        if np.linalg.norm(M[:3, 3] - np.asarray(P_twin, dtype=float)) > 1.0 or abs(float(M[:3, 2] @ unit(np.asarray(W_twin, dtype=float)))) < math.cos(math.radians(1.0)):
            return None
        if commit:
            self.q, self.pose = q, interp.pose
        return q


# -- path samples -----------------------------------------------------------------------------

@dataclass(frozen=True)
class _Path:
    s: np.ndarray      # (N,) mm
    c: np.ndarray      # (N, 3)
    t: np.ndarray      # (N, 3) unit dc/ds


def _path(twin: Twin, step_mm: float) -> _Path:
    s_c, t_c = true_tangents(twin.centerline_mm)
    L = float(s_c[-1])
    n = max(2, int(math.ceil(L / step_mm)) + 1)
    s = np.linspace(0.0, L, n)
    c = np.stack([np.interp(s, s_c, twin.centerline_mm[:, k]) for k in range(3)], axis=1)
    t = unit(np.stack([np.interp(s, s_c, t_c[:, k]) for k in range(3)], axis=1))
    return _Path(s, c, t)


# -- constraint evaluation ----------------------------------------------------------------------

class _Problem:
    """Constraints of one plan, evaluated for K poses at once over a slice of the path."""

    def __init__(self, path: _Path, o: PlanOptions, lo: np.ndarray, hi: np.ndarray) -> None:
        self.path, self.o, self.lo, self.hi = path, o, lo, hi
        self.tol = o.tolerance_deg
        self.dmin = o.min_distance_mm + o.band_margin_mm
        self.dmax = o.max_distance_mm - o.band_margin_mm

    def violations(self, P: np.ndarray, W: np.ndarray, i0: int, i1: int, sense=None) -> tuple[np.ndarray, dict]:
        """Normalised violation (K, n) over samples i0..i1 (<= 0 where every constraint holds)."""
        o = self.o
        ev = evaluate(P, W, self.path.c[i0:i1 + 1], self.path.t[i0:i1 + 1], magnet_moment_Am2=o.magnet_moment_Am2,
                      robot_moment_Am2=o.robot_moment_Am2, sense=sense, with_pull=o.max_pull_mN is not None)
        v = (ev["mismatch_deg"] - self.tol) / 1.0
        r = ev["distance_mm"]
        v = np.maximum(v, (self.dmin - r) / 2.0)
        v = np.maximum(v, (r - self.dmax) / 2.0)
        v = np.maximum(v, (o.min_field_mT - ev["field_mT"]) / 0.5)
        if o.max_pull_mN is not None:
            v = np.maximum(v, (np.abs(ev["pull_mN"]) - o.max_pull_mN) / 0.02)
        return v, ev

    def static(self, P: np.ndarray, prev: np.ndarray | None, robot: np.ndarray | None = None,
               transit_pull: bool = True) -> np.ndarray:
        """Normalised pose-only violation (K,): workspace box, the move from the previous pose,
        and that move's straight path (the arm interpolates linearly) passing no nearer than
        ``min_distance_mm`` to the robot where it switches (``robot``)."""
        v = np.max(np.maximum(self.lo - P, P - self.hi), axis=-1) / 2.0
        if prev is not None:
            v = np.maximum(v, (np.linalg.norm(P - prev, axis=-1) - self.o.max_move_mm) / 2.0)
            if robot is not None:
                d = P - prev
                u = np.clip(np.sum((robot - prev) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-9), 0.0, 1.0)
                near = np.linalg.norm(prev + u[..., None] * d - robot, axis=-1)
                v = np.maximum(v, (self.o.min_distance_mm - near) / 2.0)
                if self.o.max_pull_mN is not None and transit_pull:
                    # the robot waits (rotation off) while the magnet passes: its pull there must
                    # not drag the robot (measured on the sinusoid: 8 mm back during one transit)
                    v = np.maximum(v, (self._transit_pull_mN(prev, P, robot) - self.o.max_pull_mN) / 0.02)
        return v

    def _transit_pull_mN(self, prev: np.ndarray, P: np.ndarray, robot: np.ndarray) -> np.ndarray:
        """Largest |axial pull| (mN) on a robot at ``robot`` from a magnet moving straight from
        ``prev`` to each row of ``P`` (8 points along the way; the still magnet's field
        magnitude taken as the rotating one's RMS, the same order)."""
        P = np.atleast_2d(P)
        i = int(np.argmin(np.linalg.norm(self.path.c - robot, axis=1)))
        c, t = self.path.c[i:i + 1], self.path.t[i:i + 1]
        worst = np.zeros(len(P))
        for f in np.linspace(0.0, 1.0, 8):
            Q = prev + f * (P - prev)
            ev = evaluate(Q, np.tile(t, (len(P), 1)), c, t, magnet_moment_Am2=self.o.magnet_moment_Am2,
                          robot_moment_Am2=self.o.robot_moment_Am2, with_pull=True)
            worst = np.maximum(worst, np.abs(ev["pull_mN"][:, 0]))
        return worst


def _fib_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    th = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


_DIRECTIONS = _fib_sphere(320)


def _reach(v: np.ndarray) -> np.ndarray:
    """Per row: how many leading samples are feasible (v <= 0)."""
    ok = v <= 0.0
    n = np.argmin(ok, axis=1)
    n[ok.all(axis=1)] = ok.shape[1]
    return n


def _angles(W: np.ndarray) -> np.ndarray:
    return np.array([math.atan2(W[1], W[0]), math.acos(max(-1.0, min(1.0, W[2])))])


def _axis(a: np.ndarray) -> np.ndarray:
    return np.array([math.cos(a[0]) * math.sin(a[1]), math.sin(a[0]) * math.sin(a[1]), math.cos(a[1])])


class _Planner:
    def __init__(self, twin: Twin, o: PlanOptions) -> None:
        o.check()
        self.twin, self.o = twin, o
        self.path = _path(twin, o.step_mm)
        c = self.path.c
        lo = np.asarray(o.workspace_min_mm if o.workspace_min_mm is not None else c.min(axis=0) - 150.0, dtype=float)
        hi = np.asarray(o.workspace_max_mm if o.workspace_max_mm is not None else c.max(axis=0) + 150.0, dtype=float)
        self.prob = _Problem(self.path, o, lo, hi)
        self.n = len(self.path.s)
        self.max_len = int(round(o.max_stretch_mm / o.step_mm))
        self.tracker = None
        if o.base_from_twin is not None:
            M_fm = np.asarray(o.flange_to_magnet, dtype=float) if o.flange_to_magnet is not None else _translation(0, 0, 80)
            self.tracker = _Tracker(np.asarray(o.base_from_twin, dtype=float), M_fm,
                                    np.radians(np.asarray(o.q_rest_deg, dtype=float)), math.radians(o.joint_margin_deg),
                                    o.free_twist)

    # -- candidate sweep --------------------------------------------------------------------
    def _candidates(self, i0: int, prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        o, p = self.o, self.path
        step = o.step_mm
        Ps, Ws = [], []
        mid = 0.5 * (self.prob.dmin + self.prob.dmax)
        dists = np.linspace(self.prob.dmin + 3.0, self.prob.dmax - 3.0, 5)
        for ahead_mm in (0.0, 10.0, 20.0, 30.0, 45.0, 60.0):
            ia = min(self.n - 1, i0 + int(round(ahead_mm / step)))
            for d in dists:
                P = p.c[ia] + d * _DIRECTIONS
                Ps.append(P)
                Ws.append(spin_axes_for(p.c[ia] - P, p.t[ia]))
        del mid
        P = np.concatenate(Ps)
        W = np.concatenate(Ws)
        robot = None if prev is None else p.c[min(self.n - 1, i0 + int(round(0.5 * o.overlap_mm / step)))]
        keep = self.prob.static(P, prev, robot) <= 0.0
        if not keep.any() and prev is not None:
            # no move avoids pulling the waiting robot (a tight bend): accept the pull, say so
            log.warning("plan_transit_pull", s_mm=round(float(p.s[i0]), 2), max_pull_mN=o.max_pull_mN)
            keep = self.prob.static(P, prev, robot, transit_pull=False) <= 0.0
        P, W = P[keep], W[keep]
        if len(P) == 0:
            return P, W, np.zeros(0, dtype=int)
        i1 = min(self.n - 1, i0 + self.max_len)
        # the sweep looks at every 2nd sample and skips the pull (checked in the refinement)
        reach = np.zeros(len(P), dtype=int)
        sub = slice(i0, i1 + 1, 2)
        for a in range(0, len(P), 2000):   # bounded memory: 2000 poses x 100 samples x 3
            ev = evaluate(P[a:a + 2000], W[a:a + 2000], p.c[sub], p.t[sub], magnet_moment_Am2=o.magnet_moment_Am2,
                          robot_moment_Am2=o.robot_moment_Am2, with_pull=False)
            r = ev["distance_mm"]
            ok = (ev["mismatch_deg"] <= self.prob.tol) & (r >= self.prob.dmin) & (r <= self.prob.dmax) & (ev["field_mT"] >= o.min_field_mT)
            reach[a:a + 2000] = np.minimum(2 * _reach(np.where(ok, -1.0, 1.0)), i1 + 1 - i0)
        return P, W, reach

    # -- refinement ---------------------------------------------------------------------------
    def _worst(self, x: np.ndarray, i0: int, i1: int, prev, sense) -> float:
        P = x[:3][None, :]
        W = _axis(x[3:])[None, :]
        v, _ = self.prob.violations(P, W, i0, i1, sense=np.array([sense]))
        robot = None if prev is None else self.path.c[min(self.n - 1, i0 + int(round(0.5 * self.o.overlap_mm / self.o.step_mm)))]
        return float(max(v.max(), self.prob.static(P, prev, robot)[0]))

    def _cons_batch(self, Y: np.ndarray, idx: np.ndarray, prev, sense) -> np.ndarray:
        """Epigraph constraints z - violation >= 0 for K stacked variable vectors (K, 6) -> (K, m)."""
        prob, o = self.prob, self.o
        P = Y[:, :3]
        a = Y[:, 3:5]
        W = np.stack([np.cos(a[:, 0]) * np.sin(a[:, 1]), np.sin(a[:, 0]) * np.sin(a[:, 1]), np.cos(a[:, 1])], axis=1)
        ev = evaluate(P, W, self.path.c[idx], self.path.t[idx], magnet_moment_Am2=o.magnet_moment_Am2,
                      robot_moment_Am2=o.robot_moment_Am2, sense=np.full(len(Y), float(sense)),
                      with_pull=o.max_pull_mN is not None)
        z = Y[:, 5:6]
        r = ev["distance_mm"]
        parts = [z - (ev["mismatch_deg"] - prob.tol), z - (prob.dmin - r) / 2.0, z - (r - prob.dmax) / 2.0,
                 z - (o.min_field_mT - ev["field_mT"]) / 0.5]
        if o.max_pull_mN is not None:
            parts.append(z - (np.abs(ev["pull_mN"]) - o.max_pull_mN) / 0.02)
        parts.append(z - (prob.lo - P) / 2.0)
        parts.append(z - (P - prob.hi) / 2.0)
        if prev is not None:
            parts.append(z - (np.linalg.norm(P - prev, axis=1, keepdims=True) - o.max_move_mm) / 2.0)
        return np.concatenate(parts, axis=1)

    def _solve(self, x0: np.ndarray, i0: int, i1: int, prev, sense) -> tuple[np.ndarray, float]:
        """Minimise the largest normalised violation over samples i0..i1 (SLSQP, epigraph form;
        the finite-difference Jacobian is one batched model evaluation, not six)."""
        idx = np.arange(i0, i1 + 1)
        if len(idx) > 24:     # the constraints on ~24 samples keep SLSQP fast; _worst checks them all
            idx = np.unique(np.linspace(i0, i1, 24).round().astype(int))
        steps = np.array([1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5])
        cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

        def both(y):
            key = y.tobytes()
            if key not in cache:
                Y = np.vstack([y, y + np.diag(steps)])
                C = self._cons_batch(Y, idx, prev, sense)
                cache.clear()
                cache[key] = (C[0], ((C[1:] - C[0]) / steps[:, None]).T)
            return cache[key]

        z0 = self._worst(x0, i0, i1, prev, sense)
        y0 = np.concatenate([x0, [z0]])
        res = minimize(lambda y: y[5], y0, jac=lambda y: np.array([0, 0, 0, 0, 0, 1.0]), method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda y: both(y)[0], "jac": lambda y: both(y)[1]}],
                       options={"maxiter": 40, "ftol": 1e-3})
        x = np.array(res.x[:5], dtype=float) if np.all(np.isfinite(res.x)) else x0   # a copy: never a view into the solver
        w = self._worst(x, i0, i1, prev, sense)
        if w > z0:      # SLSQP may wander on a non-smooth max: keep the better point
            return x0, z0
        return x, w

    def _extend(self, P: np.ndarray, W: np.ndarray, i0: int, reach: int, prev) -> tuple[np.ndarray, int, int]:
        """Push the stretch end beyond the sweep's ``reach`` by re-optimising the pose; returns
        (x = P + spin angles, last feasible sample index, sense)."""
        _, ev = self.prob.violations(P[None], W[None], i0, i0)
        sense = int(ev["sense"][0])
        x = np.concatenate([P, _angles(W)])
        good_end = i0 + reach - 1
        hi_end = min(self.n - 1, i0 + self.max_len)
        lo_end = good_end
        step = max(2, int(round(16.0 / self.o.step_mm)))
        # grow in steps, then bisect the last one
        while lo_end < hi_end:
            trial = min(hi_end, lo_end + step)
            xt, w = self._solve(x, i0, trial, prev, sense)
            if w <= 0.0:
                x, lo_end = xt, trial
                continue
            a, b = lo_end, trial
            while b - a > max(1, int(round(2.0 / self.o.step_mm))):
                m = (a + b) // 2
                xm, wm = self._solve(x, i0, m, prev, sense)
                if wm <= 0.0:
                    x, a = xm, m
                else:
                    b = m
            lo_end = a
            break
        # the feasible end of the final pose, measured (not assumed)
        v, _ = self.prob.violations(x[:3][None], _axis(x[3:])[None], i0, hi_end, sense=np.array([sense]))
        return x, i0 + int(_reach(v)[0]) - 1, sense

    # -- reachability ---------------------------------------------------------------------------
    def _ik(self, P: np.ndarray, W: np.ndarray, seed: np.ndarray | None = None, commit: bool = False) -> np.ndarray | None:
        """Joints at the pose as the arm gets there from the previous pose (:class:`_Tracker`);
        None if it cannot; an empty vector when there is no cell (not checked)."""
        if self.tracker is None:
            return np.zeros(0)   # no cell: reachability not checked (an empty joint vector)
        return self.tracker.move(P, W, commit=commit)

    # -- the plan -----------------------------------------------------------------------------------
    def best_from(self, i0: int, prev_P: np.ndarray | None, prev_q) -> tuple[np.ndarray, np.ndarray, int, int, Any]:
        P, W, reach = self._candidates(i0, prev_P)
        if len(P) == 0 or reach.max() == 0:
            raise InputError(
                f"plan: no magnet pose satisfies the constraints at s = {self.path.s[i0]:.1f} mm (distance band, "
                f"workspace, field floor {self.o.min_field_mT} mT, tolerance {self.o.tolerance_deg:.2f} deg); "
                "expected a wider band/workspace or a lower retention")
        order = np.argsort(-reach, kind="stable")
        # the farthest-reaching distinct candidates, re-measured with every constraint (the pull
        # too) at full resolution, then the first few the arm can reach
        distinct: list[int] = []
        for k in order:
            if reach[k] == 0 or len(distinct) >= 60:
                break
            if all(np.linalg.norm(P[k] - P[j]) >= 8.0 for j in distinct):
                distinct.append(int(k))
        if not distinct:
            raise InputError(
                f"plan: no magnet pose satisfies the constraints at s = {self.path.s[i0]:.1f} mm (distance band, "
                f"workspace, field floor {self.o.min_field_mT} mT, tolerance {self.o.tolerance_deg:.2f} deg); "
                "expected a wider band/workspace or a lower retention")
        hi_end = min(self.n - 1, i0 + self.max_len)
        D = np.array(distinct)
        v, _ = self.prob.violations(P[D], W[D], i0, hi_end)
        full = _reach(v)
        # cheap first: a one-shot IK on the candidates, in order of reach
        picked: list[int] = []
        for j in np.argsort(-full, kind="stable"):
            if full[j] == 0 or len(picked) >= 3:
                break
            if self._ik_once(P[D[j]], W[D[j]]):
                picked.append(int(D[j]))
        cands = []
        for k in picked:
            v, ev = self.prob.violations(P[k][None], W[k][None], i0, hi_end)
            cands.append((P[k].copy(), W[k].copy(), i0 + int(_reach(v)[0]) - 1, int(ev["sense"][0])))
            x, end, sense = self._extend(P[k], W[k], i0, int(reach[k]), prev_P)
            if end > cands[-1][2] and self._ik_once(x[:3], _axis(x[3:])):
                cands.append((x[:3].copy(), _axis(x[3:]), end, sense))
        # then the arm's real path from the previous pose, best first (the expensive check)
        for Pk, Wk, end, sense in sorted(cands, key=lambda c: -c[2]):
            q = self._ik(Pk, Wk)
            if q is not None:
                return Pk, Wk, end, sense, q
        # the move limit is named: with the default [safety] max_step_mm (60 mm, 35 mm between
        # poses) the shipped helix cell fails here, and "the cell" alone sent users the wrong way
        step = "" if prev_P is None else (f", at most {self.o.max_move_mm:.0f} mm from the previous pose "
                                          "([safety] max_step_mm less the stall shift)")
        raise InputError(f"plan: no reachable magnet pose (IK with {self.o.joint_margin_deg} deg joint margins, along the "
                         f"arm's path from the previous pose{step}) covers s = {self.path.s[i0]:.1f} mm; expected a cell "
                         "transform that puts the vessel in reach" + ("" if prev_P is None else
                         " or a larger [safety] max_step_mm (the shipped plans use 150)"))

    def _ik_once(self, P: np.ndarray, W: np.ndarray) -> bool:
        """A one-shot IK (magnet twist free, both spin signs) with the joint margins: the cheap
        filter before the path check. True without a cell."""
        o = self.o
        if o.base_from_twin is None:
            return True
        from vistad.io import kinematics

        tr = self.tracker
        rest = tr.rest if tr is not None else np.radians(np.asarray(o.q_rest_deg, dtype=float))
        seed = tr.q if tr is not None else rest
        for sign in (1.0, -1.0):
            z = sign * unit(W)
            x = unit(np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0]))
            for twist in np.radians(np.arange(0.0, 360.0, 90.0)):
                xr = math.cos(twist) * x + math.sin(twist) * np.cross(z, x)
                M_tm = np.eye(4)
                M_tm[:3, :3] = np.stack([xr, np.cross(z, xr), z], axis=1)
                M_tm[:3, 3] = P
                r = kinematics.ik(tr.M_bt @ M_tm @ tr.M_mf, seed, rest, max_iter=40)
                if r.ok and kinematics.within_limits(r.q, tr.margin):
                    return True
        return False

    def run(self) -> Plan:
        t0 = time.perf_counter()
        o = self.o
        ov = max(1, int(round(o.overlap_mm / o.step_mm)))
        raw: list[tuple[np.ndarray, np.ndarray, int, int, int, Any]] = []   # P, W, i_start, i_end, sense, q
        i0, prev_P, prev_q = 0, None, None
        while True:
            P, W, end, sense, q = self.best_from(i0, prev_P, prev_q)
            if end <= i0 + ov + 1 and end < self.n - 1:
                raise InputError(f"plan: the best pose at s = {self.path.s[i0]:.1f} mm holds only "
                                 f"{self.path.s[end] - self.path.s[i0]:.1f} mm, not more than the {o.overlap_mm} mm overlap; "
                                 "expected a lower retention or a smaller overlap_mm")
            raw.append((P, W, i0, end, sense, q))
            if self.tracker is not None:
                self.tracker.move(P, W, commit=True)   # the arm is there now: the next pose starts from here
            log.debug("plan_pose", n=len(raw), s_from=round(self.path.s[i0], 2), s_to=round(self.path.s[end], 2))
            if end >= self.n - 1:
                break
            i0 = end - ov
            prev_P, prev_q = P, (q if q is not None and len(q) else None)
        # switch points: the middle of each overlap
        switch_idx = [(raw[j + 1][2] + raw[j][3]) // 2 for j in range(len(raw) - 1)]
        h = int(math.ceil(o.hysteresis_mm / o.step_mm))
        poses: list[PlannedPose] = []
        if self.tracker is not None:   # centring changes the poses: the arm's path is re-run from the start
            self.tracker = _Tracker(self.tracker.M_bt, self.tracker.M_fm, self.tracker.rest, self.tracker.margin,
                                    self.tracker.free_twist)
        for j, (P, W, a, b, sense, q) in enumerate(raw):
            lo = 0 if j == 0 else max(a, switch_idx[j - 1] - h - 1)
            hi = self.n - 1 if j == len(raw) - 1 else min(b, switch_idx[j] + h + 1)
            prev = poses[j - 1].position_mm if j else None
            x, w = self._solve(np.concatenate([P, _angles(W)]), lo, hi, prev, sense)   # centring
            Pc, Wc = x[:3], _axis(x[3:])
            qc = None
            if w <= 0.0 and self.tracker is not None:
                qc = self.tracker.move(Pc, Wc, commit=True)
            if w > 0.0 or (self.tracker is not None and qc is None):
                Pc, Wc = P, W   # keep the feasible original
                if self.tracker is not None:
                    qc = self.tracker.move(Pc, Wc, commit=True)
                    if qc is None:
                        log.warning("plan_reach_unverified", pose=j, why="the arm's path from the centred previous pose stalls")
            poses.append(self._describe(Pc, Wc, sense, lo, hi, qc))
        prof_s, prof_m = self._profile(poses, switch_idx, h)
        plan = Plan(tuple(poses), tuple(float(self.path.s[i]) for i in switch_idx), float(o.hysteresis_mm),
                    float(self.path.s[-1]), twin_id(self.twin), prof_s, prof_m, o.to_json(), time.perf_counter() - t0)
        log.info("twin_planned", poses=len(poses), worst_mismatch_deg=round(plan.worst_mismatch_deg, 3),
                 plan_s=round(plan.plan_s, 2))
        return plan

    def _describe(self, P, W, sense, lo, hi, q) -> PlannedPose:
        v, ev = self.prob.violations(P[None], W[None], lo, hi, sense=np.array([float(sense)]))
        # the feasible range around the held stretch
        full_v, _ = self.prob.violations(P[None], W[None], 0, self.n - 1, sense=np.array([float(sense)]))
        ok = full_v[0] <= 0.0
        fa, fb = lo, hi
        while fa > 0 and ok[fa - 1]:
            fa -= 1
        while fb < self.n - 1 and ok[fb + 1]:
            fb += 1
        pull = float(np.abs(ev["pull_mN"]).max()) if "pull_mN" in ev else 0.0
        return PlannedPose(
            position_mm=np.array(P, dtype=float), spin_axis=np.array(unit(W), dtype=float), motor_sign=int(sense),
            s_from_mm=float(self.path.s[lo]), s_to_mm=float(self.path.s[hi]),
            feasible_from_mm=float(self.path.s[fa]), feasible_to_mm=float(self.path.s[fb]),
            worst_mismatch_deg=float(ev["mismatch_deg"].max()), min_field_mT=float(ev["field_mT"].min()),
            distance_mm=(float(ev["distance_mm"].min()), float(ev["distance_mm"].max())), max_pull_mN=pull,
            joints_deg=None if q is None or not len(q) else tuple(float(x) for x in np.degrees(q)),
        )

    def _profile(self, poses, switch_idx, h) -> tuple[np.ndarray, np.ndarray]:
        """Mismatch along s of the pose that holds there; in a hysteresis band the worse one."""
        n = self.n
        P = np.array([p.position_mm for p in poses])
        W = np.array([p.spin_axis for p in poses])
        S = np.array([float(p.motor_sign) for p in poses])
        ev = evaluate(P, W, self.path.c, self.path.t, magnet_moment_Am2=self.o.magnet_moment_Am2,
                      robot_moment_Am2=self.o.robot_moment_Am2, sense=S, with_pull=False)
        m = ev["mismatch_deg"]
        out = np.zeros(n)
        bounds = [0] + list(switch_idx) + [n - 1]
        for j in range(len(poses)):
            a = 0 if j == 0 else max(0, bounds[j] - h)
            b = n - 1 if j == len(poses) - 1 else min(n - 1, bounds[j + 1] + h)
            out[a:b + 1] = np.maximum(out[a:b + 1], m[j, a:b + 1])
        return self.path.s.copy(), out


def _translation(x: float, y: float, z: float) -> np.ndarray:
    M = np.eye(4)
    M[:3, 3] = (x, y, z)
    return M


def plan_twin(twin: Twin, options: PlanOptions = PlanOptions()) -> Plan:
    """The fewest-pose placement plan for a twin (see the module docstring)."""
    return _Planner(twin, options).run()


# -- held-axis mismatch of milestone strategies (for the comparison plot) -------------------------

def milestone_mismatch_profile(twin: Twin, s_mm: np.ndarray) -> np.ndarray:
    """Mismatch (deg) along s when the twin's milestone tangent t_i is held over milestone i's
    midpoint cell (VISTA's rule, as :mod:`vistad.twin.spacing`)."""
    s_c, t_c = true_tangents(twin.centerline_mm)
    t = unit(np.stack([np.interp(s_mm, s_c, t_c[:, k]) for k in range(3)], axis=1))
    ms = np.asarray(twin.milestone_s_mm, dtype=float)
    state = np.searchsorted(0.5 * (ms[1:] + ms[:-1]), s_mm, side="left")
    held = np.asarray(twin.tangents, dtype=float)[state]
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t, held), -1.0, 1.0)))


# -- inputs from a config file ----------------------------------------------------------------------

def options_from_config(path: str | Path, base: PlanOptions = PlanOptions()) -> PlanOptions:
    """Distance band and workspace from ``[safety]``, the cell from ``[output.fri]``
    (``anchor = "base"``: ``base_from_twin`` is T_base_twin) of a vistad config file, and the
    move limit from ``[safety] max_step_mm`` less ``[actuation.margin]``/``[actuation.planned]``
    ``shift_mm``. Keys the file does not set keep ``base``'s values."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(f"{path}: cannot read config ({e})") from None
    return options_from_tables(raw, base, source=str(path))


def options_from_tables(raw: dict[str, Any], base: PlanOptions = PlanOptions(), source: str = "config") -> PlanOptions:
    safety = raw.get("safety") or {}
    changes: dict[str, Any] = {}
    for key in ("min_distance_mm", "max_distance_mm"):
        if key in safety:
            changes[key] = _number(safety[key], f"[safety] {key}", source)
    for key in ("workspace_min_mm", "workspace_max_mm"):
        if key in safety:
            v = safety[key]
            if not (isinstance(v, list) and len(v) == 3):
                raise InputError(f"{source}: [safety] {key} = {v!r}: expected [x, y, z] in mm")
            changes[key] = tuple(_number(x, f"[safety] {key}", source) for x in v)
    act = raw.get("actuation") or {}
    shift = None
    for name in ("planned", "margin"):
        t = act.get(name) or {}
        if isinstance(t, dict) and "shift_mm" in t:
            shift = _number(t["shift_mm"], f"[actuation.{name}] shift_mm", source)
            break
    step = _number(safety.get("max_step_mm", 60.0), "[safety] max_step_mm", source)
    changes["max_move_mm"] = max(1.0, step - (25.0 if shift is None else shift))
    fri = ((raw.get("output") or {}).get("fri")) or {}
    if isinstance(fri, dict) and "base_from_twin" in fri:
        if fri.get("anchor", "connection") == "base":
            from vistad.io.transforms import pose_from_config

            M = np.asarray(pose_from_config(fri["base_from_twin"], f"{source}: [output.fri] base_from_twin").matrix)
            changes["base_from_twin"] = tuple(tuple(float(x) for x in row) for row in M)
            changes["free_twist"] = bool(fri.get("free_twist", False))
            if "flange_to_magnet" in fri:
                F = np.asarray(pose_from_config(fri["flange_to_magnet"], f"{source}: [output.fri] flange_to_magnet").matrix)
                changes["flange_to_magnet"] = tuple(tuple(float(x) for x in row) for row in F)
        else:
            log.warning("plan_no_cell", source=source,
                        why="[output.fri] anchor is 'connection': the twin's place in the robot base is known only "
                            "at run time; planning without the reachability check")
    return replace(base, **changes)


def _number(v: Any, key: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{source}: {key} = {v!r}: expected a finite number")
    return float(v)


def comparison_series(twin: Twin, plan: Plan) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Mismatch along s for the uniform rule, the adaptive rule and the plan (same s samples):
    what ``vistad twin plan --png`` draws. Milestone strategies hold an axis over each midpoint
    cell (the uniform rule's chord tangent, the adaptive rule's centred axis); the plan's
    mismatch is the field axis AT THE ROBOT from its fixed poses."""
    from vistad.twin import spacing as rule

    s = np.asarray(plan.profile_s_mm, dtype=float)
    c = twin.centerline_mm
    choice = rule.choose_spacing(c)
    ms, m = rule.milestones_at(c, choice.spacing_mm)
    from vistad.twin.model import milestone_tangents

    _, uni = rule.held_mismatch_deg(c, ms, milestone_tangents(m), s)
    a = rule.adaptive_milestones(c)
    _, ada = rule.held_mismatch_deg(c, a.s_mm, a.axes, s)
    return {
        f"uniform {choice.spacing_mm:.2f} mm ({len(ms)} milestones)": (s, uni),
        f"adaptive ({len(a.s_mm)} milestones)": (s, ada),
        f"planned ({len(plan.poses)} poses)": (s, np.asarray(plan.profile_mismatch_deg, dtype=float)),
    }


# -- routed moves: the approach to a pose and any long move -----------------------------------------

@dataclass(frozen=True)
class RouteLimits:
    """What every intermediate magnet position of a move must keep (twin frame, mm).

    ``centerline_mm``: the vessel (its centerline samples); the magnet stays at least
    ``clearance_mm`` from it on the way (exact segment-to-sample distances) (or, near an end of the move that is itself nearer, no
    nearer than that end). Waypoints (commanded) lie inside the distance band
    ``min_distance_mm..max_distance_mm`` of the waiting robot and the workspace box; the way
    between them no nearer the robot than ``min_distance_mm``; no step longer than
    ``max_step_mm`` (the command validator's limit)."""

    centerline_mm: np.ndarray
    min_distance_mm: float
    max_distance_mm: float
    workspace_min_mm: np.ndarray
    workspace_max_mm: np.ndarray
    max_step_mm: float
    clearance_mm: float
    band_margin_mm: float = 5.0
    # segment -> (nearest vessel distance along it, its centerline sample, nearer end's distance):
    # the same fixed segments (precomputed waypoints, poses) are checked again on every miss
    _vessel_cache: dict = field(default_factory=dict, compare=False, repr=False)
    # the centerline's k-d tree (built on first use): the nearest-sample distance of many points
    # (a route search's candidate nodes) without the dense K x M distance matrix (rev16c F2:
    # ~45 % of a search's time; the same exact distances)
    _tree: list = field(default_factory=list, compare=False, repr=False)

    @classmethod
    def of(cls, twin: Twin, safety: dict[str, Any], clearance_mm: float | None = None) -> "RouteLimits":
        """From the effective ``[safety]`` table (every layer, defaults filled in)."""
        lo = float(safety["min_distance_mm"])
        return cls(np.asarray(twin.centerline_mm, dtype=float), lo, float(safety["max_distance_mm"]),
                   np.asarray(safety["workspace_min_mm"], dtype=float), np.asarray(safety["workspace_max_mm"], dtype=float),
                   float(safety["max_step_mm"]), lo if clearance_mm is None else float(clearance_mm))

    def vessel_distance(self, P: np.ndarray) -> np.ndarray:
        """Distance (mm) from each row of ``P`` (K, 3) to the nearest centerline sample."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        if not self._tree:
            from scipy.spatial import cKDTree

            self._tree.append(cKDTree(np.asarray(self.centerline_mm, dtype=float)))
        d, _ = self._tree[0].query(P, k=1)
        return np.asarray(d, dtype=float).reshape(len(P))

    def waypoint_problem(self, P: np.ndarray, robot: np.ndarray, band_margin_mm: float = 0.0) -> str | None:
        """Why a commanded waypoint is not allowed, or None. ``band_margin_mm``: the waypoint
        must lie this far inside the distance band (a route chosen for a robot that may move a
        little before the waypoint is commanded)."""
        d = float(np.linalg.norm(P - robot))
        lo, hi = self.min_distance_mm + band_margin_mm, self.max_distance_mm - band_margin_mm
        if not lo <= d <= hi:
            return f"{d:.1f} mm from the robot, outside {lo:g}..{hi:g} mm"
        if np.any(P < self.workspace_min_mm) or np.any(P > self.workspace_max_mm):
            return "outside the workspace box"
        key = np.asarray(P, dtype=float).tobytes()
        v = self._vessel_cache.get(key)
        if v is None:
            v = float(self.vessel_distance(P)[0])
            if len(self._vessel_cache) > 4096:
                self._vessel_cache.clear()
            self._vessel_cache[key] = v
        if v < self.clearance_mm:
            return f"{v:.1f} mm from the vessel (clearance {self.clearance_mm:g} mm)"
        return None

    def segment_problem(self, a: np.ndarray, b: np.ndarray, robot: np.ndarray, check_step: bool = True) -> str | None:
        """Why the straight magnet path a -> b is not allowed, or
        None. ``check_step`` False: ``a`` is not a commanded target (the arm's measured start),
        so the validator's step limit does not apply to this move."""
        L = float(np.linalg.norm(b - a))
        if check_step and L > self.max_step_mm + 1e-6:
            return f"{L:.1f} mm in one step (max_step_mm {self.max_step_mm:g})"
        if np.any(np.minimum(a, b) < self.workspace_min_mm - 1e-6) or np.any(np.maximum(a, b) > self.workspace_max_mm + 1e-6):
            return "leaves the workspace box"   # a box is convex: the ends decide
        ends = np.stack([a, b])
        key = (ends.tobytes())
        hit = self._vessel_cache.get(key)
        if hit is None:
            dv = _seg_point_distance(a[None], b[None], self.centerline_mm)[0]
            i = int(np.argmin(dv))
            hit = (float(dv[i]), i, float(self.vessel_distance(ends).min()))
            if len(self._vessel_cache) > 4096:
                self._vessel_cache.clear()
            self._vessel_cache[key] = hit
        dv_min, i, v_end = hit
        need_v = min(self.clearance_mm, v_end) - _TOL_MM
        if dv_min < need_v:
            return (f"passes {dv_min:.1f} mm from the vessel (s sample {i}, at {np.round(self.centerline_mm[i], 1).tolist()}; "
                    f"clearance {self.clearance_mm:g} mm)")
        r_end = np.linalg.norm(ends - robot, axis=1)
        dr = float(_seg_point_distance(a[None], b[None], np.asarray(robot, dtype=float)[None])[0, 0])
        if dr < min(self.min_distance_mm, float(r_end.min())) - _TOL_MM:
            return f"passes {dr:.1f} mm from the robot (min_distance_mm {self.min_distance_mm:g})"
        return None


_TOL_MM = 0.05


def _split(a: np.ndarray, b: np.ndarray, max_step: float) -> list[np.ndarray]:
    """Points from a to b (a excluded, b included) at most ``max_step`` apart, evenly."""
    k = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / max(max_step, 1e-6))))
    return [a + f * (b - a) for f in np.linspace(0.0, 1.0, k + 1)[1:]]


def _seg_point_distance(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distance (E, M) from each of M points C to each of E segments A[e]-B[e] (exact)."""
    d = B - A                                         # (E, 3)
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    u = np.einsum("emk,ek->em", C[None, :, :] - A[:, None, :], d) / dd[:, None]
    u = np.clip(u, 0.0, 1.0)
    Q = A[:, None, :] + u[..., None] * d[:, None, :]
    return np.linalg.norm(Q - C[None, :, :], axis=-1)


def route(start_mm: np.ndarray, target_mm: np.ndarray, robot_mm: np.ndarray, lim: RouteLimits,
          start_commanded: bool = True, n_dirs: int = 64) -> list[np.ndarray]:
    """The waypoints (twin mm) to command before ``target_mm`` so that the magnet gets there from
    ``start_mm`` safely while the robot waits at ``robot_mm``: [] when the straight move is
    allowed (:meth:`RouteLimits.segment_problem`). Otherwise the shortest way (each step's length
    weighted by the field at the robot, (min_distance / distance)^4, so the way keeps to the far
    side of the band) through candidate waypoints on three shells about the robot inside the
    distance band (``n_dirs`` directions each), every waypoint inside the band, the workspace and
    the vessel clearance, every step at most ``max_step_mm`` and clear of the vessel and the
    robot (exact segment distances). ``start_commanded`` False: the start is the arm's measured
    pose, not a command (its first leg is not step-limited, as the validator has no previous
    target then). Raises InputError when no route exists (the move must not be made)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    a = np.asarray(start_mm, dtype=float)
    b = np.asarray(target_mm, dtype=float)
    r = np.asarray(robot_mm, dtype=float)
    first = lim.segment_problem(a, b, r, check_step=start_commanded)
    if first is None:
        return []
    lo, hi = lim.min_distance_mm, lim.max_distance_mm
    m = min(lim.band_margin_mm, 0.25 * (hi - lo))
    radii = np.unique(np.array([lo + m, 0.5 * (lo + hi), hi - m]))
    dirs = _fib_sphere(n_dirs)
    N = np.concatenate([r + R * dirs for R in radii])
    ok = np.all(N >= lim.workspace_min_mm, axis=1) & np.all(N <= lim.workspace_max_mm, axis=1)
    ok &= lim.vessel_distance(N) >= lim.clearance_mm
    N = N[ok]
    nodes = np.concatenate([a[None], b[None], N])       # 0: start, 1: target
    K = len(nodes)
    vd = lim.vessel_distance(nodes)
    rd = np.linalg.norm(nodes - r, axis=1)
    ii, jj = np.triu_indices(K, 1)
    L = np.linalg.norm(nodes[jj] - nodes[ii], axis=1)
    free = (ii == 0) & (not start_commanded)
    keep = (L <= lim.max_step_mm + 1e-6) | free
    keep &= ~((ii == 0) & (jj == 1))                      # the straight move failed above
    ii, jj, L = ii[keep], jj[keep], L[keep]
    C = lim.centerline_mm[:: max(1, len(lim.centerline_mm) // 120)]
    # the robot check (one point per edge) for every edge; the vessel check (every edge against
    # the centerline: ~90 % of the time of an eager search, 20-900 ms measured) lazily: an edge
    # whose ends are far enough from the vessel (triangle inequality: no point of the segment is
    # nearer than (vd_a + vd_b - L) / 2) is clear; the others are checked only once a shortest
    # path uses them, and the search repeats without the ones that fail. The result is the
    # eager search's (the shortest path over the edges that pass). Measured (rev16c F2, quiet
    # machine, 2 cores; 25 random moves plus every precomputed pair of each shipped plan): worst
    # helix 6-10 ms, flow 11-12 ms, sinusoid 6-7 ms (the eager search: up to 730 ms; the lazy one
    # with a dense distance matrix and a csr rebuild per pass: 30, 90 and 15 ms).
    dr = _seg_point_distance(nodes[ii], nodes[jj], r[None])[:, 0]
    need_r = np.minimum(lo, np.minimum(rd[ii], rd[jj])) - _TOL_MM
    okr = dr >= need_r
    ii, jj, L = ii[okr], jj[okr], L[okr]
    need_v = np.minimum(lim.clearance_mm, np.minimum(vd[ii], vd[jj])) + 0.2 - _TOL_MM
    status = np.where(0.5 * (vd[ii] + vd[jj] - L) >= need_v, 1, 0)    # 1 clear, 0 not checked yet, -1 blocked
    w = L * (1.0 + (lo / np.minimum(rd[ii], rd[jj])) ** 4)
    E = len(ii)
    index = np.full((K, K), -1, dtype=np.int64)
    index[ii, jj] = np.arange(E)
    index[jj, ii] = np.arange(E)
    # the graph is built once (both directions, rows sorted by hand: no duplicates to sum); an
    # edge the exact check blocks gets an infinite weight in place (rebuilding the csr matrix on
    # every lazy pass was ~25 % of a search, rev16c F2). Dijkstra never relaxes through inf.
    rows, cols = np.concatenate([ii, jj]), np.concatenate([jj, ii])
    order = np.lexsort((cols, rows))
    slot = np.empty(2 * E, dtype=np.int64)
    slot[order] = np.arange(2 * E)                        # entry e (and e + E) -> its place in data
    data = np.concatenate([w, w])[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=K))]).astype(np.int32)
    G = csr_matrix((data, cols[order].astype(np.int32), indptr), shape=(K, K))
    data = G.data                                         # the matrix's own array (edited in place)
    while True:
        dist, pred = dijkstra(G, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            break
        walk, k = [1], 1
        while k != 0:
            k = int(pred[k])
            walk.append(k)
        e = index[np.array(walk[1:]), np.array(walk[:-1])]
        todo = e[status[e] == 0]
        if len(todo) == 0:
            break
        # also the unchecked edges at the path's nodes: the next passes' paths mostly differ
        # from this one near a blocked edge (fewer passes; any edge checked exactly is sound)
        near = index[np.array(walk)].ravel()
        near = near[near >= 0]
        todo = np.unique(np.concatenate([todo, near[status[near] == 0]]))
        dv = _seg_point_distance(nodes[ii[todo]], nodes[jj[todo]], C).min(axis=1)
        status[todo] = np.where(dv >= need_v[todo], 1, -1)
        blocked = todo[status[todo] < 0]
        data[slot[blocked]] = np.inf
        data[slot[blocked + E]] = np.inf
    if not np.isfinite(dist[1]):
        raise InputError(f"no safe route for the magnet from {np.round(a, 1).tolist()} to {np.round(b, 1).tolist()} mm "
                         f"with the robot at {np.round(r, 1).tolist()} mm (the straight move {first}; no way through "
                         f"waypoints inside the {lo:g}..{hi:g} mm band, the workspace and {lim.clearance_mm:g} mm from the vessel)")
    path: list[int] = []
    k = int(pred[1])
    while k > 0:
        path.append(k)
        k = int(pred[k])
    pts = [nodes[k].copy() for k in reversed(path)]
    # the exact check of what will be commanded (the graph used a subsampled vessel)
    chain = [a] + pts + [b]
    for p in pts:
        bad = lim.waypoint_problem(p, r)
        if bad:
            raise InputError(f"no safe route for the magnet: waypoint {np.round(p, 1).tolist()} {bad}")
    for n, (p, q) in enumerate(zip(chain[:-1], chain[1:])):
        bad = lim.segment_problem(p, q, r, check_step=start_commanded or n > 0)
        if bad:
            raise InputError(f"no safe route for the magnet: the step {np.round(p, 1).tolist()} -> {np.round(q, 1).tolist()} {bad}")
    return pts
