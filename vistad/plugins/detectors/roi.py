"""The region of interest, shared by every detector: validated once, clipped per image.

Only detections inside the ROI count (VISTA step 3): instruments and anatomy outside it are
never candidates. Two kinds, combined when both are given: the operator's box (``roi_px``) and,
by default whenever a twin and a registration are configured, a band around the twin's
projected centerline (:class:`CenterlineBand`). Coordinates are image pixels (u right, v down).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from vistad.errors import InputError


def check_roi(roi: Any) -> tuple[float, float, float, float] | None:
    """``roi`` as (u0, v0, u1, v1) floats, None for the whole image; InputError if malformed."""
    if roi is None:
        return None
    try:
        u0, v0, u1, v1 = (float(x) for x in roi)
    except (TypeError, ValueError):
        raise InputError(f"roi_px = {roi!r}, expected four numbers u0, v0, u1, v1") from None
    if not all(math.isfinite(x) for x in (u0, v0, u1, v1)) or u1 <= u0 or v1 <= v0:
        raise InputError(f"roi_px = {roi!r}, expected finite u0 < u1 and v0 < v1 (pixels)")
    return (u0, v0, u1, v1)


def roi_box(roi: tuple[float, float, float, float] | None, w: int, h: int) -> tuple[int, int, int, int] | None:
    """The ROI as integer pixel bounds [u0, u1) x [v0, v1) clipped to a w x h image; None if it
    does not overlap the image."""
    if roi is None:
        return (0, 0, w, h)
    u0, v0, u1, v1 = roi
    box = (max(0, int(math.ceil(u0))), max(0, int(math.ceil(v0))), min(w, int(math.floor(u1)) + 1), min(h, int(math.floor(v1)) + 1))
    return box if box[2] > box[0] and box[3] > box[1] else None


class CenterlineBand:
    """The twin's centerline projected through the registration, and a band around it (image px).

    The default ROI of every detector (issue 19): the robot is inside the lumen, so a candidate
    farther from the projected centerline than the lumen radius plus the registration error and
    the robot's own half size is not the robot. Fiducials, markers and instruments off the vessel
    are excluded without the operator drawing pixels.

    ``points_px`` (N, 2) are the projected centerline samples, ``s_mm`` (N,) their arc length on
    the twin, ``half_width_px`` the band's half width and ``mm_per_px`` the scale at each sample.
    This is the same geometry the milestone and kalman localizers build (the shared
    ``twin/projected.py`` ProjectedCenterline will replace :meth:`from_twin`'s projection step).
    """

    def __init__(self, points_px: np.ndarray, s_mm: np.ndarray, mm_per_px: np.ndarray, half_width_mm: float,
                 search_px: np.ndarray | None = None, search_s_mm: np.ndarray | None = None) -> None:
        """``search_px`` / ``search_s_mm``: the polyline to search along when it is more than the
        centerline (a route twin: the route plus an out-and-back excursion into every branch not
        taken, :func:`vistad.twin.route.search_polyline`; a branch point carries its junction's
        s), so that a robot that took a wrong turn is still detected and the localizer can flag
        it. ``uv_at`` keeps following the centerline itself."""
        self.points_px = np.asarray(points_px, dtype=float)
        self.s_mm = np.asarray(s_mm, dtype=float)
        self.mm_per_px = np.asarray(mm_per_px, dtype=float)
        self.half_width_mm = float(half_width_mm)
        self.half_width_px = self.half_width_mm / max(1e-9, float(self.mm_per_px.min()))
        self.search_px = self.points_px if search_px is None else np.asarray(search_px, dtype=float)
        self.search_s_mm = self.s_mm if search_s_mm is None else np.asarray(search_s_mm, dtype=float)
        self._a = self.search_px[:-1]
        self._d = np.diff(self.search_px, axis=0)
        self._dd = np.maximum((self._d**2).sum(axis=1), 1e-12)
        self._masks: dict[tuple[int, int], np.ndarray] = {}

    @classmethod
    def from_twin(cls, twin: Any, projection: Any, half_width_mm: float, step_mm: float = 0.5) -> "CenterlineBand":
        """Project the twin's centerline every ``step_mm``; InputError if it leaves the finite plane."""
        L = float(twin.length_mm)
        s = np.linspace(0.0, L, max(2, int(math.ceil(L / step_mm)) + 1))
        pts = np.asarray(projection.project(twin.point_at(s)), dtype=float)
        if not np.all(np.isfinite(pts)):
            raise InputError("registration projects part of the twin to non-finite pixels (behind the source?); check the registration file")
        # the scale at a few points along the vessel, interpolated (perspective: it varies with depth)
        ks = np.linspace(0.0, L, 9)
        k_mm = np.array([float(projection.mm_per_px(p)) for p in twin.point_at(ks)])
        search_px = search_s = None
        if twin.route is not None and twin.route.get("junctions"):
            from vistad.twin.route import search_polyline

            poly_mm, search_s = search_polyline(twin)
            search_px = np.asarray(projection.project(poly_mm), dtype=float)
            if not np.all(np.isfinite(search_px)):
                raise InputError("registration projects part of a branch not taken to non-finite pixels (behind the source?); check the registration file")
        return cls(pts, s, np.interp(s, ks, k_mm), half_width_mm, search_px, search_s)

    @classmethod
    def from_context(cls, ctx: Any, half_width_mm: float) -> "CenterlineBand | None":
        """The band for a plugin context, or None without a twin and a registration (or width 0)."""
        if half_width_mm <= 0 or ctx.twin is None or ctx.projection is None:
            return None
        return cls.from_twin(ctx.twin, ctx.projection, half_width_mm)

    def box(self, w: int, h: int, margin_px: float = 0.0) -> tuple[int, int, int, int] | None:
        """The band's bounding box grown by ``margin_px``, as [u0, u1) x [v0, v1) clipped to the image."""
        r = self.half_width_px + margin_px
        lo = self.search_px.min(axis=0) - r
        hi = self.search_px.max(axis=0) + r
        box = (max(0, int(math.floor(lo[0]))), max(0, int(math.floor(lo[1]))),
               min(w, int(math.ceil(hi[0])) + 1), min(h, int(math.ceil(hi[1])) + 1))
        return box if box[2] > box[0] and box[3] > box[1] else None

    def nearest(self, u: float, v: float) -> tuple[float, float]:
        """(distance px, arc length mm) of the nearest point of the searched polyline (the projected
        centerline; on a route twin also the branches not taken, at their junction's s)."""
        pu, pv = u - self._a[:, 0], v - self._a[:, 1]
        t = np.clip((pu * self._d[:, 0] + pv * self._d[:, 1]) / self._dd, 0.0, 1.0)
        du, dv = pu - t * self._d[:, 0], pv - t * self._d[:, 1]
        d2 = du * du + dv * dv
        j = int(np.argmin(d2))
        s = self.search_s_mm
        return math.sqrt(float(d2[j])), float(s[j] + t[j] * (s[j + 1] - s[j]))

    def contains(self, u: float, v: float) -> bool:
        return self.nearest(u, v)[0] <= self.half_width_px

    def uv_at(self, s_mm: float) -> tuple[float, float]:
        return (float(np.interp(s_mm, self.s_mm, self.points_px[:, 0])), float(np.interp(s_mm, self.s_mm, self.points_px[:, 1])))

    def mask(self, w: int, h: int) -> np.ndarray:
        """uint8 (h, w): 255 inside the band (cached per image size)."""
        m = self._masks.get((w, h))
        if m is None:
            m = np.zeros((h, w), np.uint8)
            q = np.round(self.search_px * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(m, [q], False, 255, thickness=max(1, int(round(2 * self.half_width_px))), lineType=cv2.LINE_8, shift=4)
            self._masks[(w, h)] = m
        return m
