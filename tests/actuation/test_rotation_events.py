"""The event-driven rotation strategy: one command per milestone change, requests, legs, done."""

from __future__ import annotations

import numpy as np
import pytest
from structlog.testing import capture_logs

from vistad.errors import ConfigError
from vistad.plugins.actuation.rotation import RotationActuation
from vistad.twin.magnet import field_rotation_axis
from vistad.types import NavState, Sense

from .helpers import STANDOFF, Feed, make_ctx, make_twin, run_closed_loop


@pytest.fixture(scope="module")
def helix():
    return make_twin("helix", 5.0)


def rotation(twin, **opts):
    ctx, faults = make_ctx(twin)
    return RotationActuation(RotationActuation.Options(**opts), ctx)


def issued(logs):
    return [e for e in logs if e["event"] == "command_issued"]


def assert_field_about_tangent(twin, cmd, robot_mm):
    w = cmd.motor_sign * field_rotation_axis(np.asarray(robot_mm) - np.asarray(cmd.position_mm), np.asarray(cmd.spin_axis))
    np.testing.assert_allclose(w, twin.tangents[cmd.milestone], atol=1e-9)
    np.testing.assert_allclose(cmd.field_axis, twin.tangents[cmd.milestone], atol=1e-9)


def test_forward_pass_one_command_per_milestone_change(helix):
    act = rotation(helix, return_to_start=False)
    feed = Feed(helix)
    with capture_logs() as logs:
        cmds, s_end = run_closed_loop(act, feed)
    n = helix.n_milestones
    assert act.done and act.phase.value == "done"
    # start + one per index change 0 -> 1 -> ... -> n-1 (the last one stops rotation)
    assert len(cmds) == n
    assert [c.milestone for c in cmds] == list(range(n))
    assert [c.reason for c in cmds] == ["start"] + ["milestone"] * (n - 2) + ["done"]
    assert len(issued(logs)) == n
    assert [e["milestone"] for e in issued(logs)] == list(range(n))
    assert [c.seq for c in cmds] == list(range(1, n + 1))
    for c in cmds[:-1]:
        assert c.rotating and c.sense is Sense.FORWARD and c.frequency_hz == 5.0 and c.arm_move
        np.testing.assert_allclose(c.position_mm, helix.actuator_milestones[c.milestone].position_mm)
        np.testing.assert_allclose(c.spin_axis, helix.actuator_milestones[c.milestone].spin_axis)
        assert_field_about_tangent(helix, c, helix.milestones_mm[c.milestone])
    last = cmds[-1]
    assert not last.rotating and last.frequency_hz == 0.0 and not last.arm_move
    assert last.position_mm == cmds[-2].position_mm
    assert act.arm_movements == n - 1 == sum(c.arm_move for c in cmds)
    # after done, states produce nothing
    assert act.on_state(feed.at(s_end), feed.t) is None


def test_no_command_while_index_constant_and_fields_of_command(helix):
    act = rotation(helix)
    feed = Feed(helix)
    st = feed.at(1.0)
    first = act.request("start", st, 12.5)
    assert first.t_issued == 12.5 and first.frame_seq == st.seq and first.milestone == 0
    with capture_logs() as logs:
        for k in range(40):   # jitter inside milestone 0's cell (s < 2.5 mm)
            assert act.on_state(feed.at(0.5 + 1.5 * (k % 7) / 7), feed.t) is None
    assert issued(logs) == []
    st = feed.at(3.0)
    cmd = act.on_state(st, 99.0)
    assert cmd.milestone == 1 and cmd.frame_seq == st.seq and cmd.t_issued == 99.0 and cmd.seq == 2


def test_return_trip_turnaround_and_done(helix):
    act = rotation(helix)
    feed = Feed(helix)
    with capture_logs() as logs:
        cmds, s_end = run_closed_loop(act, feed)
    n = helix.n_milestones
    assert act.done and s_end < helix.milestone_s_mm[1] / 2
    assert len(cmds) == 1 + 2 * (n - 1) == len(issued(logs))
    turn = cmds[n - 1]
    assert turn.milestone == n - 1 and turn.reason == "turnaround" and turn.rotating and turn.sense is Sense.BACKWARD
    assert all(c.sense is Sense.FORWARD for c in cmds[: n - 1])
    assert all(c.sense is Sense.BACKWARD for c in cmds[n - 1 : -1])
    assert [c.milestone for c in cmds[n - 1 :]] == list(range(n - 1, -1, -1))
    assert cmds[-1].reason == "done" and not cmds[-1].rotating
    for c in cmds[:-1]:
        assert_field_about_tangent(helix, c, helix.milestones_mm[c.milestone])
    # start, every forward change (the turnaround included), every backward change but the
    # last (done keeps the pose)
    assert turn.arm_move
    assert act.arm_movements == 1 + (n - 1) + (n - 2) == sum(c.arm_move for c in cmds)


def test_pause_resume(helix):
    act = rotation(helix)
    feed = Feed(helix)
    act.request("start", feed.at(0.0), feed.t)
    c3 = act.on_state(feed.at(feed.s_of(3)), feed.t)
    moves = act.arm_movements
    p = act.request("pause", None, feed.t)
    assert not p.rotating and not p.arm_move and p.reason == "pause" and p.frequency_hz == 0.0
    assert p.position_mm == c3.position_mm and p.spin_axis == c3.spin_axis and p.milestone == 3
    assert act.arm_movements == moves
    # while paused: no commands, even when the robot drifts to other milestones
    for s in (feed.s_of(4), feed.s_of(5)):
        assert act.on_state(feed.at(s), feed.t) is None
    assert act.request("pause", None, feed.t) is None   # already paused
    r = act.request("resume", feed.at(feed.s_of(5)), feed.t)
    assert r.rotating and r.reason == "resume" and r.milestone == 5 and r.arm_move
    np.testing.assert_allclose(r.position_mm, helix.actuator_milestones[5].position_mm)
    assert act.on_state(feed.at(feed.s_of(5) + 0.3), feed.t) is None
    assert act.on_state(feed.at(feed.s_of(6)), feed.t).milestone == 6
    # resume while active (the daemon after a HOLD held the outputs) re-asserts the drive
    again = act.request("resume", None, feed.t)
    assert again.rotating and again.milestone == 6 and not again.arm_move and again.reason == "resume"


def test_reverse_flips_direction_and_goal(helix):
    act = rotation(helix)
    feed = Feed(helix)
    act.request("start", feed.at(0.0), feed.t)
    for i in (1, 2, 3, 4):
        act.on_state(feed.at(feed.s_of(i)), feed.t)
    rv = act.request("reverse", None, feed.t)
    assert rv.sense is Sense.BACKWARD and rv.rotating and rv.reason == "reverse" and act.goal == 0
    assert not rv.arm_move          # same milestone, same pose: only the spin sense changed
    c = act.on_state(feed.at(feed.s_of(3)), feed.t)
    assert c.milestone == 3 and c.sense is Sense.BACKWARD
    rv2 = act.request("reverse", None, feed.t)
    assert rv2.sense is Sense.FORWARD and act.goal == helix.n_milestones - 1
    # reverse while paused changes the plan; the command comes with resume
    act.request("pause", None, feed.t)
    assert act.request("reverse", None, feed.t) is None
    r = act.request("resume", None, feed.t)
    assert r.sense is Sense.BACKWARD and r.rotating
    for i in (2, 1):
        act.on_state(feed.at(feed.s_of(i)), feed.t)
    d = act.on_state(feed.at(0.0), feed.t)
    assert act.done and d.reason == "done" and not d.rotating


def test_stop_turns_rotation_off_for_good(helix):
    act = rotation(helix)
    feed = Feed(helix)
    act.request("start", feed.at(0.0), feed.t)
    act.on_state(feed.at(feed.s_of(1)), feed.t)
    st = act.request("stop", None, feed.t)
    assert not st.rotating and st.reason == "stop" and not st.arm_move
    assert not act.done and act.phase.value == "stopped"
    for i in (2, 3, 4):
        assert act.on_state(feed.at(feed.s_of(i)), feed.t) is None
    assert act.request("stop", None, feed.t) is None
    assert act.request("resume", None, feed.t) is None
    assert act.request("pause", None, feed.t) is None
    # an explicit new start plans a fresh trip from where the robot is
    again = act.request("start", None, feed.t)
    assert again.rotating and again.milestone == 4 and again.sense is Sense.FORWARD


def test_goal_at_run_time(helix):
    act = rotation(helix)
    feed = Feed(helix)
    act.request("start", feed.at(feed.s_of(2)), feed.t)
    g = act.request("goal", None, feed.t, goal=6)
    assert g.reason == "goal" and g.sense is Sense.FORWARD and act.goal == 6
    for i in (3, 4, 5):
        assert act.on_state(feed.at(feed.s_of(i)), feed.t).rotating
    d = act.on_state(feed.at(feed.s_of(6)), feed.t)
    assert act.done and d.milestone == 6 and not d.rotating and d.reason == "done"
    # a goal behind the robot: set now, applies at the next start, backward
    assert act.request("goal", None, feed.t, goal=1) is None
    s = act.request("start", feed.at(feed.s_of(6)), feed.t)
    assert s.sense is Sense.BACKWARD and act.goal == 1
    # overshooting the goal in the leg's sense still reaches it
    act.on_state(feed.at(feed.s_of(3)), feed.t)
    d = act.on_state(feed.at(feed.s_of(0)), feed.t)
    assert act.done and d.reason == "done"


@pytest.mark.parametrize("bad", [-1, 10_000, 2.5, True, None, "3"])
def test_invalid_goal_is_refused(helix, bad):
    act = rotation(helix)
    feed = Feed(helix)
    act.request("start", feed.at(0.0), feed.t)
    with capture_logs() as logs:
        assert act.request("goal", None, feed.t, goal=bad) is None
    assert [e["log_level"] for e in logs if e["event"] == "goal_refused"] == ["warning"]
    assert act.goal == helix.n_milestones - 1 and act.sense is Sense.FORWARD


def test_unknown_request_is_refused(helix):
    act = rotation(helix)
    with capture_logs() as logs:
        assert act.request("warp", None, 0.0) is None
    assert any(e["event"] == "request_refused" and e["request"] == "warp" for e in logs)


def test_uninitialized_stale_and_bad_states_make_no_events(helix):
    act = rotation(helix, max_state_age_s=0.5)
    feed = Feed(helix)
    assert act.request("start", None, 0.0) is None          # waits for a usable state
    assert act.on_state(feed.at(0.0, milestone=None), feed.t) is None
    assert act.on_state(feed.at(0.0, stale_age_s=0.8), feed.t) is None
    first = act.on_state(feed.at(0.0), feed.t)
    assert first.reason == "start" and first.milestone == 0
    assert act.on_state(feed.at(feed.s_of(3), stale_age_s=2.0), feed.t) is None   # stale: no event
    nan = NavState(999, feed.t, 3, float("nan"), (float("nan"),) * 3, (1.0, 0.0, 0.0))
    assert act.on_state(nan, feed.t) is None
    out_of_range = feed.at(0.0, milestone=helix.n_milestones)
    assert act.on_state(out_of_range, feed.t) is None
    c = act.on_state(feed.at(feed.s_of(3), stale_age_s=0.2), feed.t)
    assert c.milestone == 3 and act.arm_movements == 2


def test_twin_without_actuator_milestones_uses_standoff():
    twin = make_twin("sinusoid", 5.0, actuators=False)
    act = rotation(twin)
    assert len(act.actuator_milestones) == twin.n_milestones
    feed = Feed(twin)
    c = act.request("start", feed.at(feed.s_of(4)), feed.t)
    np.testing.assert_allclose(c.position_mm, twin.milestones_mm[4] + STANDOFF)
    assert_field_about_tangent(twin, c, twin.milestones_mm[4])


def test_no_twin_is_a_config_error():
    ctx, _ = make_ctx(None)
    with pytest.raises(ConfigError, match="needs a twin"):
        RotationActuation(RotationActuation.Options(), ctx)


def test_bad_standoff_direction_is_rejected():
    with pytest.raises(ValueError, match="standoff_direction"):
        RotationActuation.Options(standoff_direction=(0.0, 0.0))
