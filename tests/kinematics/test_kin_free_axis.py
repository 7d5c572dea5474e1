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
