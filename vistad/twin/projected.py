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
from typing import TYPE_CHECKING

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

    def at(self, s_mm: float) -> tuple[float, float]:
        """The projected point at arc length s (pixels), linear between vertices."""
        return (float(np.interp(s_mm, self.s_mm, self.uv_px[:, 0])), float(np.interp(s_mm, self.s_mm, self.uv_px[:, 1])))
