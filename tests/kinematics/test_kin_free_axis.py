"""ik_step with a free axis: the magnet's twist about its spin axis is left to the redundancy."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from vistad.io import kinematics as K

Q0 = np.radians([0, 30, 0, -90, 0, 60, 0])


def test_twist_about_free_axis_costs_nothing():
    T = K.fk(Q0)
    twisted = T.copy()
    twisted[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", 90, degrees=True).as_matrix()
    st = K.ik_step(twisted, Q0, Q0, 0.005, free_axis=(0, 0, 1))
    assert st.ok and st.residual_mm < 1e-6 and st.residual_deg < 1e-6
    assert np.allclose(st.q_next, Q0, atol=1e-9)
    full = K.ik_step(twisted, Q0, Q0, 0.005)
    assert not full.ok  # a 90 deg twist is not one cycle's work


def test_free_axis_still_aligns_the_axis_and_position():
    T = K.fk(Q0)
    target = T.copy()
    tilt = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    target[:3, :3] = tilt @ T[:3, :3] @ Rotation.from_euler("z", 60, degrees=True).as_matrix()
    target[:3, 3] += [10.0, -5.0, 8.0]
    q = Q0.copy()
    for _ in range(2000):
        st = K.ik_step(target, q, Q0, 0.005, free_axis=(0, 0, 1), keep_on_fail=False)
        q = st.q_next
        if st.residual_mm < 1e-3 and st.residual_deg < 1e-3:
            break
    Tq = K.fk(q)
    assert np.linalg.norm(Tq[:3, 3] - target[:3, 3]) < 1e-3
    ang = math.degrees(math.acos(np.clip(Tq[:3, 2] @ target[:3, 2], -1, 1)))
    assert ang < 1e-3
    assert K.within_limits(q)


# The flow/sinusoid cells' mount: the magnet 80 mm out along flange z, its spin axis along flange x
# (the motor across the flange), so the spin axis does NOT pass through the flange origin.
M_FM = np.eye(4)
M_FM[:3, :3] = Rotation.from_quat([0.0, 0.707107, 0.0, 0.707107]).as_matrix()   # (x, y, z, w): 90 deg about y
M_FM[:3, 3] = (0.0, 0.0, 80.0)
AXIS_F = M_FM[:3, :3] @ np.array([0.0, 0.0, 1.0])
TOOL = M_FM[:3, 3]


def _track(target_magnet: np.ndarray, tool, steps: int = 3000) -> np.ndarray:
    q = Q0.copy()
    T_flange = target_magnet @ np.linalg.inv(M_FM)
    for _ in range(steps):
        st = K.ik_step(T_flange, q, Q0, 0.005, free_axis=AXIS_F, tool_point_mm=tool, keep_on_fail=False)
        q = st.q_next
        if st.residual_mm < 1e-4 and st.residual_deg < 1e-4:
            break
    return q


def _magnet_errors(q: np.ndarray, target_magnet: np.ndarray) -> tuple[float, float]:
    M = K.fk(q) @ M_FM
    pos = float(np.linalg.norm(M[:3, 3] - target_magnet[:3, 3]))
    ang = math.degrees(math.acos(np.clip(M[:3, 2] @ target_magnet[:3, 2], -1.0, 1.0)))
    return pos, ang


def test_off_axis_magnet_twist_about_its_own_axis_costs_nothing():
    """A target turned about the MAGNET's spin axis (through the magnet centre) is where the arm
    already is: no joint moves, residual zero."""
    M0 = K.fk(Q0) @ M_FM
    twisted = M0.copy()
    twisted[:3, :3] = M0[:3, :3] @ Rotation.from_euler("z", 70, degrees=True).as_matrix()
    st = K.ik_step(twisted @ np.linalg.inv(M_FM), Q0, Q0, 0.005, free_axis=AXIS_F, tool_point_mm=TOOL)
    assert st.ok and st.residual_mm < 1e-6 and st.residual_deg < 1e-6
    assert np.allclose(st.q_next, Q0, atol=1e-9)


def test_off_axis_magnet_lands_on_its_target_with_free_twist():
    """The defect (docs/placement.md): tracking the FLANGE with the twist free swings an off-axis
    magnet off its target. Tracking the magnet centre lands it there (and the old way does not)."""
    M0 = K.fk(Q0) @ M_FM
    target = M0.copy()
    target[:3, :3] = Rotation.from_euler("x", 40, degrees=True).as_matrix() @ M0[:3, :3] @ \
        Rotation.from_euler("z", 50, degrees=True).as_matrix()
    target[:3, 3] += (30.0, -20.0, 15.0)
    q = _track(target, TOOL)
    pos, ang = _magnet_errors(q, target)
    assert pos < 1e-3 and ang < 1e-3
    assert K.within_limits(q)
    # the same target tracked at the flange origin: the flange is exact, the magnet is not
    q_old = _track(target, None)
    pos_old, ang_old = _magnet_errors(q_old, target)
    assert ang_old < 1e-3 and pos_old > 1.0


def test_tool_point_without_free_axis_is_the_same_pose_task():
    """With the full orientation tracked, the tool point changes only what is measured, not the
    solution: the flange reaches the same pose."""
    T = K.fk(Q0)
    target = T.copy()
    target[:3, 3] += (5.0, 3.0, -4.0)
    q_a, q_b = Q0.copy(), Q0.copy()
    for _ in range(400):
        q_a = K.ik_step(target, q_a, Q0, 0.005, keep_on_fail=False).q_next
        q_b = K.ik_step(target, q_b, Q0, 0.005, tool_point_mm=TOOL, keep_on_fail=False).q_next
    assert np.linalg.norm(K.fk(q_a)[:3, 3] - target[:3, 3]) < 1e-3
    assert np.linalg.norm(K.fk(q_b)[:3, 3] - target[:3, 3]) < 1e-3
    assert np.allclose(K.fk(q_b)[:3, :3], target[:3, :3], atol=1e-5)
