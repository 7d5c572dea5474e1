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
