"""Small twins, projections and contexts for the localizer tests (built directly, no mesh)."""

from __future__ import annotations

import numpy as np

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.protocols import PluginContext
from vistad.sim.phantoms import get_phantom
from vistad.twin.model import Twin, milestone_tangents
from vistad.twin.projection import AffineProjection


def twin_from_points(centerline_mm: np.ndarray, spacing_mm: float = 2.0) -> Twin:
    """A twin with milestones every ``spacing_mm`` of arc length (first at s = 0)."""
    c = np.asarray(centerline_mm, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    ms = np.arange(0.0, s[-1] + 1e-9, spacing_mm)
    mp = np.stack([np.interp(ms, s, c[:, k]) for k in range(3)], axis=1)
    return Twin(centerline_mm=c, milestones_mm=mp, milestone_s_mm=ms, tangents=milestone_tangents(mp), spacing_mm=spacing_mm)


def straight_twin(length_mm: float = 100.0, spacing_mm: float = 2.0) -> Twin:
    x = np.arange(0.0, length_mm + 1e-9, 0.25)
    return twin_from_points(np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1), spacing_mm)


def loop_twin(spacing_mm: float = 2.0) -> Twin:
    """The ``loop`` phantom (its projection along z crosses itself) as a twin."""
    return twin_from_points(get_phantom("loop").sample(0.25), spacing_mm)


def drop_z_projection(px_per_mm: float = 5.0, offset_px: tuple[float, float] = (60.0, 60.0), size: tuple[int, int] = (512, 512)) -> AffineProjection:
    """u = k x + u0, v = k y + v0: a projection along z (0.2 mm/px by default)."""
    A = np.array([[px_per_mm, 0.0, 0.0, offset_px[0]], [0.0, px_per_mm, 0.0, offset_px[1]]])
    return AffineProjection(A=A, image_size=size)


def make_ctx(twin: Twin | None = None, projection=None, roi_px=None) -> PluginContext:
    faults: list = []
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=faults.append, twin=twin, projection=projection, roi_px=roi_px)
    ctx.shared["faults"] = faults
    return ctx
