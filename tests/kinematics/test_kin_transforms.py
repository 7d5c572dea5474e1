"""Pose algebra, config parsing and the rotation helpers in vistad.io.transforms."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.errors import InputError
from vistad.io.transforms import Pose, angle_between_deg, min_rotation_aligning, pose_from_config


def _random_pose(rng: np.random.Generator) -> Pose:
    return Pose(rng.uniform(-500, 500, 3), Rotation.random(random_state=rng))


def test_composition_matches_matrix_product_and_inverse_is_identity():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a, b = _random_pose(rng), _random_pose(rng)
        np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-9)
        np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-9)
        np.testing.assert_allclose(Pose.from_matrix(a.matrix).matrix, a.matrix, atol=1e-12)
        pts = rng.uniform(-100, 100, (5, 3))
        np.testing.assert_allclose(a.apply(pts), (a.matrix[:3, :3] @ pts.T).T + a.matrix[:3, 3], atol=1e-9)
        np.testing.assert_allclose(a.apply(pts[0]), a.apply(pts)[0], atol=1e-12)


def test_pose_is_immutable_and_refuses_nan():
    p = Pose(np.array([1.0, 2.0, 3.0]), Rotation.identity())
    with pytest.raises(ValueError):
        p.position_mm[0] = 5.0
    with pytest.raises(ValueError):
        Pose(np.array([np.nan, 0.0, 0.0]), Rotation.identity())
    with pytest.raises(ValueError):
        Pose(np.zeros(3), Rotation.from_rotvec([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError):
        Pose(np.zeros(2), Rotation.identity())
    assert Pose.identity().isclose(Pose(np.zeros(3), Rotation.identity()))


def test_quaternion_order_is_wxyz():
    p = Pose.from_quaternion_wxyz([0, 0, 0], [math.cos(0.25), 0, 0, math.sin(0.25)])
    assert angle_between_deg(p.rotation, Rotation.from_rotvec([0, 0, 0.5])) < 1e-9
    np.testing.assert_allclose(p.quaternion_wxyz, [math.cos(0.25), 0, 0, math.sin(0.25)], atol=1e-12)


def test_pose_from_config_round_trips_and_reads_rpy():
    rng = np.random.default_rng(2)
    a = _random_pose(rng)
    assert pose_from_config(a.to_json(), "t").isclose(a, 1e-5, 1e-6)
    p = pose_from_config({"position_mm": [1, 2, 3], "rpy_deg": [0, 0, 90]}, "t")
    np.testing.assert_allclose(p.rotation.apply([1.0, 0, 0]), [0, 1, 0], atol=1e-12)
    # Extrinsic x-y-z (URDF): R = Rz(yaw) Ry(pitch) Rx(roll).
    p = pose_from_config({"position_mm": [0, 0, 0], "rpy_deg": [90, 90, 0]}, "t")
    expected = Rotation.from_euler("z", 0) * Rotation.from_euler("y", 90, degrees=True) * Rotation.from_euler(
        "x", 90, degrees=True
    )
    assert angle_between_deg(p.rotation, expected) < 1e-9
    # Typed-in quaternions with 4 digits are accepted and normalised.
    p = pose_from_config({"position_mm": [0, 0, 0], "quaternion_wxyz": [0.7071, 0, 0.7071, 0]}, "t")
    assert abs(np.linalg.norm(p.quaternion_wxyz) - 1.0) < 1e-12


@pytest.mark.parametrize(
    "table, words",
    [
        ({"position_mm": [0, 0], "rpy_deg": [0, 0, 0]}, ["position_mm", "[0, 0]", "3 numbers"]),
        ({"position_mm": [0, 0, float("nan")], "rpy_deg": [0, 0, 0]}, ["position_mm", "finite"]),
        ({"position_mm": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0.2]}, ["quaternion_wxyz", "norm", "unit"]),
        ({"position_mm": [0, 0, 0], "quaternion_wxyz": [1, 0, 0]}, ["quaternion_wxyz", "4 numbers"]),
        ({"position_mm": [0, 0, 0], "rpy_deg": ["a", 0, 0]}, ["rpy_deg", "'a'"]),
        ({"position_mm": [0, 0, 0]}, ["neither", "exactly one"]),
        ({"position_mm": [0, 0, 0], "rpy_deg": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}, ["both"]),
        ({"rpy_deg": [0, 0, 0]}, ["position_mm", "missing"]),
        ({"position_mm": [0, 0, 0], "rpy": [0, 0, 0]}, ["unknown key", "'rpy'"]),
        ([1, 2, 3], ["expected a table"]),
    ],
)
def test_pose_from_config_errors_name_where_key_and_value(table, words):
    with pytest.raises(InputError) as e:
        pose_from_config(table, "arm.toml [output.fri] flange_from_tcp")
    msg = str(e.value)
    assert msg.startswith("arm.toml [output.fri] flange_from_tcp: ")
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_min_rotation_aligning_is_minimal_and_exact():
    rng = np.random.default_rng(3)
    axis = np.array([0.0, 0.0, 1.0])
    for _ in range(100):
        cur = Rotation.random(random_state=rng)
        target = rng.normal(size=3)
        target /= np.linalg.norm(target)
        new, flipped = min_rotation_aligning(cur, axis, target)
        assert not flipped
        np.testing.assert_allclose(new.apply(axis), target, atol=1e-9)
        # The minimal change equals the angle between the two axis directions.
        before = cur.apply(axis)
        expected = math.degrees(math.acos(np.clip(before @ target, -1, 1)))
        assert abs(angle_between_deg(cur, new) - expected) < 1e-7
        # Allowing the flip never needs a bigger turn, and picks the sign that is closer.
        new_f, flipped_f = min_rotation_aligning(cur, axis, target, allow_flip=True)
        assert flipped_f == (before @ target < 0)
        assert angle_between_deg(cur, new_f) <= min(expected, 180 - expected) + 1e-7
        np.testing.assert_allclose(new_f.apply(axis), -target if flipped_f else target, atol=1e-9)


def test_min_rotation_aligning_antiparallel_and_parallel():
    cur = Rotation.identity()
    new, flipped = min_rotation_aligning(cur, [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(new.apply([0, 0, 1]), [0, 0, -1], atol=1e-12)
    assert abs(angle_between_deg(cur, new) - 180.0) < 1e-9 and not flipped
    new, flipped = min_rotation_aligning(cur, [0, 0, 1], [0, 0, -1], allow_flip=True)
    assert flipped and angle_between_deg(cur, new) < 1e-9
    new, _ = min_rotation_aligning(cur, [1, 0, 0], [2, 0, 0])
    assert angle_between_deg(cur, new) < 1e-12
    with pytest.raises(ValueError):
        min_rotation_aligning(cur, [0, 0, 0], [1, 0, 0])
