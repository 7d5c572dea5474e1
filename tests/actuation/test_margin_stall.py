"""The margin strategy: stall -> 25 mm shift along t_i * sense, release on progress, HOLD after N."""

from __future__ import annotations

import numpy as np
import pytest
from structlog.testing import capture_logs

from vistad.plugins.actuation.margin import MarginActuation
from vistad.twin.magnet import field_rotation_axis, mismatch_deg
from vistad.types import FaultLevel, Sense

from .helpers import Feed, make_ctx, make_twin, run_closed_loop


@pytest.fixture(scope="module")
def straight():
    return make_twin("straight", 5.0)


@pytest.fixture(scope="module")
def helix():
    return make_twin("helix", 5.0)


def margin(twin, **opts):
    ctx, faults = make_ctx(twin)
    return MarginActuation(MarginActuation.Options(**opts), ctx), faults


def drive_to(act, feed, s_target, speed=8.2):
    """Start at s = 0 and drive forward to s_target; returns the commands."""
    cmds = [act.request("start", feed.at(0.0), feed.t)]
    s = 0.0
    while s < s_target:
        s = min(s_target, s + speed / feed.fps)
        c = act.on_state(feed.at(s), feed.t)
        if c is not None:
            cmds.append(c)
    return cmds


def hold_still(act, feed, s, seconds):
    out = []
    for _ in range(int(round(seconds * feed.fps))):
        st = feed.at(s)
        c = act.on_state(st, st.t)
        if c is not None:
            out.append((c, st))
    return out


def test_stall_gives_exactly_one_shift_along_tangent_with_recomputed_axis(straight):
    act, faults = margin(straight)
    feed = Feed(straight)
    s_stuck = 16.0                       # inside milestone 3's cell (12.5..17.5 mm)
    drive_to(act, feed, s_stuck)
    t_stop = feed.t
    with capture_logs() as logs:
        got = hold_still(act, feed, s_stuck, 3.5)    # ends before the shift's own window does
    assert len(got) == 1
    cmd, st = got[0]
    base = straight.actuator_milestones[3]
    t3 = straight.tangents[3]
    assert cmd.reason == "stall_margin" and cmd.milestone == 3 and cmd.rotating and cmd.arm_move
    assert cmd.margin_mm == 25.0 and cmd.sense is Sense.FORWARD
    np.testing.assert_allclose(cmd.position_mm, base.position_mm + 25.0 * t3, atol=1e-9)
    # the spin axis is recomputed so the field AT THE ROBOT still rotates about t_i ...
    rel = np.asarray(st.position_mm) - np.asarray(cmd.position_mm)
    np.testing.assert_allclose(cmd.motor_sign * field_rotation_axis(rel, np.asarray(cmd.spin_axis)), t3, atol=1e-9)
    # ... which matters: the unshifted spin axis would be off by ~1.5 atan(25/90) (PHYSICS 1.3)
    assert 18.0 < mismatch_deg(field_rotation_axis(rel, base.spin_axis), t3) < 28.0
    assert cmd.field_axis == tuple(t3)
    # the stall is seen one window (2 s) after the robot stopped, less the time its last 1 mm took
    assert t_stop + 2.0 - 1.0 / 8.2 - 0.1 <= st.t <= t_stop + 2.0
    assert sum(e["event"] == "stall_detected" for e in logs) == 1
    st = act.stats()
    assert (st["margin_shifts"], st["stalls"], st["failed_attempts"]) == (1, 1, 0)
    assert st["arm_movements"] == act.arm_movements == 5      # start, milestones 1-3, the shift
    assert faults == []


def test_release_when_progress_resumes_within_the_cell(straight):
    act, _ = margin(straight)
    feed = Feed(straight)
    drive_to(act, feed, 13.0)
    got = hold_still(act, feed, 13.0, 2.5)
    assert [c.reason for c, _ in got] == ["stall_margin"]
    t_shift = got[0][1].t
    # the shifted magnet gets it going slowly: 1.2 mm/s, 2.4 mm over the window, same cell
    s, out = 13.0, []
    while feed.t < t_shift + 2.5:
        s += 1.2 / feed.fps
        c = act.on_state(feed.at(s), feed.t)
        if c is not None:
            out.append(c)
    assert [c.reason for c in out] == ["margin_released"]
    rel = out[0]
    assert rel.margin_mm == 0.0 and rel.arm_move and rel.milestone == 3
    np.testing.assert_allclose(rel.position_mm, straight.actuator_milestones[3].position_mm)
    np.testing.assert_allclose(rel.spin_axis, straight.actuator_milestones[3].spin_axis)
    assert act.stats()["failed_attempts"] == 0 and act.stats()["margin_shifts"] == 1


def test_release_when_the_milestone_advances(straight):
    act, _ = margin(straight)
    feed = Feed(straight)
    drive_to(act, feed, 16.0)
    assert [c.reason for c, _ in hold_still(act, feed, 16.0, 2.5)] == ["stall_margin"]
    with capture_logs() as logs:
        c = act.on_state(feed.at(18.0), feed.t)     # into milestone 4's cell
    assert c.reason == "margin_released" and c.milestone == 4 and c.margin_mm == 0.0 and c.rotating
    np.testing.assert_allclose(c.position_mm, straight.actuator_milestones[4].position_mm)
    assert len([e for e in logs if e["event"] == "command_issued"]) == 1
    # and the episode is over: moving on normally makes plain milestone commands
    s, reasons = 18.0, []
    while s < 31.0:
        s += 8.2 / feed.fps
        c = act.on_state(feed.at(s), feed.t)
        if c is not None:
            reasons.append(c.reason)
    assert reasons == ["milestone", "milestone"]   # 5, 6


def test_hold_fault_after_max_attempts(straight):
    act, faults = margin(straight, max_attempts=3)
    feed = Feed(straight)
    drive_to(act, feed, 16.0)
    got = hold_still(act, feed, 16.0, 20.0)
    reasons = [c.reason for c, _ in got]
    assert reasons == ["stall_margin", "margin_retry", "stall_margin", "margin_retry", "stall_margin", "stalled"]
    shift_pose = got[-2][0]
    assert len(faults) == 1
    f = faults[0]
    assert f.level is FaultLevel.HOLD and f.source == "actuation.margin"
    assert f.reason == "stalled: no progress after 3 margin attempts at milestone 3"
    assert f.t == got[-1][1].t
    stop = got[-1][0]
    assert not stop.rotating and not stop.arm_move and stop.position_mm == shift_pose.position_mm
    st = act.stats()
    assert (st["stalls"], st["margin_shifts"], st["failed_attempts"]) == (1, 3, 3)
    assert act.phase.value == "paused" and not act.done
    assert hold_still(act, feed, 16.0, 5.0) == []        # held: nothing more
    r = act.request("resume", None, feed.t)
    assert r.rotating and r.margin_mm == 0.0 and r.arm_move
    np.testing.assert_allclose(r.position_mm, straight.actuator_milestones[3].position_mm)


def test_backward_stall_shifts_backward(straight):
    act, _ = margin(straight)
    feed = Feed(straight)
    drive_to(act, feed, 40.0)
    act.request("reverse", None, feed.t)
    got = hold_still(act, feed, 40.0, 2.5)
    assert [c.reason for c, _ in got] == ["stall_margin"]
    c = got[0][0]
    assert c.sense is Sense.BACKWARD and c.milestone == 8
    np.testing.assert_allclose(c.position_mm, straight.actuator_milestones[8].position_mm - 25.0 * straight.tangents[8], atol=1e-9)
    rel = np.asarray(got[0][1].position_mm) - np.asarray(c.position_mm)
    np.testing.assert_allclose(c.motor_sign * field_rotation_axis(rel, np.asarray(c.spin_axis)), straight.tangents[8], atol=1e-9)


def test_no_stall_while_paused_or_when_moving(helix):
    act, faults = margin(helix)
    cmds, _ = run_closed_loop(act, Feed(helix))
    assert act.done and act.stats()["stalls"] == 0 and faults == []
    assert all(c.margin_mm == 0.0 for c in cmds)
    act2, _ = margin(helix)
    feed = Feed(helix)
    drive_to(act2, feed, 16.0)
    act2.request("pause", None, feed.t)
    assert hold_still(act2, feed, 16.0, 10.0) == []
    assert act2.stats()["stalls"] == 0
    # after resume the window starts afresh: no shift before a full window
    act2.request("resume", None, feed.t)
    assert hold_still(act2, feed, 16.0, 1.9) == []
    assert [c.reason for c, _ in hold_still(act2, feed, 16.0, 0.3)] == ["stall_margin"]


def test_shift_on_the_helix_keeps_the_field_about_the_tangent(helix):
    act, _ = margin(helix)
    feed = Feed(helix)
    s_stuck = float(helix.milestone_s_mm[20]) + 1.0
    drive_to(act, feed, s_stuck)
    (c, st), = hold_still(act, feed, s_stuck, 2.5)
    t20 = helix.tangents[20]
    np.testing.assert_allclose(c.position_mm, helix.actuator_milestones[20].position_mm + 25.0 * t20, atol=1e-9)
    rel = np.asarray(st.position_mm) - np.asarray(c.position_mm)
    np.testing.assert_allclose(c.motor_sign * field_rotation_axis(rel, np.asarray(c.spin_axis)), t20, atol=1e-9)
    # the arm is not asked to flip the motor axis over
    assert float(np.dot(c.spin_axis, helix.actuator_milestones[20].spin_axis)) > 0.5
