"""KUKA LBR Med 7 R800 kinematics: forward kinematics, geometric Jacobian, damped-least-squares IK.

Frames: ``base`` = ``lbr_link_0`` (the robot's mounting flange, z up), ``flange`` =
``lbr_link_ee`` (the media flange, 35 mm beyond ``lbr_link_7``). Positions are millimetres,
angles radians; joint vectors are (A1..A7).

The model is the equivalent standard Denavit-Hartenberg chain of the lbr_description URDF
(FRI.md section 8): all a = 0, theta offset 0,

    d     = [340, 0, 400, 0, 400, 0, 126] mm
    alpha = [-pi/2, +pi/2, +pi/2, -pi/2, -pi/2, +pi/2, 0]

Joint i (1-based) turns about the z axis of DH frame i-1. The URDF chain itself is kept in
:data:`URDF_JOINTS` and :func:`fk_urdf` so tests can prove the two agree.

Every function here is a few small numpy operations on 4x4 / 6x7 arrays (tens of microseconds),
so the FRI output can call :func:`ik_step` once per 1-10 ms cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

N_JOINTS = 7

# -- model -----------------------------------------------------------------------------------------
#: DH link offsets d (mm) and twists alpha (rad), base = lbr_link_0, tip = lbr_link_ee.
DH_D_MM = np.array([340.0, 0.0, 400.0, 0.0, 400.0, 0.0, 126.0])
DH_ALPHA_RAD = np.array([-math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, math.pi / 2, 0.0])
# The twists are multiples of pi/2, so their cosines and sines are exactly 0 or +-1; using the
# exact values keeps the frames orthonormal to machine precision.
_CA = np.round(np.cos(DH_ALPHA_RAD))
_SA = np.round(np.sin(DH_ALPHA_RAD))

#: URDF joints (lbr_description med7_description.xacro @218d723): parent->child origin xyz (mm,
#: rpy 0 on every joint) and the joint axis in the child frame; then the fixed link_7 -> link_ee.
URDF_JOINTS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 147.5), (0.0, 0.0, 1.0)),
    ((0.0, -10.5, 192.5), (0.0, 1.0, 0.0)),
    ((0.0, 10.5, 207.5), (0.0, 0.0, 1.0)),
    ((0.0, 10.5, 192.5), (0.0, -1.0, 0.0)),
    ((0.0, -10.5, 207.5), (0.0, 0.0, 1.0)),
    ((0.0, -70.7, 192.5), (0.0, 1.0, 0.0)),
    ((0.0, 70.7, 91.0), (0.0, 0.0, 1.0)),
)
URDF_EE_MM = (0.0, 0.0, 35.0)

#: Mechanical joint ranges (deg): +-170, +-120, +-170, +-120, +-170, +-120, +-175 (FRI.md section 8).
JOINT_RANGE_DEG = np.array([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
#: Joint limits used for commands, (7, 2) [lower, upper] rad: the ranges 1 deg stricter, as the
#: current lbr_description joint_limits.yaml has them, so a command never meets the hard stop and
#: the client-side CommandGuard never trips on a commanded value.
JOINT_LIMITS_RAD = np.radians(np.stack([-(JOINT_RANGE_DEG - 1.0), JOINT_RANGE_DEG - 1.0], axis=1))
#: Joint speed limits A1..A7 (98, 98, 100, 130, 140, 180, 180 deg/s), rad/s.
JOINT_VMAX_RAD_S = np.radians(np.array([98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0]))
for _a in (JOINT_LIMITS_RAD, JOINT_VMAX_RAD_S, DH_D_MM, DH_ALPHA_RAD):
    _a.setflags(write=False)

_LO = JOINT_LIMITS_RAD[:, 0]
_HI = JOINT_LIMITS_RAD[:, 1]


def _as_q(q: Any) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape != (N_JOINTS,):
        raise ValueError(f"joint vector must have shape (7,), got {a.shape}")
    return a


def within_limits(q: Any, margin_rad: float = 0.0) -> bool:
    """True when every joint lies inside :data:`JOINT_LIMITS_RAD` shrunk by ``margin_rad``."""
    a = _as_q(q)
    return bool(np.all(np.isfinite(a)) and np.all(a >= _LO + margin_rad) and np.all(a <= _HI - margin_rad))


# -- forward kinematics ---------------------------------------------------------------------------
def fk_all(q: Any) -> np.ndarray:
    """DH frames 0..7 in the base frame, shape (8, 4, 4), millimetres.

    ``frames[0]`` is the base (identity), ``frames[i]`` the frame after joint i, ``frames[7]``
    the flange (``lbr_link_ee``). Joint i turns about ``frames[i-1][:3, 2]`` through the point
    ``frames[i-1][:3, 3]``. The intermediate DH frames are not the URDF link frames (those are
    :func:`fk_urdf` with ``all_links=True``); their origins lie on the joint axes.
    """
    a = _as_q(q)
    c = np.cos(a)
    s = np.sin(a)
    A = np.zeros((N_JOINTS, 4, 4))
    A[:, 0, 0] = c
    A[:, 0, 1] = -s * _CA
    A[:, 0, 2] = s * _SA
    A[:, 1, 0] = s
    A[:, 1, 1] = c * _CA
    A[:, 1, 2] = -c * _SA
    A[:, 2, 1] = _SA
    A[:, 2, 2] = _CA
    A[:, 2, 3] = DH_D_MM
    A[:, 3, 3] = 1.0
    frames = np.empty((N_JOINTS + 1, 4, 4))
    frames[0] = np.eye(4)
    for i in range(N_JOINTS):
        np.matmul(frames[i], A[i], out=frames[i + 1])
    return frames


def fk(q: Any) -> np.ndarray:
    """Flange (``lbr_link_ee``) pose in the base (``lbr_link_0``), 4x4, translation in mm."""
    return fk_all(q)[-1]


def _jacobian_from_frames(frames: np.ndarray) -> np.ndarray:
    z = frames[:N_JOINTS, :3, 2]  # (7, 3) joint axes
    r = frames[N_JOINTS, :3, 3] - frames[:N_JOINTS, :3, 3]  # (7, 3) axis point -> flange
    J = np.empty((6, N_JOINTS))
    # z x r written out: np.cross costs more than the arithmetic on arrays this small.
    J[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
    J[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
    J[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
    J[3:] = z.T
    return J


def jacobian(q: Any) -> np.ndarray:
    """Geometric Jacobian of the flange in the base frame, (6, 7).

    Rows 0-2: linear velocity of the flange origin (mm/s per rad/s); rows 3-5: angular
    velocity (rad/s per rad/s), both expressed in the base frame.
    """
    return _jacobian_from_frames(fk_all(q))


def _axis_rotation(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=float)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def fk_urdf(q: Any, all_links: bool = False) -> np.ndarray:
    """Forward kinematics straight from the URDF joint origins (reference implementation).

    Returns the flange pose (4x4, mm) or, with ``all_links``, the frames of ``lbr_link_0`` ..
    ``lbr_link_7`` and ``lbr_link_ee`` (9, 4, 4) for visualisation. Slower than :func:`fk`.
    """
    a = _as_q(q)
    T = np.eye(4)
    out = [T.copy()]
    for (xyz, axis), qi in zip(URDF_JOINTS, a):
        step = np.eye(4)
        step[:3, :3] = _axis_rotation(axis, float(qi))
        step[:3, 3] = xyz
        T = T @ step
        out.append(T)
    ee = np.eye(4)
    ee[:3, 3] = URDF_EE_MM
    T = T @ ee
    out.append(T)
    return np.stack(out) if all_links else T
