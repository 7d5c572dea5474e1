"""PoseInterpolator: straight lerp + slerp under speed/acceleration limits, re-planning, hold."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.errors import InputError
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose, angle_between_deg

V, A, W, ALPHA = 50.0, 250.0, 30.0, 150.0
TOL = 1e-6  # relative slack for floating point in the numerical checks


def _kinematics(poses, dts):
    """Velocities, accelerations (mm/s, mm/s^2) and angular ones (deg/s, deg/s^2) by finite
    differences of the step outputs; dts[k] is the step that produced poses[k+1]."""
    P = np.array([p.position_mm for p in poses])
    dts = np.asarray(dts)
    v = np.diff(P, axis=0) / dts[:, None]
    w = np.array([(b.rotation * a.rotation.inv()).as_rotvec(degrees=True) for a, b in zip(poses, poses[1:])])
    w = w / dts[:, None]
    # The velocity before the first step is zero (the interpolator starts at rest).
    v0 = np.vstack([np.zeros(3), v])
    w0 = np.vstack([np.zeros(3), w])
    a = np.diff(v0, axis=0) / dts[:, None]
    al = np.diff(w0, axis=0) / dts[:, None]
    return (np.linalg.norm(x, axis=1) for x in (v, a, w, al))


def _assert_within_limits(poses, dts):
    v, a, w, al = _kinematics(poses, dts)
    assert v.max() <= V * (1 + TOL)
    assert a.max() <= A * (1 + TOL)
    assert w.max() <= W * (1 + TOL)
    assert al.max() <= ALPHA * (1 + TOL)
    return v, a, w, al


def _run(ip, dt, n_max=20000, on_step=None):
    poses, dts = [ip.pose], []
    for k in range(n_max):
        d = dt(k) if callable(dt) else dt
        poses.append(ip.step(d))
        dts.append(d)
        if on_step is not None:
            on_step(k, ip)
        if ip.at_target:
            break
    return poses, dts


START = Pose(np.array([600.0, 0.0, 320.0]), Rotation.from_euler("y", 180, degrees=True))


def test_straight_segment_with_synchronised_slerp_and_trapezoid():
    ip = PoseInterpolator(V, A, W, ALPHA)
    ip.reset(START)
    target = Pose(START.position_mm + [200.0, -80.0, 60.0], Rotation.from_rotvec([0.3, 0.9, 0.2]) * START.rotation)
    assert ip.set_target(target)
    poses, dts = _run(ip, 0.005)
    assert ip.at_target and ip.remaining_mm == 0.0 and ip.remaining_deg < 1e-9
    assert poses[-1].isclose(target, 1e-9, 1e-9)
    v, a, w, al = _assert_within_limits(poses, dts)
    # Trapezoid: the binding limit (here the linear one: 223 mm vs 56 deg) is reached and cruised
    # at, while the rotation keeps pace at a proportionally lower rate.
    assert v.max() > V * 0.999 and np.sum(v > V * 0.999) > 500
    assert w.max() < W * 0.5
    length = np.linalg.norm(target.position_mm - START.position_mm)
    angle = angle_between_deg(START.rotation, target.rotation)
    duration = sum(dts)
    t_min = max(length / V + V / A, angle / W + W / ALPHA)
    assert t_min <= duration <= t_min + 0.05
    d = (target.position_mm - START.position_mm) / length
    for p in poses:
        off = p.position_mm - START.position_mm
        s_pos = off @ d / length
        assert np.linalg.norm(off - (off @ d) * d) < 1e-9  # on the straight segment
        # Slerp: the orientation is START turned by the same fraction of the total rotation.
        expected = Rotation.from_rotvec(s_pos * (target.rotation * START.rotation.inv()).as_rotvec()) * START.rotation
        assert angle_between_deg(p.rotation, expected) < 1e-7


@pytest.mark.parametrize(
    "offset_mm, rot_deg",
    [((300.0, 0.0, 0.0), 0.0), ((0.0, 0.0, 0.0), 90.0), ((100.0, 100.0, -50.0), 45.0), ((0.05, 0.0, 0.0), 0.0)],
)
def test_arrives_within_limits(offset_mm, rot_deg):
    ip = PoseInterpolator(V, A, W, ALPHA, deadband_mm=0.0, deadband_deg=0.0)
    ip.reset(START)
    target = Pose(START.position_mm + offset_mm, Rotation.from_euler("z", rot_deg, degrees=True) * START.rotation)
    ip.set_target(target)
    poses, dts = _run(ip, 0.004)
    assert ip.at_target and poses[-1].isclose(target, 1e-9, 1e-9)
    _assert_within_limits(poses, dts)


def test_replanning_mid_motion_never_jumps_and_arrives():
    rng = np.random.default_rng(30)
    ip = PoseInterpolator(V, A, W, ALPHA)
    ip.reset(START)
    targets = [
        Pose(
            START.position_mm + rng.uniform(-200, 200, 3),
            Rotation.from_rotvec(rng.normal(size=3) * 0.6) * START.rotation,
        )
        for _ in range(6)
    ]
    ip.set_target(targets[0])
    switch = {150: 1, 260: 2, 300: 3, 520: 4, 700: 5}

    def on_step(k, ip):
        if k in switch:
            assert ip.set_target(targets[switch[k]])

    # Irregular cycles as an FRI loop sees them (1-10 ms).
    dts_seq = rng.uniform(0.001, 0.010, 20000)
    poses, dts = _run(ip, lambda k: float(dts_seq[k]), on_step=on_step)
    assert ip.at_target and poses[-1].isclose(targets[5], 1e-9, 1e-9)
    v, a, w, al = _assert_within_limits(poses, dts)
    assert v.max() > 0.9 * V  # it actually moved at speed


def test_deadband_ignores_tiny_target_changes():
    ip = PoseInterpolator()
    ip.reset(START)
    near = Pose(START.position_mm + [0.05, 0.0, 0.0], Rotation.from_euler("x", 0.05, degrees=True) * START.rotation)
    assert not ip.set_target(near)
    assert ip.target.isclose(START)
    assert ip.at_target
    ip.step(0.005)
    assert ip.pose.isclose(START, 0.0, 0.0)
    assert ip.set_target(Pose(START.position_mm + [0.2, 0.0, 0.0], START.rotation))
    assert ip.set_target(Pose(START.position_mm, Rotation.from_euler("x", 0.2, degrees=True) * START.rotation))
    assert ip.remaining_deg == pytest.approx(0.2, abs=1e-9)


def test_hold_brakes_within_limits_on_the_path_then_stays():
    ip = PoseInterpolator(V, A, W, ALPHA)
    ip.reset(START)
    target = Pose(START.position_mm + [300.0, 0.0, 0.0], START.rotation)
    ip.set_target(target)
    poses, dts = [ip.pose], []
    for _ in range(200):  # 1 s: at cruise speed
        poses.append(ip.step(0.005))
        dts.append(0.005)
    assert np.linalg.norm(ip.velocity_mm_s) == pytest.approx(V)
    ip.hold()
    for _ in range(200):
        poses.append(ip.step(0.005))
        dts.append(0.005)
    _assert_within_limits(poses, dts)
    assert ip.at_target and not ip.holding
    stop = ip.pose.position_mm[0] - START.position_mm[0]
    # Braking from 50 mm/s at 250 mm/s^2 takes 5 mm more (+ one cycle of discretisation).
    x_hold = poses[200].position_mm[0] - START.position_mm[0]
    assert 5.0 - 0.3 <= stop - x_hold <= 5.0 + 0.3
    assert stop < 300.0 and np.allclose(ip.pose.position_mm[1:], START.position_mm[1:])
    # Any target given after the stop moves it again; re-sending the old one works too.
    assert ip.set_target(target)
    assert not ip.at_target


def test_hold_immediate_stops_dead_and_set_target_while_braking_resumes():
    ip = PoseInterpolator()
    ip.reset(START)
    target = Pose(START.position_mm + [100.0, 0.0, 0.0], START.rotation)
    ip.set_target(target)
    for _ in range(100):
        ip.step(0.005)
    here = ip.pose
    ip.hold(immediate=True)
    assert ip.at_target and ip.pose.isclose(here, 0.0, 0.0)
    assert not ip.velocity_mm_s.any()
    assert ip.step(0.005).isclose(here, 0.0, 0.0)
    ip.set_target(target)
    for _ in range(50):
        ip.step(0.005)
    ip.hold()
    assert ip.holding
    assert ip.set_target(target)  # taken although it equals the current target
    assert not ip.holding
    _run(ip, 0.005)
    assert ip.at_target and ip.pose.isclose(target, 1e-9, 1e-9)


def test_bad_parameters_and_use_before_reset():
    with pytest.raises(InputError, match="v_max_mm_s"):
        PoseInterpolator(v_max_mm_s=0.0)
    with pytest.raises(InputError, match="alpha_max_deg_s2 = nan"):
        PoseInterpolator(alpha_max_deg_s2=float("nan"))
    with pytest.raises(InputError, match="deadband_mm"):
        PoseInterpolator(deadband_mm=-1.0)
    ip = PoseInterpolator()
    with pytest.raises(RuntimeError, match="reset"):
        ip.step(0.005)
    ip.reset(START)
    assert ip.step(float("nan")).isclose(START, 0.0, 0.0)
    assert ip.step(-0.01).isclose(START, 0.0, 0.0)
    with pytest.raises(TypeError):
        ip.set_target(np.eye(4))
    assert math.isclose(ip.remaining_mm, 0.0)
