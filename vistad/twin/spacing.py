"""Milestone spacing: VISTA's quantitative rule, evaluated on the twin's own geometry.

Between milestone transitions the rotation axis is held, so it mismatches the vessel's true
tangent. The state is milestone i while the robot is between the midpoints around m_i (VISTA
changes state at midpoints), so **the held axis t_i covers s in [(s_{i-1} + s_i)/2,
(s_i + s_{i+1})/2]**, clipped to [0, L]: milestone 0 holds over [0, Δ/2] (with t_0 = t_1) and the
last milestone holds from its lower midpoint to the vessel end L (milestones sit at s_i = i Δ,
plus one at L when the tail is longer than Δ/2: :func:`milestone_s_mm`). Here t_i is VISTA's chord
tangent (m_i - m_{i-1})/|.| (:func:`vistad.twin.model.milestone_tangents`), and the mismatch is
the angle between t_i and the true tangent dc/ds (as vectors, 0..180 deg: a held axis pointing
backwards is a reversal, not a small error).

The rule: the largest spacing on a 0.05 mm grid whose worst-case mismatch over the whole path,
and that of every smaller grid spacing, stays at or under the tolerance for the requested
retention; never below the resolution floor (fluoroscopy resolves ~0.3 mm, the arm ~0.1 mm, so
0.3 mm), never above ``max_spacing_mm`` or half the path. Requiring every smaller spacing to pass
makes the answer robust: worst case vs spacing is not monotone (milestones can fall luckily
around a bend), and a lucky alignment must not decide the spacing.

Tolerances (VISTA.md, COMSOL averages of field and torque retention): 95 % -> 18.26 deg,
90 % -> 25.79 deg. ``model="cos"`` uses tolerance = acos(retention) instead (18.19 / 25.84 deg).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vistad.errors import InputError
from vistad.twin.model import milestone_tangents

COMSOL_TOLERANCE_DEG = {0.95: 18.26, 0.90: 25.79}
# worst-case mismatch over the paper's nine phantoms, by spacing (mm, deg)
PAPER_TABLE: tuple[tuple[float, float], ...] = ((1.0, 7.93), (2.0, 8.57), (5.0, 13.59), (10.0, 22.01), (20.0, 34.90))
IMAGING_RESOLUTION_MM = 0.3
ARM_RESOLUTION_MM = 0.1
RESOLUTION_FLOOR_MM = max(IMAGING_RESOLUTION_MM, ARM_RESOLUTION_MM)
GRID_STEP_MM = 0.05
MAX_SPACING_MM = 50.0
REPORT_SPACINGS_MM = (1.0, 2.0, 5.0, 10.0, 20.0)


@dataclass(frozen=True)
class SpacingChoice:
    """The rule's answer for one geometry."""

    spacing_mm: float
    tolerance_deg: float
    retention: float | None
    model: str
    worst_mismatch_deg: float               # at the chosen spacing
    limited_by: str                         # "tolerance", "floor" or "max"
    table: tuple[tuple[float, float], ...] = ()   # (spacing mm, worst deg) at REPORT_SPACINGS_MM
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "rule": "largest spacing with worst held-axis mismatch <= tolerance (0.05 mm grid, all smaller pass)",
            "spacing_mm": round(self.spacing_mm, 4),
            "tolerance_deg": round(self.tolerance_deg, 4),
            "retention": self.retention,
            "model": self.model,
            "worst_mismatch_deg": round(self.worst_mismatch_deg, 4),
            "limited_by": self.limited_by,
            "floor_mm": RESOLUTION_FLOOR_MM,
            "held_interval": "midpoint before m_i to midpoint after m_i",
            "worst_by_spacing": [[s, round(w, 3)] for s, w in self.table],
        }


def tolerance_for_retention(retention: float, model: str = "comsol") -> float:
    """Largest axis mismatch (deg) that keeps at least ``retention`` of field and torque."""
    if model == "cos":
        if not (0.0 < retention <= 1.0):
            raise InputError(f"retention {retention!r}: expected a fraction in (0, 1]")
        return math.degrees(math.acos(retention))
    if model == "comsol":
        for r, tol in COMSOL_TOLERANCE_DEG.items():
            if abs(retention - r) < 1e-9:
                return tol
        raise InputError(
            f"retention {retention!r}: the COMSOL tolerances exist for 0.95 and 0.90 only; "
            "expected 0.95 or 0.90 (or model 'cos' for any fraction)"
        )
    raise InputError(f"spacing model {model!r}: expected 'comsol' or 'cos'")


def spacing_from_table(table: Iterable[Sequence[float]], tolerance_deg: float) -> float:
    """Linear interpolation of a (spacing mm, worst mismatch deg) table at ``tolerance_deg``.

    The paper's rule: from its nine-phantom table this gives 7.77 mm at 18.26 deg (95 %) and
    12.93 mm at 25.79 deg (90 %). The first crossing of the tolerance is used; a tolerance above
    every entry gives the largest spacing in the table; one below every entry is an error.
    """
    t = np.asarray(sorted((float(a), float(b)) for a, b in table), dtype=float)
    if t.ndim != 2 or len(t) < 2:
        raise InputError(f"spacing table {table!r}: expected at least two (spacing_mm, worst_deg) rows")
    s, w = t[:, 0], t[:, 1]
    if w[0] > tolerance_deg:
        raise InputError(
            f"tolerance {tolerance_deg} deg is below the table's smallest worst mismatch {w[0]} deg "
            f"(at {s[0]} mm); expected a tolerance the table reaches"
        )
    for k in range(len(s) - 1):
        if w[k] <= tolerance_deg < w[k + 1]:
            return float(s[k] + (s[k + 1] - s[k]) * (tolerance_deg - w[k]) / (w[k + 1] - w[k]))
    return float(s[-1])


def true_tangents(centerline_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length (N,) and unit tangent (N, 3) at every centerline point (central differences)."""
    c = np.asarray(centerline_mm, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    d = np.gradient(c, s, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return s, d


def milestone_s_mm(length_mm: float, spacing_mm: float) -> np.ndarray:
    """Milestone arc lengths: s_i = i Δ for i = 0 .. floor(L/Δ), plus s = L when the tail past
    the last of those is longer than Δ/2 (so the robot never holds one axis for more than Δ/2
    past a milestone at the vessel's end). Count: floor(L/Δ) + 1, or + 2 with the end milestone.
    """
    n = int(math.floor(length_mm / spacing_mm + 1e-9)) + 1
    ms = np.arange(n) * float(spacing_mm)
    if length_mm - ms[-1] > 0.5 * spacing_mm:
        ms = np.append(ms, float(length_mm))
    return ms


def milestones_at(centerline_mm: np.ndarray, spacing_mm: float, s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Milestone arc lengths (:func:`milestone_s_mm`) and positions c(s_i) on a centerline (mm)."""
    c = np.asarray(centerline_mm, dtype=float)
    if s is None:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    ms = milestone_s_mm(float(s[-1]), spacing_mm)
    m = np.stack([np.interp(ms, s, c[:, k]) for k in range(3)], axis=1)
    return ms, m


def worst_mismatch_deg(centerline_mm: np.ndarray, spacing_mm: float, *, _cache: tuple | None = None) -> float:
    """Worst angle (deg) between the held axis and the true tangent over the path at spacing Δ."""
    s, tang = _cache if _cache is not None else true_tangents(centerline_mm)
    ms, m = milestones_at(centerline_mm, spacing_mm, s)
    if len(ms) < 2:
        return 0.0
    held = milestone_tangents(m)
    # the state at s is the nearest milestone along s (midpoint rule, as Twin.milestone_of_s)
    mids = 0.5 * (ms[1:] + ms[:-1])
    state = np.searchsorted(mids, s, side="left")
    cos_min = float(np.clip(np.einsum("ij,ij->i", tang, held[state]), -1.0, 1.0).min())
    # the worst case sits at the interval ends (the midpoints), which fall between samples:
    # evaluate the interpolated true tangent there against both neighbouring held axes
    tm = np.stack([np.interp(mids, s, tang[:, k]) for k in range(3)], axis=1)
    tm /= np.linalg.norm(tm, axis=1, keepdims=True)
    cos_min = min(cos_min, float(np.einsum("ij,ij->i", tm, held[:-1]).min()), float(np.einsum("ij,ij->i", tm, held[1:]).min()))
    return float(np.degrees(np.arccos(np.clip(cos_min, -1.0, 1.0))))


def choose_spacing(
    centerline_mm: np.ndarray,
    *,
    retention: float = 0.95,
    model: str = "comsol",
    tolerance_deg: float | None = None,
    floor_mm: float = RESOLUTION_FLOOR_MM,
    max_spacing_mm: float = MAX_SPACING_MM,
    grid_step_mm: float = GRID_STEP_MM,
) -> SpacingChoice:
    """Apply the spacing rule to one centerline (mm). See the module docstring."""
    tol = float(tolerance_deg) if tolerance_deg is not None else tolerance_for_retention(retention, model)
    cache = true_tangents(centerline_mm)
    length = float(cache[0][-1])
    top = min(max_spacing_mm, length / 2.0)
    warnings: list[str] = []
    table = tuple((d, worst_mismatch_deg(centerline_mm, d, _cache=cache)) for d in REPORT_SPACINGS_MM if d <= top)
    if top <= floor_mm:
        w = worst_mismatch_deg(centerline_mm, floor_mm, _cache=cache)
        return SpacingChoice(floor_mm, tol, retention, model, w, "floor", table,
                             (f"path of {length:.2f} mm is too short for the spacing rule; using the {floor_mm} mm floor",))
    grid = np.arange(floor_mm, top + 1e-9, grid_step_mm)
    best, best_w, limited = None, 0.0, "max"
    for d in grid:
        w = worst_mismatch_deg(centerline_mm, float(d), _cache=cache)
        if w > tol:
            limited = "tolerance"
            break
        best, best_w = float(d), w
    if best is None:
        best, best_w, limited = floor_mm, worst_mismatch_deg(centerline_mm, floor_mm, _cache=cache), "floor"
        warnings.append(
            f"the worst mismatch at the {floor_mm} mm resolution floor is {best_w:.2f} deg, over the "
            f"{tol:.2f} deg tolerance; using the floor (the vessel bends faster than milestones can follow)"
        )
    return SpacingChoice(round(best, 6), tol, retention if tolerance_deg is None else None, model, best_w, limited,
                         table, tuple(warnings))


# -- adaptive milestones ----------------------------------------------------------------------

@dataclass(frozen=True)
class AdaptiveMilestones:
    """The adaptive rule's answer: milestone arc lengths, their held axes and the audit numbers.

    ``axes[i]`` is the axis held while the state is milestone i, CENTRED on that milestone's
    midpoint cell (the minimax axis of the true tangents there), not VISTA's chord
    (m_i - m_{i-1})/|.|: a chord is the tangent at the cell's START on a curve of constant
    turning, so it wastes half of the tolerance.
    """

    s_mm: np.ndarray
    axes: np.ndarray
    worst_mismatch_deg: float
    cell_worst_deg: np.ndarray
    tolerance_deg: float
    retention: float | None
    model: str
    floor_cells: int
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        gaps = np.diff(self.s_mm)
        return {
            "rule": "adaptive: a new milestone only where holding the current axis would exceed the tolerance "
                    "(greedy along s over midpoint cells), each held axis centred on its cell (minimax)",
            "tolerance_deg": round(self.tolerance_deg, 4),
            "retention": self.retention,
            "model": self.model,
            "worst_mismatch_deg": round(self.worst_mismatch_deg, 4),
            "milestones": int(len(self.s_mm)),
            "spacing_min_mm": round(float(gaps.min()), 4),
            "spacing_max_mm": round(float(gaps.max()), 4),
            "spacing_mean_mm": round(float(gaps.mean()), 4),
            "floor_mm": RESOLUTION_FLOOR_MM,
            "floor_cells": self.floor_cells,
            "held_interval": "midpoint before m_i to midpoint after m_i",
            "held_axis": "minimax centre of the true tangents over the cell (not the chord)",
            "cell_worst_deg": [round(float(w), 3) for w in self.cell_worst_deg],
        }


def _dense(centerline_mm: np.ndarray, step_mm: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    s_c, t_c = true_tangents(centerline_mm)
    n = max(2, int(math.ceil(s_c[-1] / step_mm)) + 1)
    s = np.linspace(0.0, float(s_c[-1]), n)
    t = np.stack([np.interp(s, s_c, t_c[:, k]) for k in range(3)], axis=1)
    return s, t / np.linalg.norm(t, axis=1, keepdims=True)


def minimax_axis(t: np.ndarray, iterations: int = 60) -> tuple[np.ndarray, float]:
    """Unit axis minimising the largest angle to the unit rows of ``t`` (Badoiu-Clarkson
    iterations on the sphere, started at the normalised endpoint bisector), and that angle (deg)."""
    a = t[0] + t[-1]
    if np.linalg.norm(a) < 1e-9:
        a = t.mean(axis=0)
    a = a / np.linalg.norm(a)
    best_a, best = a, float(np.degrees(np.arccos(np.clip(t @ a, -1, 1))).max())
    for k in range(1, iterations + 1):
        far = t[int(np.argmin(t @ a))]
        a = a + (far - a) / (k + 1)
        a /= np.linalg.norm(a)
        w = float(np.degrees(np.arccos(np.clip(t @ a, -1, 1))).max())
        if w < best:
            best_a, best = a.copy(), w
    return best_a, best


def _cone_deg(t: np.ndarray) -> float:
    """Cheap upper bound of the minimax angle: the largest angle to the endpoint bisector."""
    a = t[0] + t[-1]
    n = np.linalg.norm(a)
    if n < 1e-9:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(t @ (a / n), -1.0, 1.0))).max())


def adaptive_milestones(
    centerline_mm: np.ndarray,
    *,
    retention: float = 0.95,
    model: str = "comsol",
    tolerance_deg: float | None = None,
    floor_mm: float = RESOLUTION_FLOOR_MM,
    max_spacing_mm: float = MAX_SPACING_MM,
    step_mm: float = 0.1,
) -> AdaptiveMilestones:
    """Milestones placed only where the held axis would leave the tolerance.

    Greedy along s: milestone i's cell runs from the midpoint with milestone i-1 to the midpoint
    with milestone i+1, so choosing s_{i+1} sets where cell i ends (e = (s_i + s_{i+1})/2). The
    greedy takes the largest e for which the tangents over the cell fit in a cone of half-angle
    tolerance AND the next cell, from e to past s_{i+1} + floor, can still be held; gaps never fall
    below ``floor_mm`` (where the vessel turns faster than that, e.g. a kink, the floor is used
    and counted). Then each held axis is centred on its cell (:func:`minimax_axis`).
    """
    tol = float(tolerance_deg) if tolerance_deg is not None else tolerance_for_retention(retention, model)
    s, t = _dense(centerline_mm, step_mm)
    L = float(s[-1])
    idx = lambda x: int(np.clip(round(x / step_mm), 0, len(s) - 1))  # noqa: E731

    def ok(a: float, b: float) -> bool:
        i, j = idx(a), idx(b)
        return j <= i or _cone_deg(t[i:j + 1]) <= tol

    ms = [0.0]
    a = 0.0            # start of the current cell
    floor_cells = 0
    warnings: list[str] = []
    while True:
        si = ms[-1]
        if ok(a, L):
            break      # the current milestone holds to the end
        # largest cell end e in (si, si + max_spacing/2] with the cell and the next cell's start holdable
        lo_e, hi_e = si, min(L, si + 0.5 * max_spacing_mm)
        if ok(a, hi_e):
            e = hi_e
        else:
            while hi_e - lo_e > step_mm:
                m = 0.5 * (lo_e + hi_e)
                if ok(a, m):
                    lo_e = m
                else:
                    hi_e = m
            e = lo_e
        while e > si and not ok(e, min(L, 2 * e - si + floor_mm)):
            e -= step_mm
        nxt = 2 * e - si
        if nxt - si < floor_mm:
            nxt = si + floor_mm
            floor_cells += 1
        if nxt >= L - 1e-9:
            ms.append(L)
            break
        ms.append(nxt)
        a = 0.5 * (si + nxt)
    s_m = np.asarray(ms, dtype=float)
    if len(s_m) < 2:
        s_m = np.array([0.0, L])
    if L - s_m[-1] > 1e-6:
        s_m = np.append(s_m, L) if L - s_m[-1] >= floor_mm else np.append(s_m[:-1], L)
    s_m = _even_out(s_m, t, step_mm, floor_mm, tol)
    if floor_cells:
        warnings.append(f"{floor_cells} milestone gap(s) at the {floor_mm} mm resolution floor: the vessel turns faster than "
                        "milestones can follow there (a kink); the held axis mismatch exceeds the tolerance locally")
    mids = 0.5 * (s_m[1:] + s_m[:-1])
    bounds = np.concatenate([[0.0], mids, [L]])
    axes = np.zeros((len(s_m), 3))
    cell_worst = np.zeros(len(s_m))
    for i in range(len(s_m)):
        i0, i1 = idx(bounds[i]), idx(bounds[i + 1])
        axes[i], cell_worst[i] = minimax_axis(t[i0:max(i1, i0) + 1])
    return AdaptiveMilestones(s_m, axes, float(cell_worst.max()), cell_worst, tol,
                              retention if tolerance_deg is None else None, model, floor_cells, tuple(warnings))


def _even_out(s_m: np.ndarray, t: np.ndarray, step_mm: float, floor_mm: float, tol: float, sweeps: int = 4) -> np.ndarray:
    """Refinement with the milestone count fixed: move each interior milestone toward the middle
    of its neighbours as far as the cells around it stay within ``tol`` (or no worse than now).
    The greedy leaves alternating short and long gaps (each cell end pushed as far as it goes,
    and midpoint cells of a first half-cell force the alternation); this evens them out."""
    s_m = s_m.copy()
    n, L = len(s_m), float(s_m[-1])
    last = len(t) - 1

    def cell(i: int, sm: np.ndarray) -> float:
        a = 0.0 if i == 0 else 0.5 * (sm[i - 1] + sm[i])
        b = L if i == len(sm) - 1 else 0.5 * (sm[i] + sm[i + 1])
        i0, i1 = int(min(last, round(a / step_mm))), int(min(last, round(b / step_mm)))
        return _cone_deg(t[i0:max(i0, i1) + 1])

    def local(i: int, x: float) -> float:
        sm = s_m.copy()
        sm[i] = x
        return max(cell(j, sm) for j in (i - 1, i, i + 1) if 0 <= j < n)

    # feasible-first, then as close to the middle of its neighbours as the tolerance allows
    for _ in range(sweeps):
        for i in range(1, n - 1):
            lo, hi = s_m[i - 1] + floor_mm, s_m[i + 1] - floor_mm
            if hi <= lo:
                continue
            here = local(i, s_m[i])
            limit = max(tol, here)
            mid = 0.5 * (s_m[i - 1] + s_m[i + 1])
            xs = np.linspace(lo, hi, 41)
            for x in xs[np.argsort(np.abs(xs - mid))]:
                if abs(x - mid) >= abs(s_m[i] - mid):
                    break
                if local(i, float(x)) <= limit:
                    s_m[i] = float(x)
                    break
    return s_m


def held_mismatch_deg(centerline_mm: np.ndarray, milestone_s_mm: np.ndarray, axes: np.ndarray, s_mm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(s, mismatch deg) along the path when ``axes[i]`` is held over milestone i's midpoint cell."""
    s, t = _dense(centerline_mm, 0.1) if s_mm is None else (s_mm, None)
    if t is None:
        s_c, t_c = true_tangents(centerline_mm)
        t = np.stack([np.interp(s, s_c, t_c[:, k]) for k in range(3)], axis=1)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
    ms = np.asarray(milestone_s_mm, dtype=float)
    state = np.searchsorted(0.5 * (ms[1:] + ms[:-1]), s, side="left")
    held = np.asarray(axes, dtype=float)[state]
    return s, np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t, held), -1.0, 1.0)))


def adaptive_twin(twin, *, retention: float = 0.95, model: str = "comsol"):
    """``twin`` with its milestones, held axes and actuator milestones replaced by the adaptive
    rule's (:func:`adaptive_milestones`); ``spacing_mm`` becomes the mean gap and the provenance
    records the rule, the milestones and the worst mismatch (``provenance["spacing"]``)."""
    from dataclasses import replace as _replace

    from vistad.twin.actuator import ActuatorOptions, actuator_milestones

    a = adaptive_milestones(twin.centerline_mm, retention=retention, model=model)
    m = twin.point_at(a.s_mm)
    prov = dict(twin.provenance)
    act_opts = ActuatorOptions()
    raw_act = ((prov.get("parameters") or {}).get("actuator")) or {}
    if isinstance(raw_act, dict):
        keep = {k: raw_act[k] for k in ("distance_mm", "lead_mm", "approach_mode", "smoothing_mm", "max_turn_deg") if k in raw_act}
        if "approach" in raw_act:
            keep["approach"] = tuple(float(x) for x in raw_act["approach"])
        act_opts = ActuatorOptions(**keep)
    acts, act_summary = actuator_milestones(m, a.axes, a.s_mm, act_opts)
    rule = a.to_json()
    rule["milestone_s_mm"] = [round(float(x), 4) for x in a.s_mm]
    prov["spacing"] = rule
    prov["actuator"] = act_summary
    prov["worst_mismatch_deg"] = round(a.worst_mismatch_deg, 4)
    prov["warnings"] = list(prov.get("warnings") or []) + list(a.warnings)
    params = dict(prov.get("parameters") or {})
    params["spacing_mm"] = "adaptive"
    params["retention"] = retention
    prov["parameters"] = params
    return _replace(twin, milestones_mm=m, milestone_s_mm=a.s_mm, tangents=a.axes,
                    spacing_mm=float(np.diff(a.s_mm).mean()), actuator_milestones=acts, provenance=prov)
