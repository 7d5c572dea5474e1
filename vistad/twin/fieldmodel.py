"""The planner's own field model: a point dipole spinning about Omega, vectorised over poses and
path samples (numpy broadcasting; no per-point Python).

For a magnet at P spinning about the unit axis Omega (moment |M| turning in the plane
perpendicular to Omega) and a robot at c with unit vessel tangent t (twin frame, mm), with
p = c - P, p̂ = p/|p| and H = 3 p̂p̂ᵀ - I (PHYSICS.md 2.2):

* the field at the robot rotates about ``omega_h ∝ (1.5 p̂p̂ᵀ - I) Omega``; the **mismatch** is
  the angle between omega_h and ``sense * t`` (one sense per pose: a field axis that turns
  through 90 deg along the stretch is a violation, not a small error);
* the field traces an ellipse ``B(phi) = k H (cos phi e1 + sin phi e2) |M|`` with
  k = mu0 / (4 pi |p|^3). Only its part in the robot's cross-section (perpendicular to t)
  turns the robot, so the **weakest rotating component** is the minor semi-axis of the ellipse
  projected onto that plane (the smallest singular value of (I - ttᵀ) k H [e1 e2] |M|);
* the **axial pull** is the revolution-mean gradient force along t on a robot moment m_r that
  follows the field, ``m_r d<|B|>/ds``, with <|B|> taken as the ellipse's RMS radius and the
  derivative by a central difference of ``h_mm`` along t.

This is deliberately independent of the simulated bench (vistad.sim.field): the planner plans
on its model, the simulator only measures.
"""

from __future__ import annotations

import math

import numpy as np

MU0 = 4e-7 * math.pi


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perpendicular_basis(omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit e1, e2 = omega x e1 perpendicular to each row of ``omega`` (..., 3)."""
    w = unit(omega)
    ref = np.where(np.abs(w[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = unit(np.cross(w, ref))
    return e1, np.cross(w, e1)


def evaluate(
    magnet_mm: np.ndarray,
    spin_axis: np.ndarray,
    points_mm: np.ndarray,
    tangents: np.ndarray,
    *,
    magnet_moment_Am2: float,
    robot_moment_Am2: float,
    sense: np.ndarray | None = None,
    with_pull: bool = True,
    h_mm: float = 0.5,
) -> dict[str, np.ndarray]:
    """Field quantities for K poses at N path samples: arrays of shape (K, N).

    ``magnet_mm``/``spin_axis``: (K, 3); ``points_mm``/``tangents``: (N, 3). ``sense`` (K,) of
    +-1 fixes the travel sense per pose; None takes each pose's sense at sample 0. Returns
    ``mismatch_deg``, ``distance_mm``, ``field_mT`` (weakest rotating component in the robot's
    cross-section), ``pull_mN`` (axial pull along +t, positive toward increasing s) and
    ``sense`` (K,).
    """
    P = np.asarray(magnet_mm, dtype=float)[:, None, :]
    W = unit(np.asarray(spin_axis, dtype=float))[:, None, :]
    c = np.asarray(points_mm, dtype=float)[None, :, :]
    t = np.asarray(tangents, dtype=float)[None, :, :]
    p = c - P
    r = np.linalg.norm(p, axis=-1)
    ph = p / r[..., None]
    pw = np.einsum("knc,knc->kn", ph, np.broadcast_to(W, ph.shape))
    w = 1.5 * pw[..., None] * ph - W
    cos = np.einsum("knc,knc->kn", w, np.broadcast_to(t, w.shape)) / np.linalg.norm(w, axis=-1)
    if sense is None:
        sense = np.where(cos[:, 0] >= 0.0, 1.0, -1.0)
    sense = np.asarray(sense, dtype=float)
    mismatch = np.degrees(np.arccos(np.clip(cos * sense[:, None], -1.0, 1.0)))

    e1, e2 = perpendicular_basis(W[:, 0, :])
    field_T, rms_T = _ellipse(ph, r, e1[:, None, :], e2[:, None, :], t, magnet_moment_Am2)
    out = {"mismatch_deg": mismatch, "distance_mm": r, "field_mT": field_T * 1e3, "sense": sense}
    if with_pull:
        plus = _rms(c + h_mm * t - P, e1[:, None, :], e2[:, None, :], magnet_moment_Am2)
        minus = _rms(c - h_mm * t - P, e1[:, None, :], e2[:, None, :], magnet_moment_Am2)
        out["pull_mN"] = robot_moment_Am2 * (plus - minus) / (2.0 * h_mm * 1e-3) * 1e3
    return out


def _hx(ph: np.ndarray, e: np.ndarray) -> np.ndarray:
    """H e = 3 (p̂.e) p̂ - e (broadcast)."""
    return 3.0 * np.sum(ph * e, axis=-1, keepdims=True) * ph - e


def _ellipse(ph, r_mm, e1, e2, t, moment):
    """(weakest rotating field in the plane perpendicular to t, RMS field) in tesla."""
    k = MU0 * moment / (4.0 * math.pi * (r_mm * 1e-3) ** 3)
    a = _hx(ph, e1)
    b = _hx(ph, e2)
    rms = k * np.sqrt(0.5 * (np.sum(a * a, -1) + np.sum(b * b, -1)))
    a = a - np.sum(a * t, -1, keepdims=True) * t
    b = b - np.sum(b * t, -1, keepdims=True) * t
    aa, bb, ab = np.sum(a * a, -1), np.sum(b * b, -1), np.sum(a * b, -1)
    mean = 0.5 * (aa + bb)
    spread = np.sqrt(np.maximum(0.0, 0.25 * (aa - bb) ** 2 + ab * ab))
    return k * np.sqrt(np.maximum(0.0, mean - spread)), rms


def _rms(p, e1, e2, moment):
    r = np.linalg.norm(p, axis=-1)
    ph = p / r[..., None]
    k = MU0 * moment / (4.0 * math.pi * (r * 1e-3) ** 3)
    a = _hx(ph, e1)
    b = _hx(ph, e2)
    return k * np.sqrt(0.5 * (np.sum(a * a, -1) + np.sum(b * b, -1)))


def spin_axes_for(robot_rel_mm: np.ndarray, field_axis: np.ndarray) -> np.ndarray:
    """Vectorised :func:`vistad.twin.magnet.spin_axis_for`: Omega ∝ H omega_h, rows (..., 3)."""
    ph = unit(robot_rel_mm)
    w = unit(field_axis)
    return unit(3.0 * np.sum(ph * w, -1, keepdims=True) * ph - w)
