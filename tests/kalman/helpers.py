"""Twins, contexts, rendered and synthetic sequences for the kalman localizer tests."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.localizers.kalman import KalmanLocalizer
from vistad.protocols import PluginContext
from vistad.sim.phantoms import Phantom
from vistad.twin.model import Twin, milestone_tangents
from vistad.twin.projection import AffineProjection
from vistad.types import Detection


def twin_from_phantom(phantom: Phantom, spacing_mm: float = 5.0) -> Twin:
    """A twin straight from the analytic centreline (stands in for `vistad twin build`)."""
    n = int(np.ceil(phantom.length_mm / spacing_mm)) + 1
    ms = np.linspace(0.0, phantom.length_mm, n)
    m = phantom.point_at(ms)
    return Twin(centerline_mm=phantom.sample(0.5), milestones_mm=m, milestone_s_mm=ms, tangents=milestone_tangents(m),
                spacing_mm=float(ms[1] - ms[0]), lumen_radius_mm=phantom.lumen_radius_mm)


def straight_twin(length_mm: float = 400.0, spacing_mm: float = 5.0) -> Twin:
    x = np.arange(0.0, length_mm + 1e-9, 0.5)
    c = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    ms = np.arange(0.0, length_mm + 1e-9, spacing_mm)
    m = np.stack([ms, np.zeros_like(ms), np.zeros_like(ms)], axis=1)
    return Twin(centerline_mm=c, milestones_mm=m, milestone_s_mm=ms, tangents=milestone_tangents(m), spacing_mm=spacing_mm)


def drop_z(px_per_mm: float = 5.0, offset_px: tuple[float, float] = (20.0, 256.0), size: tuple[int, int] = (2100, 512)) -> AffineProjection:
    """u = k x + u0, v = k y + v0 (a projection along z; 0.2 mm/px by default)."""
    A = np.array([[px_per_mm, 0.0, 0.0, offset_px[0]], [0.0, px_per_mm, 0.0, offset_px[1]]])
    return AffineProjection(A=A, image_size=size)


def make_ctx(twin: Twin, projection) -> PluginContext:
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin, projection=projection)


def kalman(twin: Twin, projection, **opts) -> KalmanLocalizer:
    return KalmanLocalizer(KalmanLocalizer.Options(**opts), make_ctx(twin, projection))


def det_at(projection, point_mm, conf: float = 0.9, noise_px: float = 0.0, rng: np.random.Generator | None = None) -> Detection:
    u, v = projection.project(np.asarray(point_mm, dtype=float))
    if noise_px:
        assert rng is not None
        u, v = u + rng.normal(0.0, noise_px), v + rng.normal(0.0, noise_px)
    return Detection(float(u), float(v), conf)


@dataclass
class Track:
    """Per-frame outcome of a run: estimated and true s, 3-D error, flags."""

    t: list[float] = field(default_factory=list)
    s_true: list[float] = field(default_factory=list)
    s_est: list[float] = field(default_factory=list)
    err_mm: list[float] = field(default_factory=list)
    uncertain: list[bool] = field(default_factory=list)
    accepted: list[bool] = field(default_factory=list)

    def add(self, t: float, s_true: float, pos_true, state) -> None:
        self.t.append(t)
        self.s_true.append(s_true)
        self.s_est.append(state.s_mm)
        self.err_mm.append(float(np.linalg.norm(np.subtract(state.position_mm, pos_true))))
        self.uncertain.append(bool(state.uncertain))
        self.accepted.append(state.detection is not None)

    @property
    def mean_mm(self) -> float:
        return float(np.mean(self.err_mm))

    @property
    def p95_mm(self) -> float:
        return float(np.percentile(self.err_mm, 95))

    def max_s_error(self) -> float:
        return float(np.max(np.abs(np.subtract(self.s_est, self.s_true))))


def chi2_band(dof: int, p: float = 0.95) -> tuple[float, float]:
    from scipy.stats import chi2

    a = (1.0 - p) / 2.0
    return float(chi2.ppf(a, dof)), float(chi2.ppf(1.0 - a, dof))


def cv_truth(rng: np.random.Generator, n: int, dt: float, q: float, s0: float, v_std: float) -> np.ndarray:
    """(n, 2) samples of [s, v] from the filter's own model: constant velocity + white-noise
    acceleration of density q (exact discretisation), v0 ~ N(0, v_std^2)."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    Lq = np.linalg.cholesky(Q)
    x = np.array([s0, rng.normal(0.0, v_std)])
    out = [x]
    for _ in range(n - 1):
        x = F @ x + Lq @ rng.standard_normal(2)
        out.append(x)
    return np.array(out)
