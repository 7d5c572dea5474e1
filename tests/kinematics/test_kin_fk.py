"""Forward kinematics and Jacobian of the LBR Med 7 R800 (DH model against the URDF)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.io import kinematics as kin


def _random_q(rng, n, margin=0.0):
    lo, hi = kin.JOINT_LIMITS_RAD[:, 0] + margin, kin.JOINT_LIMITS_RAD[:, 1] - margin
    return rng.uniform(lo, hi, (n, 7))


def test_dh_matches_urdf_joint_origins_for_random_q():
    rng = np.random.default_rng(10)
    for q in _random_q(rng, 500):
        np.testing.assert_allclose(kin.fk(q), kin.fk_urdf(q), rtol=0, atol=1e-9)


def test_zero_configuration_is_a_straight_column():
    T = kin.fk(np.zeros(7))
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 1266.0], atol=1e-12)
    links = kin.fk_urdf(np.zeros(7), all_links=True)
    # Axis heights from FRI.md: A2 0.34 m, A4 0.74, A6 1.14, A7 1.231, ee 1.266.
    np.testing.assert_allclose(links[[2, 4, 6, 7, 8], 2, 3], [340, 740, 1140, 1231, 1266], atol=1e-9)
    # The y offsets cancel pairwise.
    np.testing.assert_allclose(links[[2, 4, 6, 8], 1, 3], [-10.5, 10.5, -70.7, 0.0], atol=1e-9)


def test_dh_frames_put_joint_axes_where_the_urdf_has_them():
    rng = np.random.default_rng(11)
    q = _random_q(rng, 1)[0]
    frames = kin.fk_all(q)
    links = kin.fk_urdf(q, all_links=True)
    for i, (_, axis) in enumerate(kin.URDF_JOINTS):
        # Joint i+1 turns about frames[i] z; in the URDF about link_{i+1}'s axis through its origin.
        urdf_axis = links[i + 1][:3, :3] @ np.asarray(axis)
        np.testing.assert_allclose(frames[i][:3, 2], urdf_axis, atol=1e-12)
        d = links[i + 1][:3, 3] - frames[i][:3, 3]
        assert np.linalg.norm(np.cross(d, urdf_axis)) < 1e-9  # the URDF origin lies on the DH axis


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(12)
    h = 1e-6
    for q in _random_q(rng, 20):
        J = kin.jacobian(q)
        Jn = np.zeros((6, 7))
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            T1, T0 = kin.fk(q + dq), kin.fk(q - dq)
            Jn[:3, i] = (T1[:3, 3] - T0[:3, 3]) / (2 * h)
            Jn[3:, i] = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / (2 * h)
        np.testing.assert_allclose(J[:3], Jn[:3], atol=1e-5)  # mm/rad
        np.testing.assert_allclose(J[3:], Jn[3:], atol=1e-8)  # rad/rad


def test_limits_and_speeds_are_the_documented_values():
    np.testing.assert_allclose(np.degrees(kin.JOINT_LIMITS_RAD[:, 1]), [169, 119, 169, 119, 169, 119, 174])
    np.testing.assert_allclose(-kin.JOINT_LIMITS_RAD[:, 0], kin.JOINT_LIMITS_RAD[:, 1])
    vmax = [1.7104, 1.7104, 1.7453, 2.2689, 2.4435, 3.1416, 3.1416]  # FRI.md section 8
    np.testing.assert_allclose(kin.JOINT_VMAX_RAD_S, vmax, atol=1e-4)
    assert kin.within_limits(np.zeros(7))
    assert not kin.within_limits(np.full(7, 2.1))
    assert not kin.within_limits(np.array([np.nan] + [0.0] * 6))
    with pytest.raises(ValueError):
        kin.fk(np.zeros(6))
