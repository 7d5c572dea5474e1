"""Regression tests for the rev16 safety review of ``planned`` (/work/notes/rev16.md, F1-F7).

Helix plan as shipped; a simulated arm is its telemetry (``ARM`` on the bus)."""
from pathlib import Path

import numpy as np
import pytest

from tests.actuation.helpers import Feed
from vistad import bus as topics
from vistad.types import ArmTelemetry, FaultLevel

REPO = Path(__file__).resolve().parents[2]


def _effective(files, sets=()):
    from vistad.bus import Bus
    from vistad.clock import ManualClock
    from vistad.config import load_layered
    from vistad.loop.pipeline import make_context

    faults = []
    cfg = load_layered([REPO / f for f in files], list(sets))
    return cfg, make_context(cfg, ManualClock(), Bus(), faults.append, {}), faults


def _telemetry(P, W=(0.0, 0.0, 1.0)):
    return ArmTelemetry(0.0, (0.0,) * 7, None, "COMMANDING_ACTIVE", "GOOD", magnet_position_mm=tuple(map(float, P)),
                        magnet_spin_axis=tuple(map(float, W)))


def _helix(*sets):
    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        *sets])
    return ctx, faults, cfg.selection("actuation").create(ctx)


# -- F1: every move is planned from where the arm IS ---------------------------------------------
@pytest.mark.parametrize("how", ["goal", "resume", "reverse"])
def test_a_request_during_a_routed_approach_continues_the_route_from_where_the_arm_is(how):
    ctx, faults, act = _helix("safety.max_step_mm=150.0")
    lim = act._limits
    start = np.asarray(act._start_pose_mm, float)
    ctx.bus.publish(topics.ARM, _telemetry(start))     # the arm is still at its start posture
    feed = Feed(ctx.twin)
    first = act.request("start", feed.at(0.0), feed.t)
    assert first is not None and first.reason == "route" and not first.rotating
    robot = np.asarray(ctx.twin.point_at(0.0), float)
    act.on_state(feed.at(0.0), feed.t)
    if how == "goal":
        c = act.request("goal", feed.at(0.0), feed.t, goal=ctx.twin.n_milestones - 1)
    elif how == "reverse":
        act._leg_sense = act._leg_sense or act.sense
        c = act.request("reverse", feed.at(0.0), feed.t)
    else:
        c = act.request("resume", feed.at(0.0), feed.t)   # after a HOLD elsewhere: the arm braked at its start
    if c is None:
        assert how == "reverse"
        return
    bad = lim.segment_problem(start, np.asarray(c.position_mm, float), robot, check_step=False)
    assert bad is None, f"{how}: {c.reason} sends the arm from where it is straight to {np.round(c.position_mm, 1).tolist()}: {bad}"
    assert not c.rotating


def test_resume_after_the_waypoint_timeout_routes_from_where_the_arm_is():
    ctx, faults, act = _helix("safety.max_step_mm=150.0")
    lim = act._limits
    start = np.asarray(act._start_pose_mm, float)
    ctx.bus.publish(topics.ARM, _telemetry(start))     # the arm never leaves its start
    feed = Feed(ctx.twin)
    act.request("start", feed.at(0.0), feed.t)
    for _ in range(30 * 12):
        act.on_state(feed.at(0.0), feed.t)
    assert faults and "did not reach the waypoint" in faults[-1].reason
    c = act.request("resume", feed.at(0.0), feed.t)
    assert c is not None and not c.rotating
    robot = np.asarray(ctx.twin.point_at(0.0), float)
    assert lim.segment_problem(start, np.asarray(c.position_mm, float), robot, check_step=False) is None


# -- F7: a HOLD part-way along the approach route can be resumed ---------------------------------
def test_resume_after_a_hold_at_the_first_waypoint_continues_the_route():
    ctx, faults, act = _helix()       # the shipped max_step_mm (60)
    ctx.bus.publish(topics.ARM, _telemetry(act._start_pose_mm))
    feed = Feed(ctx.twin)
    first = act.request("start", feed.at(0.0), feed.t)
    assert first is not None and first.reason == "route"
    ctx.bus.publish(topics.ARM, _telemetry(first.position_mm))    # the arm got to waypoint 1; then a HOLD elsewhere
    robot = np.asarray(ctx.twin.point_at(0.0), float)
    for attempt in range(3):
        c = act.request("resume", feed.at(0.0), feed.t)
        holds = [f.reason for f in faults if f.level is FaultLevel.HOLD]
        assert c is not None and not holds, f"resume {attempt + 1}: {holds[-1] if holds else 'no command'}"
        assert act._limits.segment_problem(np.asarray(first.position_mm), np.asarray(c.position_mm), robot, check_step=False) is None
