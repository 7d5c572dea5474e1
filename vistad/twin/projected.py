"""The twin's centerline as the C-arm sees it, and the midpoint rule with hysteresis.

Both twin-constrained localizers (milestone, kalman) resample the centerline on a uniform arc
length grid, project it once through the registration and search the resulting 2-D polyline
(image pixels, each vertex tagged with its s in twin millimetres). :class:`ProjectedCenterline`
is that polyline, built once per localizer; :func:`milestone_with_hysteresis` is the one
definition of "which milestone is s in", used by the localizers on measured s and by replay and
the tests on the true s.
"""

from __future__ import annotations

import math
from typing import Any, TYPE_CHECKING, NamedTuple

import numpy as np

from vistad.errors import InputError

if TYPE_CHECKING:
    from vistad.twin.model import Twin
    from vistad.twin.projection import Projection


def milestone_with_hysteresis(milestone_s_mm: np.ndarray, current: int | None, s_mm: float, hysteresis_mm: float) -> int:
    """The paper's midpoint rule with a hysteresis band, as a pure function of the previous index.

    From ``current`` the index rises to j while s > (s_{j-1} + s_j)/2 + h and falls to j while
    s < (s_j + s_{j+1})/2 - h. With ``current`` None (no previous state) it is the plain midpoint
    rule (the milestone whose Voronoi cell along s holds s).
    """
    ms = np.asarray(milestone_s_mm, dtype=float)
    mids = 0.5 * (ms[:-1] + ms[1:])
    if current is None:
        return int(np.searchsorted(mids, s_mm, side="left"))
    up = int(np.searchsorted(mids + hysteresis_mm, s_mm, side="left"))      # highest index reachable upward
    down = int(np.searchsorted(mids - hysteresis_mm, s_mm, side="right"))   # lowest index reachable downward
    if up > current:
        return up
    if down < current:
        return down
    return int(current)


class ProjectedCenterline:
    """The twin centerline every ``step_mm`` of s, in the twin frame (``xyz_mm``) and projected
    to image pixels (``uv_px``), with the segment geometry for nearest-point searches.

    ``s_mm``: (n,) uniform arc lengths 0..L; ``xyz_mm``: (n, 3); ``uv_px``: (n, 2);
    ``seg_a``/``seg_d``/``seg_dd``: segment starts, directions and squared lengths (pixels).
    Raises InputError when the registration maps part of the twin to non-finite pixels (the
    twin behind the source), naming what to check.
    """

    def __init__(self, twin: "Twin", projection: "Projection", step_mm: float) -> None:
        L = float(twin.length_mm)
        n = max(2, int(math.ceil(L / step_mm)) + 1)
        self.length_mm = L
        self.step_mm = L / (n - 1)
        self.s_mm = np.linspace(0.0, L, n)
        self.xyz_mm = np.asarray(twin.point_at(self.s_mm), dtype=float)
        self.uv_px = np.asarray(projection.project(self.xyz_mm), dtype=float)
        if not np.all(np.isfinite(self.uv_px)):
            raise InputError("registration projects part of the twin to non-finite pixels (behind the source?); check the registration file")
        self.seg_a = self.uv_px[:-1]
        self.seg_d = np.diff(self.uv_px, axis=0)
        self.seg_dd = np.maximum((self.seg_d**2).sum(axis=1), 1e-12)
        self._projection = projection

    def __len__(self) -> int:
        return len(self.s_mm)

    def derivative_px_per_mm(self) -> np.ndarray:
        """d(projection)/ds at every vertex, (n, 2) pixels per mm of s: J_Pi(c(s)) c'(s)."""
        dc = np.gradient(self.xyz_mm, self.s_mm, axis=0)
        return np.array([np.asarray(self._projection.jacobian(p), dtype=float) @ d for p, d in zip(self.xyz_mm, dc)])

    def mm_per_px(self) -> np.ndarray:
        """The registration's scale at every vertex (mm per pixel)."""
        return np.array([float(self._projection.mm_per_px(p)) for p in self.xyz_mm])

    def nearest_px(self, u: float, v: float, s_lo: float, s_hi: float) -> tuple[float, float]:
        """(s mm, distance px) of the projected centerline point nearest to (u, v) with s in
        [s_lo, s_hi] (clamped to [0, L])."""
        n = len(self.seg_a)
        j0 = max(0, int(np.searchsorted(self.s_mm, s_lo, side="right")) - 1)
        j1 = min(n, int(np.searchsorted(self.s_mm, s_hi, side="left")) + 1)
        if j1 <= j0:
            j0, j1 = max(0, min(j0, n - 1)), max(1, min(j0, n - 1) + 1)
        a, d = self.seg_a[j0:j1], self.seg_d[j0:j1]
        pu, pv = u - a[:, 0], v - a[:, 1]
        t = np.clip((pu * d[:, 0] + pv * d[:, 1]) / self.seg_dd[j0:j1], 0.0, 1.0)
        du, dv = pu - t * d[:, 0], pv - t * d[:, 1]
        d2 = du * du + dv * dv
        k = int(np.argmin(d2))
        j = j0 + k
        return float(self.s_mm[j] + t[k] * (self.s_mm[j + 1] - self.s_mm[j])), math.sqrt(float(d2[k]))

    def at(self, s_mm: float) -> tuple[float, float]:
        """The projected point at arc length s (pixels), linear between vertices."""
        return (float(np.interp(s_mm, self.s_mm, self.uv_px[:, 0])), float(np.interp(s_mm, self.s_mm, self.uv_px[:, 1])))


class BranchMatch(NamedTuple):
    """A detection's nearest point on a branch not taken: route junction index ``junction``
    (into ``route.junctions``), graph ``edge``, ``b_mm`` along the branch from the junction,
    ``dist_px`` from the detection."""

    junction: int
    edge: int
    b_mm: float
    dist_px: float


def back_out_reachable(off: BranchMatch, s_junction_mm: float, s_mm: float, dt_s: float, max_speed_mm_s: float, margin_mm: float) -> bool:
    """Whether a robot last seen ``off.b_mm`` into a branch not taken (``dt_s`` ago) can be at
    route arc length ``s_mm`` now: the way back runs through the junction (s_junction_mm), so
    the path is b + |s - s_k| and must not exceed max_speed * dt + margin.

    Why: a latched wrong turn is cleared only by on-route evidence the robot can have produced.
    A brighter blob on the route (a distractor, a second robot, an instrument) near the
    junction while the robot is still deep in the wrong branch would otherwise end the
    off-route state, and the reverse policy's retry would then drive forward from the branch."""
    return off.b_mm + abs(s_mm - s_junction_mm) <= max_speed_mm_s * max(0.0, dt_s) + margin_mm


def branch_reachable(branches: "ProjectedBranches", m: BranchMatch, from_mm: Any, dt_s: float, max_speed_mm_s: float, margin_mm: float) -> bool:
    """Whether a robot last at ``from_mm`` (twin mm: the state's position on the route) ``dt_s``
    ago can be where branch match ``m`` puts it now: the straight distance (never more than the
    way there, so the robot's own entry always passes) within max_speed * dt + margin.

    Why: every candidate is tested against the branches (a brighter blob on the route must not
    hide a wrong turn), so a blob parked in a branch not taken (a distractor, an instrument) would
    otherwise be a wrong turn whenever the robot nears that junction, and with the reverse policy
    spend its retries."""
    q = branches.point_mm(m.junction, m.edge, m.b_mm)
    return float(np.linalg.norm(q - np.asarray(from_mm, dtype=float))) <= max_speed_mm_s * max(0.0, dt_s) + margin_mm


class ProjectedBranches:
    """The branches a route twin does NOT take, projected once like the route (pixels).

    A route twin (:mod:`vistad.twin.route`) lists, per junction k at route arc length s_k, the
    first centimetres of every other branch there (twin mm, from the junction outward). Each is
    resampled every ``step_mm`` and projected; :meth:`test` says whether a detection fits one of
    them clearly better than the route (a wrong turn). Empty (falsy) for a twin without a route.
    """

    def __init__(self, twin: "Twin", projection: "Projection", step_mm: float) -> None:
        self._items: list[tuple[int, int, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._xyz: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}   # (junction, edge) -> (b mm, twin mm points)
        route = getattr(twin, "route", None) or {}
        for k, j in enumerate(route.get("junctions") or []):
            for o in j.get("other_edges") or []:
                c = np.asarray(o["centerline_mm"], dtype=float)
                sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
                if sc[-1] <= 0:
                    continue
                n = max(2, int(math.ceil(sc[-1] / step_mm)) + 1)
                b = np.linspace(0.0, sc[-1], n)
                xyz = np.stack([np.interp(b, sc, c[:, i]) for i in range(3)], axis=1)
                uv = np.asarray(projection.project(xyz), dtype=float)
                if not np.all(np.isfinite(uv)):
                    raise InputError("registration projects part of a branch of the route twin to non-finite pixels; check the registration file")
                d = np.diff(uv, axis=0)
                self._items.append((k, int(o["edge"]), float(j["s_mm"]), b, uv, uv[:-1], d, np.maximum((d**2).sum(axis=1), 1e-12)))
                self._xyz[(k, int(o["edge"]))] = (b, xyz)

    def __bool__(self) -> bool:
        return bool(self._items)

    def nearest(self, u: float, v: float, s_lo: float, s_hi: float, latched: tuple[int, int] | None = None) -> BranchMatch | None:
        """The nearest point over the branches whose junction lies in [s_lo, s_hi] of route s
        (the robot can only have turned into a branch at a junction it can have reached), plus
        the ``latched`` (junction, edge) branch whatever s."""
        best: BranchMatch | None = None
        for k, edge, s_k, b, _uv, a, d, dd in self._items:
            if not (s_lo <= s_k <= s_hi or latched == (k, edge)):
                continue
            pu, pv = u - a[:, 0], v - a[:, 1]
            t = np.clip((pu * d[:, 0] + pv * d[:, 1]) / dd, 0.0, 1.0)
            du, dv = pu - t * d[:, 0], pv - t * d[:, 1]
            d2 = du * du + dv * dv
            i = int(np.argmin(d2))
            dist = math.sqrt(float(d2[i]))
            if best is None or dist < best.dist_px:
                best = BranchMatch(k, edge, float(b[i] + t[i] * (b[i + 1] - b[i])), dist)
        return best

    def near(self, s_lo: float, s_hi: float, latched: tuple[int, int] | None = None) -> bool:
        """Whether any branch is worth testing: a junction in [s_lo, s_hi], or a latched branch.
        Plain Python over a few junctions, so a frame far from every junction costs ~1 us."""
        if latched is not None:
            return True
        return any(s_lo <= item[2] <= s_hi for item in self._items)

    def point_mm(self, junction: int, edge: int, b_mm: float) -> np.ndarray:
        """The twin-frame point ``b_mm`` along branch ``edge`` of route junction ``junction``."""
        b, xyz = self._xyz[(junction, edge)]
        return np.array([np.interp(b_mm, b, xyz[:, q]) for q in range(3)])

    def junction_s_mm(self, k: int) -> float:
        for kk, _e, s_k, *_ in self._items:
            if kk == k:
                return s_k
        raise KeyError(k)

    def test(self, u: float, v: float, route_dist_px: float, s_lo: float, s_hi: float, *, gate_px: float,
             min_into_mm: float, margin_px: float, latched: tuple[int, int] | None = None) -> BranchMatch | None:
        """The wrong turn a detection at (u, v) shows, or None.

        Off route when the detection lies within ``gate_px`` of a branch not taken, at least
        ``min_into_mm`` into it (near the junction the branch and the route overlap in the
        image) and nearer to it than to the route by ``margin_px``. Once latched on a branch
        the margin is dropped (hysteresis: the same evidence keeps the state off route)."""
        m = self.nearest(u, v, s_lo, s_hi, latched)
        if m is None or m.dist_px > gate_px:
            return None
        held = latched == (m.junction, m.edge)
        if m.b_mm < (0.5 * min_into_mm if held else min_into_mm):
            return None
        if m.dist_px + (0.0 if held else margin_px) >= route_dist_px:
            return None
        return m
