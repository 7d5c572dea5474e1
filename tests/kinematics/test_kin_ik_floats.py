"""The plain-float ik_step against the numpy formulation it replaced (issue #18): the same joints
to rounding (the chain's products are summed in another order than numpy's 4x4 matmul, so not
bit for bit), the same ok / not ok, on tracking runs with and without a free axis and a tool
point, from inside and from past the joint limits."""

import math
from typing import Any

import numpy as np
import pytest

from vistad.io.kinematics import (
    _LO, _HI, JOINT_VMAX_RAD_S, LIMIT_MARGIN_RAD, DAMPING_MAX, IKStep, _box_step, _finite_q, _jacobian_from_frames,
    _limit_push, _log_so3, _perp, _pose_error, _target_matrix, _weighted, fk, fk_all, fk_f, ik_step,
)
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose

def _rz(a: float) -> np.ndarray:
    M = np.eye(4)
    M[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return M


Q0 = np.radians([5.0, 40.0, 3.0, -80.0, 2.0, 60.0, 1.0])


def ik_step_numpy(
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
    """ik_step as it was in numpy (commit 1c1d044), the reference for the float one."""
    q0 = _finite_q(q_current, "q_current")
    rest = None if q_rest is None else _finite_q(q_rest, "q_rest")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    T = _target_matrix(T_target)
    if T is None:
        return IKStep(q0.copy(), math.inf, math.inf, False)
    dt = float(dt_s) if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
    vstep = JOINT_VMAX_RAD_S * (dt * max(float(vmax_scale), 0.0))
    lo = np.maximum(_LO, q0 - vstep)
    hi = np.minimum(_HI, q0 + vstep)
    # A joint already past a limit (measurement noise): one velocity step back toward it.
    past_hi, past_lo = q0 > _HI, q0 < _LO
    lo[past_hi] = hi[past_hi] = np.maximum(q0 - vstep, _HI)[past_hi]
    lo[past_lo] = hi[past_lo] = np.minimum(q0 + vstep, _LO)[past_lo]
    tol_rad = math.radians(tol_deg)
    axis_f = None
    if free_axis is not None:
        axis_f = np.asarray(free_axis, dtype=float).reshape(3)
        axis_f = axis_f / np.linalg.norm(axis_f)
    tool = None
    if tool_point_mm is not None:
        tool = np.asarray(tool_point_mm, dtype=float).reshape(3)
        if not np.all(np.isfinite(tool)):
            raise ValueError(f"tool_point_mm is not finite: {tool!r}")
        if not tool.any():
            tool = None
    p_target = None if tool is None else T[:3, :3] @ tool + T[:3, 3]

    def errors(T_cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if tool is None:
            ep_, er_ = _pose_error(T, T_cur)
        else:   # the tool point's position error; the rotation error is the same for every point
            ep_ = p_target - (T_cur[:3, :3] @ tool + T_cur[:3, 3])
            er_ = _log_so3(T[:3, :3] @ T_cur[:3, :3].T)
        if axis_f is not None:
            # the direction error only: (current axis) x (target axis), in base
            a_cur = T_cur[:3, :3] @ axis_f
            a_tgt = T[:3, :3] @ axis_f
            c = np.cross(a_cur, a_tgt)
            n = float(np.linalg.norm(c))
            ang = math.atan2(n, float(a_cur @ a_tgt))
            er_ = c * (ang / n) if n > 1e-12 else (np.zeros(3) if ang < 1.0 else _perp(a_cur) * ang)
        return ep_, er_

    q = np.clip(q0, lo, hi)
    for k in range(iterations):
        frames = fk_all(q)
        ep, er = errors(frames[-1])
        pe, re = math.sqrt(ep @ ep), math.sqrt(er @ er)
        if pe <= tol_mm and re <= tol_rad:
            break
        dq0 = None
        if k == 0:
            # The posture terms once per cycle, so their rate does not depend on `iterations`.
            dq0 = (limit_gain_per_s * dt) * _limit_push(q, LIMIT_MARGIN_RAD)
            if rest is not None:
                dq0 = dq0 + min(1.0, nullspace_gain_per_s * dt) * (rest - q)
        J = _jacobian_from_frames(frames)
        if tool is not None:
            # the tool point's linear velocity: v_p = v_flange + w x r, r = flange -> point (base)
            r = frames[-1][:3, :3] @ tool
            Jw_ = J[3:]
            J[0] += Jw_[1] * r[2] - Jw_[2] * r[1]
            J[1] += Jw_[2] * r[0] - Jw_[0] * r[2]
            J[2] += Jw_[0] * r[1] - Jw_[1] * r[0]
        if axis_f is not None:
            a_cur = frames[-1][:3, :3] @ axis_f
            J = J.copy()
            J[3:] = J[3:] - np.outer(a_cur, a_cur @ J[3:])  # rotation about the free axis costs nothing
        Jw, e = _weighted(J, ep, er)
        q = q + _box_step(Jw, e, q, dq0, lo, hi, damping)
    else:
        ep, er = errors(fk(q))
        pe, re = math.sqrt(ep @ ep), math.sqrt(er @ er)
    ok = pe <= track_tol_mm and math.degrees(re) <= track_tol_deg
    if not ok and keep_on_fail:
        ep, er = errors(fk(q0))
        return IKStep(q0.copy(), math.sqrt(ep @ ep), math.degrees(math.sqrt(er @ er)), False)
    return IKStep(q, pe, math.degrees(re), ok)


@pytest.mark.parametrize("free_axis, tool", [(None, None), ((0.0, 0.0, 1.0), None), (None, (0.0, 0.0, 80.0)),
                                             ((0.0, 0.0, 1.0), (0.0, 0.0, 80.0)), ((0.0, 1.0, 0.0), (0.0, 60.0, 40.0))])
def test_float_ik_step_matches_the_numpy_one(free_axis, tool):
    rng = np.random.default_rng(7)
    q_new = q_old = Q0.copy()
    ip = PoseInterpolator()
    ip.reset(Pose.from_matrix(fk(Q0)))
    n = oks = 0
    worst = 0.0
    for k in range(12):
        ip.set_target(Pose(ip.target.position_mm + rng.normal(size=3) * 60.0,
                           Pose.from_matrix(fk(Q0 + rng.normal(size=7) * 0.3)).rotation))
        for _ in range(150):
            T = ip.step(0.01).matrix
            a = ik_step(T, q_new, Q0, 0.01, 0.8, free_axis=free_axis, tool_point_mm=tool)
            b = ik_step_numpy(T, q_old, Q0, 0.01, 0.8, free_axis=free_axis, tool_point_mm=tool)
            assert a.ok == b.ok
            worst = max(worst, float(np.max(np.abs(a.q_next - b.q_next))))
            assert a.residual_mm == pytest.approx(b.residual_mm, rel=1e-6, abs=1e-9)
            assert a.residual_deg == pytest.approx(b.residual_deg, rel=1e-6, abs=1e-9)
            n += 1
            oks += a.ok
            q_new, q_old = a.q_next, b.q_next
            if not a.ok:   # re-seat both on the same joints after a refusal
                q_old = q_new
    assert worst < 1e-9, worst
    assert n == 1800 and oks > 1000


def test_float_ik_step_matches_past_limits_far_targets_and_half_turns():
    rng = np.random.default_rng(3)
    for k in range(300):
        q = rng.uniform(_LO - 0.05, _HI + 0.05)      # some joints past a limit
        # every third target nearly a half turn away (inside _log_so3's half-turn branch; at exactly
        # pi the axis' sign is rounding noise in either formulation)
        T = fk(rng.uniform(_LO, _HI)) if k % 3 else fk(q) @ _rz(math.pi - 5e-4)
        for kw in ({}, {"free_axis": (0.0, 0.0, 1.0)}, {"keep_on_fail": False, "tool_point_mm": (0.0, 0.0, 80.0)}):
            a = ik_step(T, q, None, 0.005, **kw)
            b = ik_step_numpy(T, q, None, 0.005, **kw)
            assert a.ok == b.ok
            np.testing.assert_allclose(a.q_next, b.q_next, rtol=0, atol=1e-9)
            assert a.residual_mm == pytest.approx(b.residual_mm, rel=1e-9)


def test_the_float_chain_is_the_numpy_chain():
    """fk and fk_f (plain floats) against fk_all (4x4 numpy products of the DH matrices)."""
    rng = np.random.default_rng(0)
    for q in rng.uniform(_LO, _HI, (200, 7)):
        M = fk_all(q)[-1]
        F = fk_f(q)
        np.testing.assert_allclose(np.array(F[:9]).reshape(3, 3).T, M[:3, :3], rtol=0, atol=1e-14)
        np.testing.assert_allclose(F[9:], M[:3, 3], rtol=0, atol=1e-11)
        np.testing.assert_allclose(fk(q), M, rtol=0, atol=1e-11)
        assert fk(q)[3].tolist() == [0.0, 0.0, 0.0, 1.0]
