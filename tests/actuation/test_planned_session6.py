"""rev16c review findings (F1, F3-F6): each test fails on the branch before its fix."""
from __future__ import annotations

import numpy as np
import pytest

from tests.actuation.helpers import Feed, make_ctx, make_twin
from tests.actuation.test_planned_session5 import _push_back, _straight_planned
from vistad.types import FaultLevel


# -- F1: the daemon's AUTOMATIC resume (Daemon.clear -> request("resume")) keeps the leg's record --
def _pushed_back_with_blips(act, feed, s0=95.0, speed=-5.0, every_s=3.0, t_max=19.0):
    """Pushed back at ``speed`` from s0; every ``every_s`` an auto-clearing HOLD (a stale
    detection) went away and the daemon resumed: (s at the end, arm moves)."""
    s = s0
    act.request("start", feed.at(s), feed.t)
    t0, moves, next_blip = feed.t, 0, feed.t + every_s
    while feed.t - t0 < t_max and act.phase.value == "active":
        s = max(0.0, s + speed / feed.fps)
        st = feed.at(s)
        if feed.t >= next_blip:
            next_blip = feed.t + every_s
            c = act.request("resume", st, st.t)
        else:
            c = act.on_state(st, st.t)
        if c is not None and c.arm_move:
            moves += 1
    return s, moves


@pytest.mark.parametrize("max_attempts", [3, 1000])
def test_planned_holds_a_pushed_back_robot_despite_automatic_resumes(tmp_path, max_attempts):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=max_attempts, max_setback_mm=30.0)
    s, moves = _pushed_back_with_blips(act, Feed(tw))
    holds = [f.reason for f in faults if f.level is FaultLevel.HOLD]
    assert holds, f"lost {95.0 - s:.0f} mm with {moves} arm moves chasing it and no HOLD"
    assert s >= 95.0 - 31.0, f"held only at s = {s:.1f}"
    if max_attempts == 1000:      # only the setback rule can hold it
        assert any("pushed back" in h for h in holds) and act.max_setback_mm > 29.0, holds


def test_margin_holds_a_pushed_back_robot_despite_automatic_resumes():
    from vistad.plugins.actuation.margin import MarginActuation

    tw = make_twin("straight", 5.0)
    ctx, faults = make_ctx(tw)
    act = MarginActuation(MarginActuation.Options(max_attempts=1000, max_setback_mm=15.0), ctx)
    s, _ = _pushed_back_with_blips(act, Feed(tw))
    holds = [f.reason for f in faults if f.level is FaultLevel.HOLD and "pushed back" in f.reason]
    assert holds and s >= 95.0 - 16.0, (s, holds)


def test_margin_stall_attempts_survive_automatic_resumes():
    """A robot that never moves, with an automatic resume every 3 s (window 2 s): the stall
    episode's attempts are not wiped by each resume, so max_attempts still HOLDs it."""
    from vistad.plugins.actuation.margin import MarginActuation

    tw = make_twin("straight", 5.0)
    ctx, faults = make_ctx(tw)
    act = MarginActuation(MarginActuation.Options(max_attempts=3, max_setback_mm=1000.0, stall_window_s=2.0), ctx)
    s, _ = _pushed_back_with_blips(act, Feed(tw), s0=50.0, speed=0.0, every_s=3.0, t_max=40.0)
    holds = [f.reason for f in faults if f.level is FaultLevel.HOLD]
    assert holds and "stalled" in holds[0], holds


def test_the_operators_resume_after_a_setback_hold_still_counts_afresh_after_automatic_ones(tmp_path):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=10.0)
    feed = Feed(tw)
    s, _ = _push_back(act, feed)
    assert act.phase.value == "paused"
    n = len(faults)
    act.request("resume", feed.at(s), feed.t)       # the operator's: the strategy's own HOLD
    for k in range(60):
        c = act.on_state(feed.at(s), feed.t)
        if k == 30:
            act.request("resume", feed.at(s), feed.t)   # then an automatic one: no setback either
    assert act.phase.value == "active"
    assert not [f for f in faults[n:] if f.level is FaultLevel.HOLD]


# -- F3: the setback counts from a filtered s: one outlier frame is neither a farthest point nor a setback --
@pytest.mark.parametrize("outlier", [85.0, 15.0])
def test_one_outlier_frame_is_not_a_setback(tmp_path, outlier):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=30.0)
    feed = Feed(tw)
    act.request("start", feed.at(50.0), feed.t)
    for _ in range(30):
        act.on_state(feed.at(50.0), feed.t)
    act.on_state(feed.at(outlier), feed.t)        # one bad frame, 35 mm ahead or behind
    for k in range(30):
        act.on_state(feed.at(50.0 + 0.05 * k), feed.t)
    assert not [f.reason for f in faults if f.level is FaultLevel.HOLD and "pushed back" in f.reason]
    assert act.max_setback_mm < 5.0


def test_uncertain_states_ahead_do_not_set_the_farthest_point(tmp_path):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=30.0)
    feed = Feed(tw)
    act.request("start", feed.at(50.0), feed.t)
    for _ in range(30):
        act.on_state(feed.at(50.0), feed.t)
    for _ in range(15):                            # half a second of unsure states far ahead
        act.on_state(feed.at(90.0, uncertain=True), feed.t)
    for _ in range(30):
        act.on_state(feed.at(50.0), feed.t)
    assert not [f.reason for f in faults if f.level is FaultLevel.HOLD and "pushed back" in f.reason]


# -- F5 / F6: _reroute re-checks the re-picked target; its stall window without telemetry ------
def _mid_route(tmp_path, *sets):
    """The shipped sinusoid planned actuation (its route limits), driving with the robot near
    the start and no arm telemetry: (act, faults, feed, state)."""
    from tests.actuation.test_planned_session5 import _sinusoid

    cfg, ctx, faults, act = _sinusoid(*sets)
    feed = Feed(ctx.twin)
    act.request("start", feed.at(5.0), feed.t)
    for _ in range(5):
        act.on_state(feed.at(5.0), feed.t)
    assert act.last_command is not None and act.phase.value == "active", [f.reason for f in faults]
    return act, faults, feed, feed.at(5.0)


def test_a_reroute_whose_repicked_pose_is_still_outside_the_band_is_a_clear_planned_hold(tmp_path, monkeypatch):
    from vistad.plugins.actuation.base import Target
    from vistad.types import Sense

    act, faults, feed, st = _mid_route(tmp_path)
    lim = act._limits
    robot = np.asarray(st.position_mm, dtype=float)
    last = act.last_command
    # the same pose again (the keep window / hysteresis re-picks it), now too far from the robot
    P = robot + (np.asarray(last.position_mm) - robot) / np.linalg.norm(np.asarray(last.position_mm) - robot) * (lim.max_distance_mm + 20.0)
    bad = Target(P, np.asarray(last.spin_axis), np.asarray(last.field_axis), last.motor_sign)
    monkeypatch.setattr(act, "_pose", lambda *a, **k: bad)
    act._route_final = (bad, Sense.FORWARD, True, "milestone")
    n = len(faults)
    c = act._reroute(st, st.t, "test: the robot moved")
    assert c is None or not c.arm_move, c
    holds = [f for f in faults[n:] if f.level is FaultLevel.HOLD]
    assert holds and holds[0].source == "actuation.planned" and "outside" in holds[0].reason, [f.reason for f in faults[n:]]
    assert act.phase.value == "paused"


def test_a_rerouted_straight_move_without_telemetry_starts_the_stall_window_after_the_transit(tmp_path, monkeypatch):
    from vistad.plugins.actuation.base import Target
    from vistad.types import Sense

    act, faults, feed, st = _mid_route(tmp_path, "actuation.planned.transit_mm_s=10.0", "actuation.planned.transit_settle_s=0.5")
    assert act._measured() is None
    last = act.last_command
    robot = np.asarray(st.position_mm, dtype=float)
    d0 = np.asarray(last.position_mm) - robot
    # 20 mm along the band's circle about the robot: a straight move, inside the band
    side = np.cross(d0, [0.0, 0.0, 1.0]) if abs(d0[2]) < 0.9 * np.linalg.norm(d0) else np.cross(d0, [1.0, 0.0, 0.0])
    side = side / np.linalg.norm(side)
    P = robot + np.linalg.norm(d0) * (np.cos(0.2) * d0 / np.linalg.norm(d0) + np.sin(0.2) * side)
    move_mm = float(np.linalg.norm(P - np.asarray(last.position_mm)))
    tgt = Target(P, np.asarray(last.spin_axis), np.asarray(last.field_axis), last.motor_sign)
    act._route_final = (tgt, Sense.FORWARD, True, "milestone")
    c = act._reroute(st, st.t, "test: the robot moved")
    assert c is not None and c.arm_move and np.allclose(c.position_mm, P), c
    assert act._window_from >= st.t + move_mm / 10.0 + 0.5 - 1e-6, (act._window_from - st.t, move_mm)


# -- F4: max_setback_mm has a maximum (a huge value would switch the rule off without a word) --
@pytest.mark.parametrize("value", [61.0, 1e300])
def test_a_max_setback_mm_above_its_maximum_is_refused_naming_the_key(value):
    from tests.actuation.test_planned_session5 import REPO, _effective
    from vistad.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        cfg, ctx, faults = _effective(["etc/examples/flow.toml"], ['actuation.use="planned"',
                                      f'actuation.planned.plan="{REPO}/etc/phantoms/flow/plan.json"',
                                      f"actuation.planned.max_setback_mm={value!r}"])
        cfg.selection("actuation").create(ctx)
    msg = str(e.value)
    assert "\n" not in msg and "max_setback_mm" in msg and "60" in msg, msg
