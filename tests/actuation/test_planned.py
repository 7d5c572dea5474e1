"""The planned strategy: the arm moves only when the robot leaves its pose's stretch (with
hysteresis); milestones, legs, the stall margin and the return trip are margin's."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.errors import ConfigError
from vistad.plugins.actuation.planned import PlannedActuation
from vistad.safety import CommandValidator, SafetyOptions
from vistad.twin.magnet import field_rotation_axis
from vistad.twin.plan import PlanOptions, plan_twin

from .helpers import Feed, make_ctx, make_twin, run_closed_loop


@pytest.fixture(scope="module")
def arc():
    twin = make_twin("arc", 5.0)
    plan = plan_twin(twin, PlanOptions(max_move_mm=150.0, overlap_mm=6.0))
    return twin, plan


def planned(twin, plan, tmp_path, **opts):
    path = tmp_path / "plan.json"
    plan.save(path)
    ctx, faults = make_ctx(twin)
    return PlannedActuation(PlannedActuation.Options(plan=str(path), **opts), ctx), faults


def test_arm_moves_once_per_stretch_forward_and_back(arc, tmp_path):
    twin, plan = arc
    act, faults = planned(twin, plan, tmp_path)
    cmds, s = run_closed_loop(act, Feed(twin))
    assert act.done and not faults
    n = len(plan.poses)
    assert act.arm_movements == 2 * n - 1, [(c.reason, c.arm_move) for c in cmds]
    assert act.arm_movements < 2 * twin.n_milestones - 1
    # milestone changes still command (legs, goal) but never move the arm
    assert any(c.reason == "milestone" and not c.arm_move for c in cmds)
    assert sum(c.arm_move for c in cmds if c.reason == "stretch") >= 1


def test_every_command_passes_the_safety_validator_and_aims_at_the_tangent(arc, tmp_path):
    twin, plan = arc
    act, _ = planned(twin, plan, tmp_path)
    feed = Feed(twin)
    validator = CommandValidator(SafetyOptions(max_step_mm=150.0).around_twin(twin))
    s = 0.0
    st = feed.at(s)
    cmds = [act.request("start", st, st.t)]
    while not act.done and feed.t < 200:
        last = act.last_command
        if last.rotating:
            s = min(twin.length_mm, max(0.0, s + int(last.sense) * 8.2 / feed.fps))
        st = feed.at(s)
        c = act.on_state(st, st.t)
        if c is not None:
            validator.validate(c, st)       # raises SafetyError on a bad command
            cmds.append(c)
        # the field at the robot from the commanded pose stays within the plan's tolerance
        if last.rotating:
            w = last.motor_sign * field_rotation_axis(np.asarray(st.position_mm) - np.asarray(last.position_mm), np.asarray(last.spin_axis))
            ang = np.degrees(np.arccos(np.clip(float(w @ np.asarray(st.tangent)), -1, 1)))
            assert ang <= PlanOptions().tolerance_deg + 3.0   # + the hysteresis band and 0.5 mm tangent differencing
    assert act.done


def test_hysteresis_no_chatter_at_a_switch_point(arc, tmp_path):
    twin, plan = arc
    if len(plan.poses) < 2:
        pytest.skip("one pose covers the arc")
    act, _ = planned(twin, plan, tmp_path)
    feed = Feed(twin)
    sw, h = plan.switch_s_mm[0], plan.hysteresis_mm
    act.request("start", feed.at(sw - 3 * h), feed.t)
    moves0 = act.arm_movements
    for k in range(60):   # jitter +-0.8 h around the switch point
        act.on_state(feed.at(sw + 0.8 * h * (1 if k % 2 else -1)), feed.t)
    assert act.arm_movements == moves0
    act.on_state(feed.at(sw + 1.2 * h), feed.t)
    assert act.arm_movements == moves0 + 1


def test_stall_shifts_25_mm_from_the_planned_pose(arc, tmp_path):
    twin, plan = arc
    act, faults = planned(twin, plan, tmp_path, stall_window_s=1.0)
    feed = Feed(twin)
    st = feed.at(5.0)
    first = act.request("start", st, st.t)
    shift = None
    for _ in range(90):   # stuck at s = 5 mm for 3 s
        c = act.on_state(feed.at(5.0), feed.t)
        if c is not None and c.reason == "stall_margin":
            shift = c
            break
    assert shift is not None and shift.arm_move
    d = np.asarray(shift.position_mm) - np.asarray(first.position_mm)
    assert np.linalg.norm(d) == pytest.approx(25.0, abs=1e-6)
    assert float(d @ np.asarray(twin.tangent_at(5.0))) == pytest.approx(25.0, abs=1e-6)


def test_a_plan_for_another_twin_is_a_config_error(arc, tmp_path):
    twin, plan = arc
    path = tmp_path / "plan.json"
    plan.save(path)
    ctx, _ = make_ctx(make_twin("straight", 5.0))
    with pytest.raises(ConfigError, match="twin_id"):
        PlannedActuation(PlannedActuation.Options(plan=str(path)), ctx)


def test_plans_at_start_up_without_a_plan_file():
    twin = make_twin("straight", 5.0)
    ctx, _ = make_ctx(twin)
    act = PlannedActuation(PlannedActuation.Options(), ctx)
    # a fixed magnet sees the robot pass: distance band and axis tilt limit a stretch (~60 mm axial)
    assert 2 <= len(act.plan.poses) <= 3 and act.plan.min_retention >= 0.95


def test_rotation_pauses_while_the_arm_travels_between_poses(arc, tmp_path):
    twin, plan = arc
    if len(plan.poses) < 2:
        pytest.skip("one pose covers the arc")
    act, _ = planned(twin, plan, tmp_path, transit_pause=True)
    feed = Feed(twin)
    sw, h = plan.switch_s_mm[0], plan.hysteresis_mm
    act.request("start", feed.at(sw - 2 * h), feed.t)
    move = act.on_state(feed.at(sw + 1.5 * h), feed.t)
    assert move is not None and move.arm_move and not move.rotating and move.reason == "stretch"
    d = float(np.linalg.norm(np.asarray(move.position_mm) - np.asarray(act.plan.poses[0].position_mm)))
    t_move = feed.t
    resumed = None
    while feed.t < t_move + d / 50.0 + 10.0:
        c = act.on_state(feed.at(sw + 1.5 * h), feed.t)
        if c is not None:
            resumed = c
            break
    assert resumed is not None and resumed.rotating and not resumed.arm_move
    assert resumed.reason in ("transit_done", "milestone")   # a milestone passed meanwhile: its event
    assert feed.t >= t_move + d / 50.0   # not before the arm can have arrived
    assert act.transits == 1 and act.arm_movements == 2


def test_no_stall_is_declared_while_the_arm_travels_between_poses(arc, tmp_path):
    """The robot makes no progress while the arm travels to the next pose (the field on the way
    is nobody's): the stall window starts only once the arm can have arrived, then runs as usual."""
    twin, plan = arc
    if len(plan.poses) < 2:
        pytest.skip("one pose covers the arc")
    act, faults = planned(twin, plan, tmp_path, stall_window_s=1.0, transit_mm_s=10.0, transit_settle_s=0.0)
    feed = Feed(twin)
    sw, h = plan.switch_s_mm[0], plan.hysteresis_mm
    s = sw - 8.0
    act.request("start", feed.at(s), feed.t)
    for _ in range(int(0.9 * feed.fps)):   # driving toward the switch point (8 mm/s): progress
        s += 8.0 / feed.fps
        assert act.on_state(feed.at(s), feed.t) is None or act.last_command.reason != "stall_margin"
    s = sw + 1.5 * h
    move = act.on_state(feed.at(s), feed.t)
    assert move is not None and move.reason == "stretch" and move.arm_move and move.rotating
    t_move = feed.t
    d = float(np.linalg.norm(np.asarray(move.position_mm) - np.asarray(plan.poses[0].position_mm)))
    transit = d / 10.0
    assert transit > 2.0   # much longer than the stall window
    stall_t = None
    while feed.t < t_move + transit + 3.0:   # the robot stays put: in transit, then stuck
        c = act.on_state(feed.at(s), feed.t)
        if c is not None and c.reason == "stall_margin":
            stall_t = feed.t
            break
    assert stall_t is not None, "a robot stuck after the arm arrived is a stall"
    assert stall_t >= t_move + transit + 1.0 - 1e-9   # arrival + one full window, not during the transit
    assert stall_t <= t_move + transit + 1.0 + 3.0 / feed.fps
    assert act.transits == 1 and not faults


def test_a_robot_set_back_during_the_transit_does_not_send_the_arm_back(arc, tmp_path):
    """The field on the way is nobody's: a robot set back out of the new pose's range while the
    arm travels keeps the new pose until keep_after_transit_s after the arrival; a robot still
    behind after that sends the arm back (the rule that catches a robot really pushed back)."""
    twin, plan = arc
    if len(plan.poses) < 2:
        pytest.skip("one pose covers the arc")
    # max_setback_mm out of reach: this is about the keep rule, not the setback HOLD
    act, _ = planned(twin, plan, tmp_path, transit_mm_s=20.0, transit_settle_s=0.0, keep_after_transit_s=1.0, max_setback_mm=1000.0)
    feed = Feed(twin)
    sw, h = plan.switch_s_mm[0], plan.hysteresis_mm
    act.request("start", feed.at(sw - 2 * h), feed.t)
    move = act.on_state(feed.at(sw + 1.5 * h), feed.t)
    assert move is not None and move.reason == "stretch" and act.stats()["pose"] == 1
    t_move = feed.t
    d = float(np.linalg.norm(np.asarray(move.position_mm) - np.asarray(plan.poses[0].position_mm)))
    a = float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(move.spin_axis, plan.poses[0].spin_axis)))))))
    keep_until = t_move + max(d / 20.0, a / 30.0) + 1.0
    behind = plan.poses[1].feasible_from_mm - 1.0          # out of the new pose's range
    back = None
    while feed.t < keep_until + 1.0:
        c = act.on_state(feed.at(behind), feed.t)
        if c is not None and c.reason == "stretch":
            back = (feed.t, c)
            break
    assert back is not None, "a robot still behind after the arrival sends the arm back"
    assert back[0] >= keep_until - 1e-9 and act.stats()["pose"] == 0
    assert act.arm_movements == 3   # start, forward, back: nothing in between
