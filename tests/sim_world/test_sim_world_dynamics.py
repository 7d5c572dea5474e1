"""World dynamics: mismatch, gradient pull, static hold, stalls, determinism, bus inputs, walls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad import bus as topics
from vistad.bus import Bus
from vistad.sim import endobot
from vistad.sim.world import World, WorldOptions
from vistad.types import ArmTelemetry, RotorTelemetry

from .conftest import follow, magnet_pose

V_P = endobot.PROPULSION_MM_S


def steady_speed(world: World, t_settle: float = 0.6, t_end: float = 2.6, **pose) -> float:
    s0 = follow(world, 0.0, t_settle, **pose)
    s1 = follow(world, t_settle, t_end, **pose)
    return (s1 - s0) / (t_end - t_settle)


def straight(**kw) -> World:
    base = {"phantom": "straight", "start_s_mm": 20.0, "noise_mm_s": 0.0, "stall_rate_per_min": 0.0}
    base.update(kw)
    return World(WorldOptions(**base))


# -- propulsion ------------------------------------------------------------------------------

@pytest.mark.parametrize("tilt_deg", [15.0, 30.0, 45.0])
@pytest.mark.parametrize("exponent", [1.0, 2.0])
def test_mismatch_reduces_speed_as_cos_theta(tilt_deg, exponent):
    # no flow, no gradient mobility: only the screw term is left
    kw = {"gradient_mobility_mm_s_per_mN": 0.0, "mismatch_exponent": exponent}
    ref = straight(**kw)
    ref.set_rotor(0.0, 5.0, 1)
    v0 = steady_speed(ref)
    w = straight(**kw)
    w.set_rotor(0.0, 5.0, 1)
    v = steady_speed(w, tilt_deg=tilt_deg)
    assert w.robot_state(2.6).theta_deg == pytest.approx(tilt_deg, abs=0.5)
    assert v0 == pytest.approx(V_P, rel=0.01)
    assert v / v0 == pytest.approx(math.cos(math.radians(tilt_deg)) ** exponent, abs=0.015)


def test_step_out_slows_a_weak_far_field():
    # 140 mm away B_min ~5 mT, so f_so ~6.5 Hz: 5 Hz is synchronous, 20 Hz slips
    speeds = {}
    for f in (5.0, 20.0):
        w = straight(gradient_mobility_mm_s_per_mN=0.0)
        w.set_rotor(0.0, f, 1)
        speeds[f] = steady_speed(w, distance_mm=140.0)
        b_min_T = w.robot_state(2.6).B_min_mT * 1e-3
    f_so = endobot.step_out_hz(b_min_T, 0.0, 25.0, 0.02)
    assert 5.0 < f_so < 8.0
    assert speeds[5.0] == pytest.approx(V_P, rel=0.01)
    expected = endobot.ADVANCE_MM_PER_TURN * (20.0 - math.sqrt(20.0**2 - f_so**2))
    assert speeds[20.0] == pytest.approx(expected, rel=0.02)
    assert speeds[20.0] < 0.3 * speeds[5.0]


def test_pure_functions():
    assert endobot.effective_spin_hz(4.0, 5.0) == 4.0
    assert endobot.effective_spin_hz(10.0, 6.0) == pytest.approx(2.0)
    assert endobot.mismatch_factor(60.0, 1.0) == pytest.approx(0.5)
    assert endobot.mismatch_factor(90.0, 1.0) == 0.0
    assert endobot.step_out_hz(0.02, 60.0, 25.0, 0.02) == pytest.approx(6.25)
    assert endobot.held_speed_mm_s(1.0, 2.0) == 0.0
    assert endobot.held_speed_mm_s(-3.0, 2.0) == pytest.approx(-1.0)
    # the exact lag step composes: two halves equal one whole
    a = endobot.lag_advance(0.0, 1.0, 5.0, 0.004, 0.1)
    h = endobot.lag_advance(*endobot.lag_advance(0.0, 1.0, 5.0, 0.002, 0.1), 5.0, 0.002, 0.1)
    assert a == pytest.approx(h, rel=1e-12)


def test_reversed_rotation_and_chirality_reverse_travel():
    fwd = straight(start_s_mm=50.0)
    fwd.set_rotor(0.0, 5.0, 1)
    back = straight(start_s_mm=50.0)
    back.set_rotor(0.0, 5.0, -1)
    left = straight(start_s_mm=50.0, chirality=-1)
    left.set_rotor(0.0, 5.0, 1)
    assert steady_speed(fwd) == pytest.approx(V_P, rel=0.01)
    assert steady_speed(back) == pytest.approx(-V_P, rel=0.01)
    assert steady_speed(left) == pytest.approx(-V_P, rel=0.01)


# -- gradient pull and static hold -----------------------------------------------------------

def test_lead_of_25_mm_adds_gradient_speed():
    ref = straight()
    ref.set_rotor(0.0, 5.0, 1)
    v0 = steady_speed(ref)
    # the actuation's margin: magnet 25 mm ahead, field axis still on the tangent
    lead = straight()
    lead.set_rotor(0.0, 5.0, 1)
    v_lead = steady_speed(lead, lead_mm=25.0)
    st = lead.robot_state(2.6)
    assert st.theta_deg < 0.5
    assert st.F_parallel_mN > 0.05
    assert v_lead - v0 == pytest.approx(10.0 * st.F_parallel_mN, rel=0.05)
    # PHYSICS 1.5 geometry (Omega along the vessel): 0.16 mN, +1.6 mm/s, theta ~23 deg
    vessel = straight()
    vessel.set_rotor(0.0, 5.0, 1)
    v_vessel = steady_speed(vessel, lead_mm=25.0, axis="vessel")
    st = vessel.robot_state(2.6)
    assert st.F_parallel_mN == pytest.approx(0.16, abs=0.01)
    expected = V_P * math.cos(math.radians(st.theta_deg)) + 10.0 * st.F_parallel_mN
    assert v_vessel == pytest.approx(expected, rel=0.02)
    assert v_vessel - V_P * math.cos(math.radians(st.theta_deg)) == pytest.approx(1.6, abs=0.15)


def test_static_hold_without_rotation():
    # magnet beside, not rotating, no flow: no axial force, friction holds, nothing moves
    w = straight(start_s_mm=40.0)
    assert follow(w, 0.0, 3.0) == 40.0
    assert w.robot_state(3.0).v_mm_s == 0.0
    # flow alone at 11.8 mm/s (kappa u = 2.6 mm/s) beats 0.3 x 0.61 mN (1.8 mm/s): slides at the excess
    w = straight(start_s_mm=40.0, flow_mm_s=11.8)
    s0 = follow(w, 0.0, 0.5)
    s1 = follow(w, 0.5, 2.5)
    st = w.robot_state(2.5)
    friction = 10.0 * 0.3 * math.hypot(st.F_perp_mN, 0.06)
    assert (s1 - s0) / 2.0 == pytest.approx(endobot.FLOW_COUPLING * 11.8 - friction, rel=0.02)


def test_static_creep_rate_matches_coulomb_excess():
    # a 25 mm lead with Omega along the vessel: 0.16 mN against 0.3 x 0.49 mN, a slow creep
    w = straight(start_s_mm=40.0)
    follow(w, 0.0, 0.5, lead_mm=25.0, axis="vessel")
    s0 = w.advance_to(0.5)
    s1 = follow(w, 0.5, 2.5, lead_mm=25.0, axis="vessel")
    st = w.robot_state(2.5)
    creep = 10.0 * (st.F_parallel_mN - 0.3 * math.hypot(st.F_perp_mN, 0.06))
    assert 0.0 < creep < 0.3
    assert (s1 - s0) / 2.0 == pytest.approx(creep, rel=0.05)


def test_axial_pull_moves_a_still_robot_toward_the_magnet():
    # magnet 90 mm ahead on the tangent: 0.39 mN along the vessel, nothing wall-ward
    w = straight(start_s_mm=10.0)
    w.set_magnet(0.0, (100.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    s0 = w.advance_to(0.5)
    s1 = w.advance_to(1.0)
    st = w.robot_state(1.0)
    assert st.F_parallel_mN == pytest.approx(0.39 * (90.0 / (90.0 - s1 + 10.0)) ** 4, rel=0.1)
    assert (s1 - s0) / 0.5 > 3.0


# -- stalls ----------------------------------------------------------------------------------

def test_random_stalls_arrive_at_the_configured_rate():
    # no magnet needed: stalls only need rotation. 30 per minute of unstalled rotation, 0.2 s each
    w = World(WorldOptions(phantom="straight", noise_mm_s=0.0, stall_rate_per_min=30.0, stall_mean_s=0.2,
                           stall_escape_mm=1e6, seed=11))
    w.set_rotor(0.0, 5.0, 1)
    w.advance_to(200.0)
    bot = w.bot
    unstalled = 200.0 - bot.stalled_time_s
    expected = 0.5 * unstalled
    assert bot.stalls == pytest.approx(expected, rel=0.25)
    assert bot.stalled_time_s / bot.stalls == pytest.approx(0.2, rel=0.25)
    # no rotation, no stalls
    still = World(WorldOptions(phantom="straight", stall_rate_per_min=30.0, seed=11))
    still.advance_to(100.0)
    assert still.bot.stalls == 0


def sticky_world(**kw) -> World:
    base = {"phantom": "straight", "start_s_mm": 20.0, "noise_mm_s": 0.0, "stall_rate_per_min": 0.0,
            "sticky_spots_mm": (30.0,), "stall_mean_s": 1e6, "stall_escape_mm": 1.0, "stall_efficiency": 0.0}
    base.update(kw)
    w = World(WorldOptions(**base))
    w.set_rotor(0.0, 5.0, 1)
    return w


def test_rotation_alone_cannot_leave_a_stall():
    w = sticky_world()
    s = follow(w, 0.0, 10.0)
    st = w.robot_state(10.0)
    assert st.stalled and st.stalls == 1
    assert 30.0 <= s < 30.2


def test_gradient_pull_moves_the_robot_through_a_stall():
    w = sticky_world()
    follow(w, 0.0, 4.0)
    assert w.robot_state(4.0).stalled
    # the translational margin: magnet 25 mm ahead (Omega along the vessel, 0.16 mN)
    follow(w, 4.0, 6.0, lead_mm=25.0, axis="vessel")
    st = w.robot_state(6.0)
    assert not st.stalled
    assert st.s_mm > 31.0 + 5.0  # out of the spot and propelled again
    # with the flow against it and no margin it would not have got out either
    w2 = sticky_world(flow_mm_s=-11.8)
    follow(w2, 0.0, 6.0)
    assert w2.robot_state(6.0).stalled


# -- determinism and time --------------------------------------------------------------------

def noisy(seed: int) -> World:
    w = World(WorldOptions(phantom="flow", seed=seed, stall_rate_per_min=20.0, stall_mean_s=0.5))
    w.set_rotor(0.0, 5.0, 1)
    return w


def trace(w: World, times, query_dt: float) -> list[float]:
    out = []
    t = 0.0
    for target in times:
        while t + query_dt < target:
            t += query_dt
            w.advance_to(t)  # extra looks must not change anything
        m, spin = magnet_pose(w, target)
        out.append(w.advance_to(target))
        w.set_magnet(target, m, spin)
        t = target
    return out


def test_same_seed_same_path_and_looking_changes_nothing():
    times = [0.066 * k for k in range(1, 150)]
    a = trace(noisy(5), times, query_dt=1.0)
    b = trace(noisy(5), times, query_dt=0.001)
    c = trace(noisy(6), times, query_dt=1.0)
    assert a == pytest.approx(b, abs=1e-9)
    assert max(abs(x - y) for x, y in zip(a, c)) > 0.1
    assert noisy(5).bot.noise_mm_s == noisy(5).bot.noise_mm_s


def test_time_never_goes_back():
    w = straight(start_s_mm=20.0)
    w.set_rotor(0.0, 5.0, 1)
    follow(w, 0.0, 2.0)
    s2 = w.advance_to(2.0)
    assert w.advance_to(1.0) == s2
    assert w.robot_state(0.5).t == 2.0
    # an input stamped in the past applies from the latest time on
    w.set_rotor(1.5, 5.0, -1)
    assert w.advance_to(2.0) == s2
    assert w.advance_to(2.5) < s2


def test_inputs_are_piecewise_constant_between_updates():
    # rotor off at t=1.0 published without anyone asking at 1.0: the world must have driven
    # up to exactly 1.0 with the old input first
    a = straight()
    a.set_magnet(0.0, (20.0, 0.0, 90.0), (-1.0, 0.0, 0.0))
    a.set_rotor(0.0, 5.0, 1)
    a.advance_to(0.5)
    a.set_rotor(1.0, 0.0, 1, on=False)
    s_a = a.advance_to(3.0)
    b = straight()
    b.set_magnet(0.0, (20.0, 0.0, 90.0), (-1.0, 0.0, 0.0))
    b.set_rotor(0.0, 5.0, 1)
    s_b_1 = b.advance_to(1.0)
    b.set_rotor(1.0, 0.0, 1, on=False)
    assert s_a == pytest.approx(b.advance_to(3.0), abs=1e-9)
    assert s_a == pytest.approx(s_b_1 + V_P * 0.1, abs=0.1)  # stops within ~tau_v of the input


def test_bus_telemetry_drives_forward_and_back():
    bus = Bus()
    w = World(WorldOptions(phantom="straight", start_s_mm=50.0, noise_mm_s=0.0, stall_rate_per_min=0.0), bus=bus)
    pose = magnet_pose(w, 0.0)
    bus.publish(topics.ARM, ArmTelemetry(t=0.0, measured_joints_rad=(0.0,) * 7, commanded_joints_rad=None,
                                         session_state="COMMANDING_ACTIVE", quality="GOOD",
                                         magnet_position_mm=tuple(pose[0]), magnet_spin_axis=tuple(pose[1])))
    bus.publish(topics.ROTOR, RotorTelemetry(t=0.0, frequency_hz=5.0, sign=1, on=True))
    s2 = w.advance_to(2.0)
    # the magnet stays where it was: the robot leaves it behind, slows (mismatch, backward pull)
    assert 12.0 < s2 - 50.0 < V_P * 2.0
    bus.publish(topics.ROTOR, RotorTelemetry(t=2.0, frequency_hz=5.0, sign=-1, on=True))
    s4 = w.advance_to(4.0)
    assert s4 < s2 - 10.0
    # rotor switched off: stays put (magnet beside, no flow)
    bus.publish(topics.ROTOR, RotorTelemetry(t=4.0, frequency_hz=5.0, sign=-1, on=False))
    s5 = w.advance_to(5.0)
    assert w.advance_to(7.0) == pytest.approx(s5, abs=1e-3)  # only the lag's tail
    # a world made later starts from the bus's latest values
    w2 = World(WorldOptions(phantom="straight", start_s_mm=50.0, noise_mm_s=0.0, stall_rate_per_min=0.0), bus=bus)
    assert w2.robot_state(7.0).frequency_hz == 0.0
    assert w2.robot_state(7.0).B_min_mT > 5.0
    w.close()
    bus.publish(topics.ROTOR, RotorTelemetry(t=7.0, frequency_hz=5.0, sign=1, on=True))
    assert w.advance_to(9.0) == pytest.approx(s5, abs=1e-3)  # unsubscribed: still off


def test_bad_telemetry_is_ignored():
    w = straight()
    w.set_rotor(0.0, 5.0, 1)
    w.set_rotor(0.1, math.nan, 1)
    w.set_rotor(0.1, 5.0, 0)
    w.set_magnet(0.1, (math.nan, 0.0, 0.0), (1.0, 0.0, 0.0))
    w.set_magnet(0.1, (0.0, 0.0, 90.0), (0.0, 0.0, 0.0))
    st = w.robot_state(1.0)
    assert st.frequency_hz == 5.0
    assert np.isfinite(st.s_mm)


def test_a_non_finite_magnet_report_changes_nothing():
    """NaN/inf anywhere in an arm report (time, position, axis) is rejected: the world goes on
    exactly as a world that never received it."""
    w, ref = straight(), straight()
    for world in (w, ref):
        world.set_magnet(0.0, (50.0, 0.0, 90.0), (1.0, 0.0, 0.0))
    for t, pos, axis in ((0.6, (50.0, math.inf, 90.0), (1.0, 0.0, 0.0)), (0.6, (10.0, 0.0, 90.0), (math.nan, 1.0, 0.0)),
                         (math.nan, (10.0, 0.0, 90.0), (1.0, 0.0, 0.0)), (0.6, (10.0, 0.0, 90.0), (0.0, -math.inf, 0.0))):
        w.set_magnet(t, pos, axis)
    got, want = w.robot_state(2.0), ref.robot_state(2.0)
    assert got == want and got.B_min_mT > 0.0 and got.s_mm != 20.0


def test_ends_are_walls():
    w = straight(start_s_mm=95.0)
    w.set_rotor(0.0, 5.0, 1)
    assert follow(w, 0.0, 3.0) == 100.0
    assert w.robot_state(3.0).v_mm_s == 0.0
    w.set_rotor(3.0, 5.0, -1)
    assert follow(w, 3.0, 20.0) == 0.0
    w.set_rotor(20.0, 5.0, 1)
    assert follow(w, 20.0, 20.5) > 0.0  # and it leaves the wall again


def test_long_idle_gaps_are_skipped_without_changing_the_path():
    def run(query_dt: float | None) -> float:
        w = World(WorldOptions(phantom="straight", start_s_mm=30.0, seed=2))
        w.set_magnet(0.0, (30.0, 0.0, 90.0), (-1.0, 0.0, 0.0))
        w.set_rotor(0.0, 5.0, 1)
        w.advance_to(1.0)
        w.set_rotor(1.0, 0.0, 1, on=False)
        if query_dt is not None:
            t = 1.0
            while t < 300.0:
                t += query_dt
                w.advance_to(t)
        w.set_rotor(300.0, 5.0, 1)
        return w.advance_to(301.0)

    assert run(None) == pytest.approx(run(0.05), abs=1e-9)
    assert run(None) > 30.0 + 10.0
