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

:func:`fk` and :func:`ik_step` (the FRI output's planner runs one per knot, the simulated robot
one fk per cycle) compute the chain, the Jacobian and the errors in plain floats, exploiting
the 0 / +-pi/2 twists, and only the damped least squares in numpy (its SVD): on 3-vectors and
4x4s a numpy call costs more than its arithmetic (measured 2.5-3x less CPU per ik_step, issue
#18). :func:`fk_all`, :func:`jacobian` and :func:`ik` keep the numpy formulation, which the
float one matches to ~1e-13 mm (tests/kinematics/test_kin_ik_floats.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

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


def _dh_parts() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    C = np.zeros((N_JOINTS, 4, 4))
    S = np.zeros((N_JOINTS, 4, 4))
    K = np.zeros((N_JOINTS, 4, 4))
    C[:, 0, 0] = 1.0
    C[:, 1, 1] = _CA
    C[:, 1, 2] = -_SA
    S[:, 0, 1] = -_CA
    S[:, 0, 2] = _SA
    S[:, 1, 0] = 1.0
    K[:, 2, 1] = _SA
    K[:, 2, 2] = _CA
    K[:, 2, 3] = DH_D_MM
    K[:, 3, 3] = 1.0
    return C, S, K


_DH_C, _DH_S, _DH_K = _dh_parts()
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
    # A_i = Rz(q_i) Tz(d_i) Rx(alpha_i) = cos(q_i) * C_i + sin(q_i) * S_i + K_i.
    A = np.cos(a)[:, None, None] * _DH_C + np.sin(a)[:, None, None] * _DH_S + _DH_K
    frames = np.empty((N_JOINTS + 1, 4, 4))
    frames[0] = np.eye(4)
    for i in range(N_JOINTS):
        np.matmul(frames[i], A[i], out=frames[i + 1])
    return frames


def fk(q: Any) -> np.ndarray:
    """Flange (``lbr_link_ee``) pose in the base (``lbr_link_0``), 4x4, translation in mm.

    Computed by the plain-float chain (:func:`fk_f`; the same as ``fk_all(q)[-1]`` to ~1e-13 mm,
    at a third of its cost: the simulated robot calls it once per cycle)."""
    a = _as_q(q)
    xx, xy, xz, yx, yy, yz, zx, zy, zz, px, py, pz = _frames_f(a.tolist())[N_JOINTS]
    return np.array(((xx, yx, zx, px), (xy, yy, zy, py), (xz, yz, zz, pz), (0.0, 0.0, 0.0, 1.0)))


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


# -- inverse kinematics ---------------------------------------------------------------------------
#: How many millimetres of flange travel weigh as much as one radian of orientation error in the
#: least-squares problem (roughly the flange's distance from the wrist centre and beyond).
ROT_WEIGHT_MM = 200.0
#: Largest damping (weighted units, mm/rad) and the smallest singular value below which it rises.
DAMPING_MAX = 20.0
SINGULAR_THRESHOLD = 40.0
#: Joints nearer a limit than this are pushed back in the nullspace (rad).
LIMIT_MARGIN_RAD = math.radians(10.0)
# Per-iteration caps on the task error fed to the linearisation, so a far seed takes safe steps.
_MAX_STEP_MM = 100.0
_MAX_STEP_RAD = 0.5
# Weighted error (mm) below which the singularity damping fades out (quadratically).
_DAMPING_FADE_MM = 1.0


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`ik`.

    ``q``: the solution when ``ok``, otherwise a copy of the seed (the previous q is kept; never
    zeros). ``q_best``: the iterate nearest the target, also when not ok. ``pos_err_mm`` /
    ``rot_err_deg``: the residual of ``q_best``. ``reason``: "converged", "max_iter", "stalled"
    or "bad_target".
    """

    q: np.ndarray
    ok: bool
    pos_err_mm: float
    rot_err_deg: float
    iterations: int
    q_best: np.ndarray
    reason: str = "converged"


class IKStep(NamedTuple):
    """What :func:`ik_step` returns; unpacks as ``q_next, residual_mm, residual_deg, ok``."""

    q_next: np.ndarray
    residual_mm: float
    residual_deg: float
    ok: bool


def _log_so3(E: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of the 3x3 rotation ``E``."""
    w = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = 0.5 * math.sqrt(w @ w)  # sin(theta)
    c = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)  # cos(theta)
    theta = math.atan2(s, c)
    if theta < 1e-9:
        return 0.5 * w
    if theta < math.pi - 1e-3:
        return w * (theta / (2.0 * s))
    # Near a half turn the skew part vanishes; take the axis from the symmetric part instead.
    B = 0.5 * (E + E.T) - c * np.eye(3)  # = (1 - c) * axis axis^T
    i = int(np.argmax(np.diag(B)))
    axis = B[i] / math.sqrt(max(B[i, i], 1e-300))
    if axis @ w < 0.0:
        axis = -axis
    return axis * theta


def _pose_error(T_target: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error mm, rotation-vector error rad), both in the base frame, target minus T."""
    return T_target[:3, 3] - T[:3, 3], _log_so3(T_target[:3, :3] @ T[:3, :3].T)


def _dls(J: np.ndarray, e: np.ndarray, lam_max: float, dq0: np.ndarray | None) -> np.ndarray:
    """Damped least squares ``J^T (J J^T + lam^2 I)^-1 e`` plus ``dq0`` projected on the nullspace.

    The damping is zero away from singularities and rises smoothly to ``lam_max`` as the
    smallest singular value falls below :data:`SINGULAR_THRESHOLD` (Nakamura-Hanafusa style),
    scaled down by (error / 1 mm)^2 below 1 mm, so steps stay Gauss-Newton fast near a solution
    and a straight arm never divides by ~0: along a direction of singular value s the step is
    at most e/(2 lam), i.e. about 1 mm / (2 lam_max) = 0.025 rad at the defaults.
    """
    U, S, Vt = _svd(J)
    V6 = Vt[:6]
    smin = S[-1]
    lam2 = 0.0
    if smin < SINGULAR_THRESHOLD:
        lam2 = lam_max * lam_max * (1.0 - (smin / SINGULAR_THRESHOLD) ** 2)
        # Fade the damping out as the error vanishes (Levenberg-Marquardt style): near a
        # solution the step is small anyway, and undamped steps keep convergence quadratic.
        lam2 *= min(1.0, (e @ e) / (_DAMPING_FADE_MM * _DAMPING_FADE_MM))
    S2 = S * S
    dq = V6.T @ ((S / (S2 + lam2)) * (U.T @ e))
    if dq0 is not None:
        # I - J^+ J with the same damping: exact nullspace when lam = 0.
        dq += dq0 - V6.T @ ((S2 / (S2 + lam2)) * (V6 @ dq0))
    return dq


try:   # numpy's LAPACK gufunc behind np.linalg.svd (full_matrices=True)
    from numpy.linalg import _umath_linalg as _UMATH_LINALG

    _SVD_GUFUNC = _UMATH_LINALG.svd_f
except (ImportError, AttributeError):   # another numpy layout: the public call
    _SVD_GUFUNC = None


def _svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.linalg.svd(J)`` of a finite float64 matrix, the same arrays, through the gufunc that
    np.linalg.svd calls: its wrapper (type checks, errstate) was ~23 of its ~40 us on a 6 x 7 J,
    and the planner runs ~2 per FRI cycle (issue #18, tests/sweep/test_sweep_exact.py). LAPACK's
    rare non-convergence gives NaN here: then the public call raises its LinAlgError as before."""
    if _SVD_GUFUNC is not None:
        U, S, Vt = _SVD_GUFUNC(J, signature="d->ddd")
        if S[0] == S[0]:
            return U, S, Vt
    return np.linalg.svd(J)


def _limit_push(q: np.ndarray, margin: float) -> np.ndarray:
    """How far each joint has gone into the margin zone next to its limit, signed away from it."""
    return np.maximum(_LO + margin - q, 0.0) - np.maximum(q - (_HI - margin), 0.0)


def _box_step(
    J: np.ndarray, e: np.ndarray, q: np.ndarray, dq0: np.ndarray | None, lo: np.ndarray, hi: np.ndarray, lam: float
) -> np.ndarray:
    """One DLS step that keeps ``q + dq`` inside [lo, hi]: joints that would leave are pinned at
    the bound and the task is re-solved with the others (a small active-set loop)."""
    # the common case, no joint leaves its box: the loop's first pass without its bookkeeping
    # (np.clip of values inside the box returns them unchanged)
    dq = _dls(J, e, lam, dq0)
    qn = q + dq
    over = (qn < lo) | (qn > hi)
    if not over.any():
        return qn - q
    active = np.zeros(N_JOINTS, dtype=bool)
    fixed = np.zeros(N_JOINTS)
    fixed[over] = np.clip(qn[over], lo[over], hi[over]) - q[over]
    active |= over
    for _ in range(3):
        if active.any():
            free = ~active
            Ja = J * free
            ea = e - J[:, active] @ fixed[active]
            d0 = None if dq0 is None else dq0 * free
        else:
            Ja, ea, d0 = J, e, dq0
        dq = _dls(Ja, ea, lam, d0)
        dq[active] = fixed[active]
        qn = q + dq
        over = ((qn < lo) | (qn > hi)) & ~active
        if not over.any():
            break
        fixed[over] = np.clip(qn[over], lo[over], hi[over]) - q[over]
        active |= over
    return np.clip(q + dq, lo, hi) - q


def _weighted(J: np.ndarray, ep: np.ndarray, er: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = math.sqrt(ep @ ep)
    if n > _MAX_STEP_MM:
        ep = ep * (_MAX_STEP_MM / n)
    n = math.sqrt(er @ er)
    if n > _MAX_STEP_RAD:
        er = er * (_MAX_STEP_RAD / n)
    Jw = J.copy()
    Jw[3:] *= ROT_WEIGHT_MM
    return Jw, np.concatenate([ep, ROT_WEIGHT_MM * er])


def _target_matrix(T_target: Any) -> np.ndarray | None:
    """The target as a finite 4x4 array, or None when it is not one."""
    M = getattr(T_target, "matrix", T_target)
    try:
        M = np.asarray(M, dtype=float)
    except (TypeError, ValueError):
        return None
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        return None
    return M


def _finite_q(q: Any, what: str) -> np.ndarray:
    a = _as_q(q)
    if sum([x - x for x in a.tolist()]) != 0.0:   # x - x is NaN for NaN and +-inf (cheaper than np.isfinite here)
        raise ValueError(f"{what} is not finite: {a!r}")
    return a


def ik(
    T_target: Any,
    q_seed: Any,
    q_rest: Any = None,
    *,
    max_iter: int = 100,
    tol_mm: float = 1e-4,
    tol_rad: float = 1e-6,
    damping: float = DAMPING_MAX,
    nullspace_gain: float = 0.5,
    limit_gain: float = 0.5,
) -> IKResult:
    """Joint angles that put the flange at ``T_target`` (4x4 in mm, or a Pose), base frame.

    Damped least squares from ``q_seed`` with adaptive damping near singularities, joint limits
    enforced on every iterate (pinned joints, re-solved), a nullspace pull of
    ``nullspace_gain`` per iteration toward ``q_rest`` (when given) and a push away from joints
    within :data:`LIMIT_MARGIN_RAD` of a limit. These posture terms run until the nullspace
    motion settles near the solution (or for half of ``max_iter``), so the redundancy (the elbow
    angle) ends near ``q_rest``; then undamped steps polish the pose to ``tol_mm``/``tol_rad``.
    Unreachable or bad targets give ``ok=False`` and
    ``q`` = the seed; it never returns NaN or zeros.
    """
    q0 = _finite_q(q_seed, "q_seed")
    rest = None if q_rest is None else _finite_q(q_rest, "q_rest")
    T = _target_matrix(T_target)
    if T is None:
        return IKResult(q0.copy(), False, math.inf, math.inf, 0, q0.copy(), "bad_target")
    q = np.clip(q0, _LO, _HI)
    best = (math.inf, q.copy(), math.inf, math.inf)
    last_improved = 0
    reason = "max_iter"
    converged = False
    # Posture terms (rest pull, limit push) run until the nullspace motion settles near the
    # solution, or for half the budget; then undamped Gauss-Newton polishes to the tolerance.
    posture = True
    it = 0
    for it in range(max_iter + 1):
        frames = fk_all(q)
        ep, er = _pose_error(T, frames[-1])
        pe, re = math.sqrt(ep @ ep), math.sqrt(er @ er)
        cost = pe + ROT_WEIGHT_MM * re
        if cost < best[0] - 1e-12:
            best = (cost, q.copy(), pe, re)
            last_improved = it
        converged = pe <= tol_mm and re <= tol_rad
        if it == max_iter:
            break
        if posture and it >= max_iter // 2:
            posture = False
        if posture:
            last_improved = it  # stall counting starts when the posture phase ends
        dq0 = None
        if posture:
            push = _limit_push(q, LIMIT_MARGIN_RAD)
            if push.any():
                dq0 = limit_gain * push
            if rest is not None:
                dq0 = nullspace_gain * (rest - q) if dq0 is None else dq0 + nullspace_gain * (rest - q)
        if converged and dq0 is None:
            reason = "converged"
            break
        if dq0 is None and it - last_improved >= 10:
            reason = "stalled"
            break
        Jw, e = _weighted(_jacobian_from_frames(frames), ep, er)
        dq = _box_step(Jw, e, q, dq0, _LO, _HI, damping)
        if posture and pe <= 100.0 * tol_mm and re <= 100.0 * tol_rad and math.sqrt(dq @ dq) < 1e-3:
            posture = False
        q = q + dq
    if converged:
        return IKResult(q.copy(), True, pe, math.degrees(re), it, q.copy(), "converged")
    _, qb, pe_b, re_b = best
    return IKResult(q0.copy(), False, pe_b, math.degrees(re_b), it, qb, reason)


def _perp(a: np.ndarray) -> np.ndarray:
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    v = np.cross(a, ref)
    return v / np.linalg.norm(v)


def ik_step(
    T_target: Any,
    q_current: Any,
    q_rest: Any,
    dt_s: float,
    vmax_scale: float = 0.8,
    *,
    iterations: int = 3,
    tol_mm: float = 1e-3,
    tol_deg: float = 1e-3,
    track_tol_mm: float = 1.0,
    track_tol_deg: float = 1.0,
    damping: float = DAMPING_MAX,
    nullspace_gain_per_s: float = 0.5,
    limit_gain_per_s: float = 2.0,
    keep_on_fail: bool = True,
    free_axis: Any = None,
    tool_point_mm: Any = None,
) -> IKStep:
    """One FRI cycle's joint command toward the flange pose ``T_target`` (4x4 mm or Pose, base).

    ``free_axis`` (a unit vector in the FLANGE frame, e.g. (0, 0, 1)) makes rotation about that
    axis free: a 5-D task (position + the direction of that axis). The spinning magnet is
    axisymmetric about its spin axis, so its twist is irrelevant; leaving it to the redundancy
    keeps the wrist away from its limits on paths where the axis turns a lot.

    ``tool_point_mm`` (a point in the FLANGE frame, e.g. the magnet centre ``T_flange_magnet``'s
    translation) is the point whose position is tracked (default: the flange origin); the
    free rotation then turns about the free axis THROUGH that point. With a magnet mounted off
    the flange's axis (e.g. across the flange, 80 mm out) a twist about an axis through the
    flange origin swings the magnet off its target (measured: 3-5 mm on small moves, 40 mm on a
    far pose), so a free axis needs the tool point of the thing that is symmetric about it.
    The residual (``residual_mm``) is then the tool point's position error.

    Warm-started at ``q_current`` (the last command), it runs up to ``iterations`` DLS steps
    (stopping at ``tol_mm``/``tol_deg``) inside the box ``|q_next - q_current| <=
    JOINT_VMAX_RAD_S * dt_s * vmax_scale`` intersected with the joint limits; a joint already
    outside a limit is moved back toward it at most one step. The nullspace pulls toward
    ``q_rest`` (None: no pull) at ``nullspace_gain_per_s`` and pushes joints out of the
    limit margin at ``limit_gain_per_s``.

    Returns ``IKStep(q_next, residual_mm, residual_deg, ok)``: the residual is the pose error
    at the returned q; ``ok`` is True when the step reaches the target within ``track_tol_mm``
    and ``track_tol_deg`` (feed it targets that move a little per cycle, e.g. from
    :class:`vistad.io.motion.PoseInterpolator`). When not ok (target unreachable, blocked by a
    limit, too far for one cycle, or not a finite 4x4) and ``keep_on_fail``, ``q_next`` is
    ``q_current`` unchanged; with ``keep_on_fail=False`` it is the limited best-effort step.
    Never NaN, never zeros. ``q_current`` itself must be finite (ValueError otherwise).
    """
    q0 = _finite_q(q_current, "q_current")
    rest = None if q_rest is None else _finite_q(q_rest, "q_rest")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    T = _target_matrix(T_target)
    if T is None:
        return IKStep(q0.copy(), math.inf, math.inf, False)
    dt = float(dt_s) if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
    # Plain floats from here on but for the damped least squares itself (numpy's SVD): a numpy
    # call on a 3-vector costs more than its arithmetic (bench/ik.py; issue #18). The values
    # are those of the numpy formulation to rounding (~1e-13 mm; tests/kinematics/test_kin_ik_floats.py).
    scale = dt * max(float(vmax_scale), 0.0)
    q0f = q0.tolist()
    lo_l, hi_l = [], []
    for j in range(N_JOINTS):
        x, vs, lo_j, hi_j = q0f[j], _VMAX_F[j] * scale, _LO_F[j], _HI_F[j]
        if x > hi_j:       # a joint already past a limit (measurement noise): one step back toward it
            lo_j = hi_j = max(x - vs, hi_j)
        elif x < lo_j:
            lo_j = hi_j = min(x + vs, lo_j)
        else:
            lo_j, hi_j = max(lo_j, x - vs), min(hi_j, x + vs)
        lo_l.append(lo_j)
        hi_l.append(hi_j)
    lo, hi = np.array(lo_l), np.array(hi_l)
    tol_rad = math.radians(tol_deg)
    Tl = T.tolist()
    TR = (Tl[0][0], Tl[0][1], Tl[0][2], Tl[1][0], Tl[1][1], Tl[1][2], Tl[2][0], Tl[2][1], Tl[2][2])
    Tp = (Tl[0][3], Tl[1][3], Tl[2][3])
    axis_f = a_tgt = None
    if free_axis is not None:
        ax, ay, az = _three(free_axis)
        n = math.sqrt(ax * ax + ay * ay + az * az)
        axis_f = (ax / n, ay / n, az / n)
        a_tgt = _rot(TR, axis_f)
    tool = None
    if tool_point_mm is not None:
        tool = _three(tool_point_mm)
        if not (math.isfinite(tool[0]) and math.isfinite(tool[1]) and math.isfinite(tool[2])):
            raise ValueError(f"tool_point_mm is not finite: {tool_point_mm!r}")
        if not (tool[0] or tool[1] or tool[2]):
            tool = None
    if tool is None:
        p_target = Tp
    else:
        r = _rot(TR, tool)
        p_target = (r[0] + Tp[0], r[1] + Tp[1], r[2] + Tp[2])

    def errors(F: tuple) -> tuple[tuple, tuple]:
        """(tool point position error mm, rotation error rad), base frame, for the frame F."""
        if tool is None:
            ep_ = (p_target[0] - F[9], p_target[1] - F[10], p_target[2] - F[11])
        else:   # the tool point's position error; the rotation error is the same for every point
            r_ = _apply(F, tool)
            ep_ = (p_target[0] - r_[0], p_target[1] - r_[1], p_target[2] - r_[2])
        if axis_f is None:
            return ep_, _log_so3_f(TR, F)
        # the direction error only: (current axis) x (target axis), in base
        a_cur = _cols(F, axis_f)
        cx = a_cur[1] * a_tgt[2] - a_cur[2] * a_tgt[1]
        cy = a_cur[2] * a_tgt[0] - a_cur[0] * a_tgt[2]
        cz = a_cur[0] * a_tgt[1] - a_cur[1] * a_tgt[0]
        n = math.sqrt(cx * cx + cy * cy + cz * cz)
        ang = math.atan2(n, a_cur[0] * a_tgt[0] + a_cur[1] * a_tgt[1] + a_cur[2] * a_tgt[2])
        if n > 1e-12:
            f = ang / n
            return ep_, (cx * f, cy * f, cz * f)
        if ang < 1.0:
            return ep_, (0.0, 0.0, 0.0)
        return ep_, tuple((_perp(np.array(a_cur)) * ang).tolist())

    q = np.clip(q0, lo, hi)
    for k in range(iterations):
        frames = _frames_f(q.tolist())
        F = frames[N_JOINTS]
        ep, er = errors(F)
        pe = math.sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2])
        re = math.sqrt(er[0] * er[0] + er[1] * er[1] + er[2] * er[2])
        if pe <= tol_mm and re <= tol_rad:
            break
        dq0 = None
        if k == 0:
            # The posture terms once per cycle, so their rate does not depend on `iterations`.
            ql = q.tolist()
            g = limit_gain_per_s * dt
            d0 = [g * (max(lo_m - x, 0.0) - max(x - hi_m, 0.0)) for x, lo_m, hi_m in zip(ql, _LO_M, _HI_M)]
            if rest is not None:
                c = min(1.0, nullspace_gain_per_s * dt)
                d0 = [d + c * (r_ - x) for d, r_, x in zip(d0, rest.tolist(), ql)]
            dq0 = np.array(d0)
        Jr = _jacobian_rows(frames)
        wx, wy, wz = Jr[3], Jr[4], Jr[5]
        if tool is not None:
            # the tool point's linear velocity: v_p = v_flange + w x r, r = flange -> point (base)
            r = _cols(F, tool)
            Jr[0] = [a + (b * r[2] - c * r[1]) for a, b, c in zip(Jr[0], wy, wz)]
            Jr[1] = [a + (b * r[0] - c * r[2]) for a, b, c in zip(Jr[1], wz, wx)]
            Jr[2] = [a + (b * r[1] - c * r[0]) for a, b, c in zip(Jr[2], wx, wy)]
        if axis_f is not None:
            # rotation about the free axis costs nothing: w -= a (a . w), column by column
            a0, a1, a2 = _cols(F, axis_f)
            d = [a0 * x + a1 * y + a2 * z for x, y, z in zip(wx, wy, wz)]
            wx = [x - a0 * e for x, e in zip(wx, d)]
            wy = [y - a1 * e for y, e in zip(wy, d)]
            wz = [z - a2 * e for z, e in zip(wz, d)]
        # as _weighted: cap the task error fed to the linearisation, weigh the rotation rows
        n = math.sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2])
        if n > _MAX_STEP_MM:
            f = _MAX_STEP_MM / n
            ep = (ep[0] * f, ep[1] * f, ep[2] * f)
        n = math.sqrt(er[0] * er[0] + er[1] * er[1] + er[2] * er[2])
        if n > _MAX_STEP_RAD:
            f = _MAX_STEP_RAD / n
            er = (er[0] * f, er[1] * f, er[2] * f)
        W = ROT_WEIGHT_MM
        Jw = np.array((Jr[0], Jr[1], Jr[2], [x * W for x in wx], [x * W for x in wy], [x * W for x in wz]))
        e = np.array((ep[0], ep[1], ep[2], W * er[0], W * er[1], W * er[2]))
        q = q + _box_step(Jw, e, q, dq0, lo, hi, damping)
    else:
        ep, er = errors(_frames_f(q.tolist())[N_JOINTS])
        pe = math.sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2])
        re = math.sqrt(er[0] * er[0] + er[1] * er[1] + er[2] * er[2])
    ok = pe <= track_tol_mm and math.degrees(re) <= track_tol_deg
    if not ok and keep_on_fail:
        ep, er = errors(_frames_f(q0f)[N_JOINTS])
        return IKStep(q0.copy(), math.sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2]),
                      math.degrees(math.sqrt(er[0] * er[0] + er[1] * er[1] + er[2] * er[2])), False)
    return IKStep(q, pe, math.degrees(re), ok)


# -- the plain-float chain of ik_step ---------------------------------------------------------------
# A frame is 12 floats: the columns x, y, z of its rotation (3 components each, in base), then its
# origin (mm). The DH twists are 0 or +-pi/2, so a joint's update is a few products.
_D_F = tuple(DH_D_MM.tolist())
_SA_F = tuple(_SA.tolist())
_CA_F = tuple(_CA.tolist())
_LO_F = tuple(_LO.tolist())
_HI_F = tuple(_HI.tolist())
_LO_M = tuple((_LO + LIMIT_MARGIN_RAD).tolist())
_HI_M = tuple((_HI - LIMIT_MARGIN_RAD).tolist())
_VMAX_F = tuple(JOINT_VMAX_RAD_S.tolist())
assert all(c == 0.0 and abs(s) == 1.0 for c, s in zip(_CA_F[:6], _SA_F[:6])) and _CA_F[6] == 1.0 and _SA_F[6] == 0.0
_BASE_F = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def _frames_f(q: list) -> list[tuple]:
    """:func:`fk_all` in plain floats (the same to ~1e-13 mm): the DH frames 0..7 as 12-tuples."""
    xx, xy, xz, yx, yy, yz, zx, zy, zz, px, py, pz = _BASE_F
    out = [_BASE_F]
    for i in range(N_JOINTS):
        qi = q[i]
        c, s, d = math.cos(qi), math.sin(qi), _D_F[i]
        if d:
            px, py, pz = px + zx * d, py + zy * d, pz + zz * d
        nxx, nxy, nxz = c * xx + s * yx, c * xy + s * yy, c * xz + s * yz
        if i < N_JOINTS - 1:   # twist +-pi/2: y' = sa z, z' = sa (s x - c y)
            sa = _SA_F[i]
            yx, yy, yz, zx, zy, zz = (sa * zx, sa * zy, sa * zz,
                                      sa * (s * xx - c * yx), sa * (s * xy - c * yy), sa * (s * xz - c * yz))
        else:                  # no twist: z unchanged
            yx, yy, yz = c * yx - s * xx, c * yy - s * xy, c * yz - s * xz
        xx, xy, xz = nxx, nxy, nxz
        out.append((xx, xy, xz, yx, yy, yz, zx, zy, zz, px, py, pz))
    return out


def _three(v: Any) -> tuple[float, float, float]:
    """Three plain floats from a 3-vector (a tuple or an array; anything else as numpy reads it)."""
    if type(v) is tuple and len(v) == 3:
        return (float(v[0]), float(v[1]), float(v[2]))
    a = np.asarray(v, dtype=float).reshape(3).tolist()
    return (a[0], a[1], a[2])


def fk_f(q: Any) -> tuple:
    """The flange pose in the base as 12 plain floats (rotation columns x, y, z, then the origin in
    mm): :func:`fk` without numpy, for callers that only need a point and an axis (telemetry)."""
    return _frames_f(list(q))[N_JOINTS]


def _cols(F: tuple, v: tuple) -> tuple[float, float, float]:
    """R v for the frame F (its rotation applied to v)."""
    return (F[0] * v[0] + F[3] * v[1] + F[6] * v[2],
            F[1] * v[0] + F[4] * v[1] + F[7] * v[2],
            F[2] * v[0] + F[5] * v[1] + F[8] * v[2])


def _apply(F: tuple, v: tuple) -> tuple[float, float, float]:
    """R v + p for the frame F."""
    r = _cols(F, v)
    return (r[0] + F[9], r[1] + F[10], r[2] + F[11])


def _rot(R: tuple, v: tuple) -> tuple[float, float, float]:
    """R v for a row-major 3x3 R (9 floats)."""
    return (R[0] * v[0] + R[1] * v[1] + R[2] * v[2],
            R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
            R[6] * v[0] + R[7] * v[1] + R[8] * v[2])


def _jacobian_rows(frames: list[tuple]) -> list[list[float]]:
    """:func:`_jacobian_from_frames` as six lists of 7 floats (rows v_x, v_y, v_z, w_x, w_y, w_z)."""
    F = frames[N_JOINTS]
    fx, fy, fz = F[9], F[10], F[11]
    r0: list[float] = []
    r1: list[float] = []
    r2: list[float] = []
    r3: list[float] = []
    r4: list[float] = []
    r5: list[float] = []
    for i in range(N_JOINTS):
        G = frames[i]
        zx, zy, zz = G[6], G[7], G[8]
        rx, ry, rz = fx - G[9], fy - G[10], fz - G[11]
        r0.append(zy * rz - zz * ry)
        r1.append(zz * rx - zx * rz)
        r2.append(zx * ry - zy * rx)
        r3.append(zx)
        r4.append(zy)
        r5.append(zz)
    return [r0, r1, r2, r3, r4, r5]


def _log_so3_f(TR: tuple, F: tuple) -> tuple[float, float, float]:
    """:func:`_log_so3` of ``T_R @ R_F^T`` (the target rotation row-major, the current frame F), rad."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2 = TR
    # E[i][j] = row i of T_R . row j of R_F; row j of R_F is (F[j], F[3 + j], F[6 + j])
    e00, e01, e02 = a0 * F[0] + a1 * F[3] + a2 * F[6], a0 * F[1] + a1 * F[4] + a2 * F[7], a0 * F[2] + a1 * F[5] + a2 * F[8]
    e10, e11, e12 = b0 * F[0] + b1 * F[3] + b2 * F[6], b0 * F[1] + b1 * F[4] + b2 * F[7], b0 * F[2] + b1 * F[5] + b2 * F[8]
    e20, e21, e22 = c0 * F[0] + c1 * F[3] + c2 * F[6], c0 * F[1] + c1 * F[4] + c2 * F[7], c0 * F[2] + c1 * F[5] + c2 * F[8]
    wx, wy, wz = e21 - e12, e02 - e20, e10 - e01
    s = 0.5 * math.sqrt(wx * wx + wy * wy + wz * wz)
    c = 0.5 * (e00 + e11 + e22 - 1.0)
    theta = math.atan2(s, c)
    if theta < 1e-9:
        return (0.5 * wx, 0.5 * wy, 0.5 * wz)
    if theta < math.pi - 1e-3:
        f = theta / (2.0 * s)
        return (wx * f, wy * f, wz * f)
    r = _log_so3(np.array([[e00, e01, e02], [e10, e11, e12], [e20, e21, e22]]))   # near a half turn
    return (float(r[0]), float(r[1]), float(r[2]))
