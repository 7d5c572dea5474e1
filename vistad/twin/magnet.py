"""Rotating-dipole relations (PHYSICS.md section 2; Mahoney & Abbott, IEEE TRO 2014).

A permanent magnet with moment M (A m^2) spinning about the unit axis Omega (M perpendicular to
Omega) makes, at a point p relative to the magnet centre (twin frame, mm), a field that rotates
about a fixed axis::

    omega_h  ∝  (1.5 p̂p̂ᵀ - I) Omega        (sense included: axial = same, radial = opposite)
    Omega    ∝  (3 p̂p̂ᵀ - I) omega_h        (the exact inverse: H (1.5P - I) = I)

so spinning the motor *positively* about ``spin_axis_for(p, t)`` turns the field at p positively
about t. These functions are shared by the twin (actuator milestones), the actuation strategies
(shifted magnet poses) and the simulated bench (which evaluates the real field).
"""

from __future__ import annotations

import math

import numpy as np

MU0 = 4e-7 * math.pi


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a direction: {v.tolist()}")
    return v / n


def spin_axis_for(robot_rel_mm: np.ndarray, field_axis: np.ndarray) -> np.ndarray:
    """Unit motor axis Omega that makes the field at ``robot_rel_mm`` (robot minus magnet centre)
    rotate positively about ``field_axis``."""
    p = _unit(robot_rel_mm)
    w = _unit(field_axis)
    H = 3.0 * np.outer(p, p) - np.eye(3)
    return _unit(H @ w)


def field_rotation_axis(robot_rel_mm: np.ndarray, spin_axis: np.ndarray) -> np.ndarray:
    """Unit axis (with sense) about which the field at ``robot_rel_mm`` turns when the magnet
    spins positively about ``spin_axis``."""
    p = _unit(robot_rel_mm)
    W = 1.5 * np.outer(p, p) - np.eye(3)
    return _unit(W @ _unit(spin_axis))


def mismatch_deg(axis_a: np.ndarray, axis_b: np.ndarray) -> float:
    """Angle between two axes as lines (0..90 deg): the held-axis vs tangent mismatch."""
    c = abs(float(np.dot(_unit(axis_a), _unit(axis_b))))
    return math.degrees(math.acos(min(1.0, c)))


def dipole_field_T(robot_rel_mm: np.ndarray, moment_Am2: np.ndarray) -> np.ndarray:
    """B (tesla) of a point dipole with moment M at ``robot_rel_mm`` (mm) from it.

    Vectorized over leading dimensions of both arguments.
    """
    p = np.asarray(robot_rel_mm, dtype=float) * 1e-3
    m = np.asarray(moment_Am2, dtype=float)
    r = np.linalg.norm(p, axis=-1, keepdims=True)
    ph = p / r
    mdotp = np.sum(m * ph, axis=-1, keepdims=True)
    return MU0 / (4 * math.pi * r**3) * (3 * mdotp * ph - m)


def perpendicular(axis: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to ``axis`` (deterministic choice)."""
    a = _unit(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(np.cross(a, ref))
