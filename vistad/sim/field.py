"""The rotating magnet's field at the robot, sampled over one magnet revolution (PHYSICS.md 2.3).

A permanent magnet with moment ``M`` (A m^2) spins about the unit axis Omega (``spin_axis``),
its moment turning in the plane perpendicular to Omega: ``M(phi) = |M| (cos phi e1 + sin phi e2)``
with ``e2 = Omega x e1``, so a positive phase step is a right-handed turn about Omega. The
dipole field is linear in the moment, so at a point ``p`` (robot minus magnet centre, twin
frame, mm) ``B(phi) = cos phi a + sin phi b`` with ``a = B(p; |M| e1)``, ``b = B(p; |M| e2)``:
a planar ellipse. Per evaluation this module

1. samples ``phases`` magnet phases (8-16), ``B_k = cos phi_k a + sin phi_k b`` with ``a``, ``b``
   the dipole fields of :func:`vistad.twin.magnet.dipole_field_T` (written out in floats);
2. gets the field rotation axis (with its sense, for a POSITIVE motor spin about Omega) from
   ``sum_k B_k x B_{k+1}`` (= K sin(2 pi / K) a x b: the direction of a x b);
3. gets the weakest and strongest field of the ellipse (``B_min``/``B_max``, its semi-axes,
   exact from the Gram matrix of ``a`` and ``b`` rather than from the nearest sample, which
   would overestimate ``B_min`` by up to 10 % at 12 phases);
4. gets the revolution-mean force on a robot whose moment ``m_r`` follows the field
   (synchronous spin): ``F = m_r <grad |B|>``, the gradient by central differences of step
   ``grad_step_mm`` (the relative error at 90 mm is ~(h/r)^2, negligible).

Then :func:`relate_to_tangent` measures the result against the vessel tangent t: the mismatch
theta between the rotation axis and +/-t, the sense ``sign(omega_h . t)`` and the force split
into ``F . t`` and the wall-ward remainder.

Units: positions mm, fields tesla, forces newton, angles degrees. All vectors twin frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from vistad.twin.magnet import MU0

# 50 mm N52 cube, B_r = 1.44 T: M = B_r V / mu0 (PHYSICS 2.1).
MAGNET_MOMENT_AM2 = 143.0
# NdFeB-silicone helix, ~7.6 mm^3 at ~80 kA/m (PHYSICS 1.2, an estimate).
ROBOT_MOMENT_AM2 = 6e-4

# centre, +x +y +z, -x -y -z (times the gradient step)
_STENCIL_MM = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


@dataclass(frozen=True, slots=True)
class FieldSample:
    """The field the robot sees over one magnet revolution (twin frame).

    ``rotation_axis``: unit omega_h; the field turns positively about it while the motor turns
    positively about the spin axis. ``B_min_T``/``B_max_T``: the ellipse's semi-axes.
    ``force_N``: revolution-mean force on the robot (m_r <grad|B|>). ``distance_mm``: |p|.
    """

    rotation_axis: tuple[float, float, float]
    B_min_T: float
    B_max_T: float
    force_N: tuple[float, float, float]
    distance_mm: float


@dataclass(frozen=True, slots=True)
class FieldAtRobot:
    """A :class:`FieldSample` measured against the vessel tangent at the robot.

    ``theta_deg`` in [0, 90]: angle between omega_h and the tangent as lines. ``sense``: +1 when
    a positive motor spin turns the field positively about +t, -1 when about -t.
    ``F_parallel_N`` = F . t (positive pulls toward increasing s); ``F_perp_N`` >= 0 is the
    magnitude of the rest (presses the robot on the wall).
    """

    sample: FieldSample
    theta_deg: float
    sense: int
    F_parallel_N: float
    F_perp_N: float


def sample_field(
    robot_rel_mm: np.ndarray,
    spin_axis: np.ndarray,
    magnet_moment_Am2: float = MAGNET_MOMENT_AM2,
    robot_moment_Am2: float = ROBOT_MOMENT_AM2,
    phases: int = 12,
    grad_step_mm: float = 0.05,
) -> FieldSample:
    """Phase-sampled field of a magnet spinning about ``spin_axis``, at ``robot_rel_mm``.

    ``robot_rel_mm`` is the robot minus the magnet centre (mm, twin frame).

    Plain-float arithmetic: the world calls this whenever the robot or the magnet moved by the
    field tolerance (~50 times a second of arm motion), and the array version (7 stencil points
    x 2 moments through :func:`vistad.twin.magnet.dipole_field_T`, phase products, norms) cost
    ~110 us a call on arrays this small, this one ~40 us. The dipole formula is
    ``dipole_field_T``'s; tests/sim_world/test_sim_field.py checks both against each other.
    """
    if not 3 <= phases <= 64:
        raise ValueError(f"phases must be in 3..64, got {phases}")
    px, py, pz = (float(v) for v in np.asarray(robot_rel_mm, dtype=float).reshape(3))
    (e1x, e1y, e1z), (e2x, e2y, e2z) = _rotation_basis(spin_axis)
    M = float(magnet_moment_Am2)
    ax, ay, az = M * e1x, M * e1y, M * e1z      # the two basis moments (A m^2)
    bx, by, bz = M * e2x, M * e2y, M * e2z
    h = float(grad_step_mm)
    table = _phase_weights(phases)
    k_mu = MU0 / (4.0 * math.pi)
    norms: list[list[float]] = []   # |B(phi_k)| at each stencil point (T)
    gram = (0.0, 0.0, 0.0)
    cross = (0.0, 0.0, 0.0)
    for i, (dx, dy, dz) in enumerate(_STENCIL_MM):
        x, y, z = (px + h * dx) * 1e-3, (py + h * dy) * 1e-3, (pz + h * dz) * 1e-3
        r = math.sqrt(x * x + y * y + z * z)
        ux, uy, uz = x / r, y / r, z / r
        g = k_mu / (r * r * r)
        ma = 3.0 * (ax * ux + ay * uy + az * uz)
        mb = 3.0 * (bx * ux + by * uy + bz * uz)
        # B of each basis moment: mu0 / (4 pi r^3) (3 (m.u) u - m)
        Ax, Ay, Az = g * (ma * ux - ax), g * (ma * uy - ay), g * (ma * uz - az)
        Bx, By, Bz = g * (mb * ux - bx), g * (mb * uy - by), g * (mb * uz - bz)
        aa = Ax * Ax + Ay * Ay + Az * Az
        bb = Bx * Bx + By * By + Bz * Bz
        ab2 = 2.0 * (Ax * Bx + Ay * By + Az * Bz)
        # |cos a + sin b|^2 = aa cos^2 + (2 ab) cos sin + bb sin^2 (>= 0 but for rounding where
        # the ellipse is a line)
        norms.append([math.sqrt(max(0.0, aa * c2 + ab2 * cs + bb * s2)) for c2, cs, s2 in table])
        if i == 0:
            gram = (aa, bb, 0.5 * ab2)
            # omega_h: sum_k B_k x B_k+1 = K sin(2 pi / K) (a x b), a positive multiple of a x b
            cross = (Ay * Bz - Az * By, Az * Bx - Ax * Bz, Ax * By - Ay * Bx)
    wx, wy, wz = cross
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    # revolution-mean force m_r <grad |B|>, central differences (N)
    scale = float(robot_moment_Am2) / (2.0 * h * 1e-3) / len(table)
    fx, fy, fz = (scale * sum([p - m for p, m in zip(norms[1 + j], norms[4 + j])]) for j in range(3))
    aa, bb, ab_ = gram
    mean = 0.5 * (aa + bb)
    spread = math.sqrt(max(0.0, 0.25 * (aa - bb) ** 2 + ab_ * ab_))
    return FieldSample(
        rotation_axis=(wx / wn, wy / wn, wz / wn),
        B_min_T=math.sqrt(max(0.0, mean - spread)),
        B_max_T=math.sqrt(mean + spread),
        force_N=(fx, fy, fz),
        distance_mm=math.sqrt(px * px + py * py + pz * pz),
    )


def _rotation_basis(spin_axis: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Unit e1 perpendicular to Omega and e2 = Omega x e1 (any e1 will do: it only fixes where
    phase 0 is, and every quantity here is a whole-revolution one)."""
    ox, oy, oz = (float(v) for v in np.asarray(spin_axis, dtype=float).reshape(3))
    n = math.sqrt(ox * ox + oy * oy + oz * oz)
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a spin axis: {[ox, oy, oz]}")
    ox, oy, oz = ox / n, oy / n, oz / n
    # cross with the coordinate axis least aligned with Omega
    if abs(ox) <= abs(oy) and abs(ox) <= abs(oz):
        ux, uy, uz = 0.0, oz, -oy
    elif abs(oy) <= abs(oz):
        ux, uy, uz = -oz, 0.0, ox
    else:
        ux, uy, uz = oy, -ox, 0.0
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / un, uy / un, uz / un
    return (ux, uy, uz), (oy * uz - oz * uy, oz * ux - ox * uz, ox * uy - oy * ux)


@functools.lru_cache(maxsize=8)
def _phase_weights(phases: int) -> tuple[tuple[float, float, float], ...]:
    """(cos^2, cos sin, sin^2) of each magnet phase 2 pi k / phases."""
    out = []
    for k in range(phases):
        c, sn = math.cos(2.0 * math.pi / phases * k), math.sin(2.0 * math.pi / phases * k)
        out.append((c * c, c * sn, sn * sn))
    return tuple(out)


def relate_to_tangent(sample: FieldSample, tangent: tuple[float, float, float]) -> FieldAtRobot:
    """Mismatch, sense and force split of ``sample`` against the unit ``tangent``.

    Plain-float arithmetic on purpose: the world calls this every integration step.
    """
    tx, ty, tz = tangent
    wx, wy, wz = sample.rotation_axis
    c = wx * tx + wy * ty + wz * tz
    theta = math.degrees(math.acos(min(1.0, abs(c))))
    fx, fy, fz = sample.force_N
    fpar = fx * tx + fy * ty + fz * tz
    fperp2 = fx * fx + fy * fy + fz * fz - fpar * fpar
    return FieldAtRobot(
        sample=sample,
        theta_deg=theta,
        sense=1 if c >= 0.0 else -1,
        F_parallel_N=fpar,
        F_perp_N=math.sqrt(max(0.0, fperp2)),
    )


def field_at_robot(
    robot_mm: np.ndarray,
    tangent: np.ndarray,
    magnet_mm: np.ndarray,
    spin_axis: np.ndarray,
    magnet_moment_Am2: float = MAGNET_MOMENT_AM2,
    robot_moment_Am2: float = ROBOT_MOMENT_AM2,
    phases: int = 12,
) -> FieldAtRobot:
    """The field at the robot (``robot_mm``, unit ``tangent``) from a magnet at ``magnet_mm``
    spinning positively about ``spin_axis`` (all twin frame)."""
    rel = np.asarray(robot_mm, dtype=float) - np.asarray(magnet_mm, dtype=float)
    s = sample_field(rel, spin_axis, magnet_moment_Am2, robot_moment_Am2, phases)
    t = np.asarray(tangent, dtype=float)
    t = t / np.linalg.norm(t)
    return relate_to_tangent(s, (float(t[0]), float(t[1]), float(t[2])))
