"""Damped-least-squares IK: round trips, limits, per-cycle stepping, unreachable and singular cases."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.io import kinematics as kin
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose, angle_between_deg

LO, HI = kin.JOINT_LIMITS_RAD[:, 0], kin.JOINT_LIMITS_RAD[:, 1]
Q_HOME = np.radians([0.0, 40.0, 0.0, -80.0, 0.0, 60.0, 0.0])  # flange ~600 mm out, pointing down
DT_S = 0.005


def pose_error(T_a, T_b):
    a, b = Pose.from_matrix(T_a), Pose.from_matrix(T_b)
    return float(np.linalg.norm(a.position_mm - b.position_mm)), angle_between_deg(a.rotation, b.rotation)


def test_forward_then_inverse_round_trip_over_1000_poses():
    rng = np.random.default_rng(20)
    margin = math.radians(5.0)
    worst_mm = worst_deg = 0.0
    for _ in range(1000):
        q = rng.uniform(LO + margin, HI - margin)
        T = kin.fk(q)
        seed = q + rng.uniform(-0.2, 0.2, 7)
        r = kin.ik(T, seed)
        assert r.ok, (np.degrees(q), r)
        assert kin.within_limits(r.q)
        e_mm, e_deg = pose_error(kin.fk(r.q), T)
        worst_mm, worst_deg = max(worst_mm, e_mm), max(worst_deg, e_deg)
    assert worst_mm < 0.01 and worst_deg < 0.01
    # The default tolerances are far tighter than the acceptance.
    assert worst_mm <= 1e-4 + 1e-9


def test_rest_posture_resolves_the_redundancy():
    """Same flange pose, two rest postures: each solution ends nearer its own rest."""
    T = kin.fk(Q_HOME)
    rest_a = Q_HOME.copy()
    rest_a[2] += 0.6  # A3 rotates the elbow about the shoulder-wrist line
    rest_b = Q_HOME.copy()
    rest_b[2] -= 0.6
    ra = kin.ik(T, Q_HOME, rest_a)
    rb = kin.ik(T, Q_HOME, rest_b)
    assert ra.ok and rb.ok
    assert pose_error(kin.fk(ra.q), T)[0] < 1e-4 and pose_error(kin.fk(rb.q), T)[0] < 1e-4
    assert ra.q[2] > Q_HOME[2] + 0.2 and rb.q[2] < Q_HOME[2] - 0.2
    assert np.linalg.norm(ra.q - rest_a) < np.linalg.norm(rb.q - rest_a)


def test_unreachable_target_keeps_the_seed():
    T = kin.fk(Q_HOME)
    T[:3, 3] = [2000.0, 0.0, 300.0]  # beyond the 1.27 m stretch
    r = kin.ik(T, Q_HOME)
    assert not r.ok
    np.testing.assert_array_equal(r.q, Q_HOME)
    assert np.all(np.isfinite(r.q_best)) and kin.within_limits(r.q_best)
    assert r.pos_err_mm > 500.0  # the best it can do is still far away
    bad = kin.fk(Q_HOME)
    bad[0, 3] = np.nan
    r = kin.ik(bad, Q_HOME)
    assert not r.ok and r.reason == "bad_target"
    np.testing.assert_array_equal(r.q, Q_HOME)
    with pytest.raises(ValueError):
        kin.ik(kin.fk(Q_HOME), np.full(7, np.nan))


def test_near_singular_straight_arm_is_damped_without_nan():
    q_sing = np.zeros(7)
    q_sing[3] = 1e-7  # straight arm: A1, A3, A5, A7 aligned, elbow stretched
    T = kin.fk(q_sing)
    # A nearby reachable pose (lateral and slightly lower) from the singular seed.
    T_near = T.copy()
    T_near[:3, 3] += [5.0, -3.0, -2.0]
    r = kin.ik(T_near, q_sing)
    assert r.ok and np.all(np.isfinite(r.q))
    assert pose_error(kin.fk(r.q), T_near)[0] < 1e-3
    # Straight up from a stretched arm cannot be reached: steps stay bounded and finite.
    T_up = T.copy()
    T_up[2, 3] += 5.0
    q = q_sing.copy()
    for _ in range(200):
        q_next, res_mm, res_deg, ok = kin.ik_step(T_up, q, None, DT_S, keep_on_fail=False)
        assert np.all(np.isfinite(q_next)) and math.isfinite(res_mm) and math.isfinite(res_deg)
        assert np.all(np.abs(q_next - q) <= kin.JOINT_VMAX_RAD_S * DT_S * 0.8 + 1e-12)
        assert not ok
        q = q_next
    assert kin.fk(q)[2, 3] <= 1266.0 + 1e-6
    r = kin.ik(T_up, q_sing)
    assert not r.ok and np.all(np.isfinite(r.q_best))
    # The elbow singularity alone (q4 ~ 0, other joints general) is solved from a perturbed seed.
    q_elbow = np.radians([30.0, 50.0, -20.0, 0.0, 40.0, -30.0, 10.0])
    r = kin.ik(kin.fk(q_elbow), q_elbow + 0.05)
    assert r.ok and pose_error(kin.fk(r.q), kin.fk(q_elbow))[0] < 1e-3


def _run_motion(target: Pose, q_start, q_rest, n_extra=20):
    """Interpolate from fk(q_start) to target and track it with ik_step every 5 ms."""
    ip = PoseInterpolator()
    ip.reset(Pose.from_matrix(kin.fk(q_start)))
    ip.set_target(target)
    q = q_start.copy()
    steps = []
    oks = []
    for _ in range(20000):
        T = ip.step(DT_S).matrix
        q_next, _, _, ok = kin.ik_step(T, q, q_rest, DT_S)
        steps.append(q_next - q)
        oks.append(ok)
        assert kin.within_limits(q_next)
        q = q_next
        if ip.at_target:
            break
    for _ in range(n_extra):
        q, _, _, ok = kin.ik_step(target.matrix, q, q_rest, DT_S)
    return q, np.array(steps), np.array(oks)


def test_interpolated_moves_respect_joint_speed_and_limits():
    """10-30 cm translations with 0-90 deg rotations (VISTA step 9), 5 ms cycles."""
    rng = np.random.default_rng(21)
    T0 = Pose.from_matrix(kin.fk(Q_HOME))
    done = 0
    rot_deg = []
    while done < 6:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, 90.0)
        target = Pose(
            T0.position_mm + d * rng.uniform(100.0, 300.0),
            Rotation.from_rotvec(axis * math.radians(angle)) * T0.rotation,
        )
        if not kin.ik(target, Q_HOME, Q_HOME).ok:
            continue  # outside the workspace: not a test of tracking
        q, steps, oks = _run_motion(target, Q_HOME, Q_HOME)
        bound = kin.JOINT_VMAX_RAD_S * DT_S * 0.8
        assert np.all(np.abs(steps) <= bound + 1e-12)
        assert oks.all()
        e_mm, e_deg = pose_error(kin.fk(q), target.matrix)
        assert e_mm < 0.5 and e_deg < 0.5
        assert e_mm < 0.01  # in fact it tracks to the ik_step tolerance
        rot_deg.append(angle)
        done += 1
    assert max(rot_deg) > 45.0  # the sample includes large rotations


def test_step_limit_binds_on_a_big_jump_and_limits_hold():
    """A target far from the current pose (no interpolator): every cycle moves at most the
    speed-limited step, never past a limit, and converges."""
    # About 400 mm and 50 deg away: far beyond one cycle, within reach of a local solver.
    q_goal = Q_HOME + np.array([0.5, -0.3, 0.4, 0.4, -0.3, 0.3, 0.6])
    T = kin.fk(q_goal)
    q = Q_HOME.copy()
    bound = kin.JOINT_VMAX_RAD_S * DT_S * 0.8
    saturated = 0
    for _ in range(3000):
        q_next, res_mm, res_deg, ok = kin.ik_step(T, q, None, DT_S, keep_on_fail=False)
        d = np.abs(q_next - q)
        assert np.all(d <= bound + 1e-12)
        saturated += bool(np.any(d >= bound - 1e-9))
        assert kin.within_limits(q_next)
        q = q_next
        if ok and res_mm < 1e-3:
            break
    assert saturated > 10
    assert pose_error(kin.fk(Q_HOME), T)[0] > 300.0
    assert pose_error(kin.fk(q), T)[0] < 0.01


def test_joint_limit_blocks_and_is_never_exceeded():
    """Turning A7 past its limit: joints stay inside, and when the pose cannot be followed
    ik_step reports not ok and keeps the previous q."""
    q = Q_HOME.copy()
    q[6] = HI[6] - math.radians(2.0)
    T_start = Pose.from_matrix(kin.fk(q))
    # Spin the flange about its own z axis (what A7 does) by 60 deg.
    target = T_start @ Pose(np.zeros(3), Rotation.from_rotvec([0, 0, math.radians(60.0)]))
    ip = PoseInterpolator()
    ip.reset(T_start)
    ip.set_target(target)
    held = 0
    for _ in range(1500):
        T = ip.step(DT_S).matrix
        q_next, res_mm, res_deg, ok = kin.ik_step(T, q, None, DT_S)
        assert kin.within_limits(q_next)
        assert np.all(np.abs(q_next - q) <= kin.JOINT_VMAX_RAD_S * DT_S * 0.8 + 1e-12)
        if not ok:
            np.testing.assert_array_equal(q_next, q)
            held += 1
        q = q_next
    # A7 ran to its limit and stopped there; the other joints followed for a while, then the
    # residual passed the tracking tolerance and the steps were refused.
    assert q[6] == pytest.approx(HI[6], abs=1e-12)
    assert 0 < held < 1500


def test_ik_step_unreachable_and_bad_targets_keep_q():
    q = Q_HOME.copy()
    T = kin.fk(q)
    T_far = T.copy()
    T_far[:3, 3] = [2000.0, 0.0, 300.0]
    q_next, res_mm, _, ok = kin.ik_step(T_far, q, None, DT_S)
    assert not ok and res_mm > 1000.0
    np.testing.assert_array_equal(q_next, q)
    bad = T.copy()
    bad[1, 1] = np.inf
    q_next, res_mm, res_deg, ok = kin.ik_step(bad, q, None, DT_S)
    assert not ok and math.isinf(res_mm)
    np.testing.assert_array_equal(q_next, q)
    q_next, *_ = kin.ik_step(np.zeros((3, 3)), q, None, DT_S)
    np.testing.assert_array_equal(q_next, q)
    with pytest.raises(ValueError):
        kin.ik_step(T, np.full(7, np.nan), None, DT_S)
    # A zero or NaN dt allows no motion at all.
    T_near = T.copy()
    T_near[0, 3] += 0.1
    q_next, *_ = kin.ik_step(T_near, q, None, 0.0, keep_on_fail=False)
    np.testing.assert_array_equal(q_next, q)


def test_ik_step_tracks_a_small_move_in_one_cycle_and_returns_named_fields():
    q = Q_HOME.copy()
    T = kin.fk(q)
    T[:3, 3] += [0.2, -0.1, 0.05]  # 50 mm/s over 5 ms
    step = kin.ik_step(Pose.from_matrix(T), q, Q_HOME, DT_S)
    assert step.ok and step.residual_mm < 1e-3 and step.residual_deg < 1e-3
    q_next, res_mm, res_deg, ok = step
    assert q_next is step.q_next
    assert pose_error(kin.fk(q_next), T)[0] == pytest.approx(res_mm, abs=1e-9)


def test_joint_past_a_limit_moves_back_by_at_most_one_step():
    q = Q_HOME.copy()
    q[0] = HI[0] + 0.02  # measurement noise beyond the command limit
    T = kin.fk(q)
    q_next, *_ = kin.ik_step(T, q, None, DT_S, keep_on_fail=False)
    step = kin.JOINT_VMAX_RAD_S[0] * DT_S * 0.8
    assert q_next[0] == pytest.approx(q[0] - step, abs=1e-12)
