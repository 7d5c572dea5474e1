"""``planned``: the robot moves while the arm is on a routed way (the sinusoid regression after
rev16), a robot that loses ground in a leg, the stall shift's bound.

The sinusoid bench (seeds 0, 1, 4, 6, 8, 9) held mid-run with ``waypoint [7.4, -10.1, 51.8] mm:
59.0 mm from the robot, outside 60..130 mm``: the route to the next pose was checked for the
robot where it was when the move began, and the static field of the magnet on its way pulled the
robot 25 mm down the vessel before the second waypoint was due."""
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


def _sinusoid(*sets):
    cfg, ctx, faults = _effective(["etc/examples/sinusoid.toml"],
                                  ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/sinusoid/plan.json"',
                                   "safety.max_step_mm=150.0", *sets])
    return cfg, ctx, faults, cfg.selection("actuation").create(ctx)


def _the_59_mm_case(*sets):
    """The measured case (sinusoid seed 0, backward leg): the arm's magnet at [36.1, 55.7, 17.8]
    (in flight from pose 3 to 2), the robot at s = 56.5, the move to pose 1 routed; then the
    robot slides back to s = 31 at 18 mm/s while the arm goes from waypoint to waypoint."""
    from vistad.safety import CommandValidator

    cfg, ctx, faults, act = _sinusoid(*sets)
    validator = CommandValidator(cfg.safety)
    feed = Feed(ctx.twin)
    arm = np.array([36.1, 55.7, 17.8])
    ctx.bus.publish(topics.ARM, _telemetry(arm))
    act.request("goal", None, 0.0, goal=0)              # one leg, back to the start
    s = 56.5
    st = feed.at(s)
    c = act.request("start", st, st.t)
    assert c is None, "no precomputed way from there: request() (the event loop) defers the search"
    cmds = [act.on_state(feed.at(s), feed.t)]      # the next state: searched on the stage thread
    assert cmds[0] is not None and cmds[0].reason == "route", "the crafted move must be a routed one"
    assert np.allclose(act._route_final[0].position_mm, act.plan.poses[1].position_mm)
    checked = []
    for _ in range(int(6.0 * feed.fps)):
        last = act.last_command
        if last is not None:
            ctx.bus.publish(topics.ARM, _telemetry(last.position_mm))   # the arm gets there at once
        s = max(31.0, s - 18.0 / feed.fps)
        st = feed.at(s)
        c = act.on_state(st, st.t)
        if c is not None:
            cmds.append(c)
            checked.append((c, st))
        if not (act._vias or act._route_final):
            break
    return act, faults, cmds, checked, validator


def test_a_routed_move_whose_robot_moved_is_routed_again_never_commanded_outside_the_band():
    act, faults, cmds, checked, validator = _the_59_mm_case()
    holds = [f.reason for f in faults if f.level is FaultLevel.HOLD]
    assert not holds, holds
    assert act.reroutes >= 1, "the crafted case must make the old route unsafe"
    lim = act._limits
    for c, st in checked:
        robot = np.asarray(st.position_mm, float)
        d = float(np.linalg.norm(np.asarray(c.position_mm) - robot))
        assert lim.min_distance_mm <= d <= lim.max_distance_mm, f"{c.reason} {np.round(c.position_mm, 1).tolist()}: {d:.1f} mm"
        validator.validate(c, st)          # raises on a refused command
    assert not (act._vias or act._route_final), "the move ends at a pose"
    final = cmds[-1]
    assert final.reason != "route"


def test_a_routed_move_that_cannot_be_routed_again_is_a_clear_hold_without_a_command():
    act, faults, cmds, checked, validator = _the_59_mm_case("actuation.planned.max_reroutes=0")
    holds = [f.reason for f in faults if f.level is FaultLevel.HOLD]
    assert holds and "max_reroutes" in holds[-1] and "from the robot" in holds[-1], holds
    lim = act._limits
    for c, st in checked:
        if c.arm_move:
            d = float(np.linalg.norm(np.asarray(c.position_mm) - np.asarray(st.position_mm, float)))
            assert lim.min_distance_mm <= d <= lim.max_distance_mm


# -- rev16 F3 leftover: a robot that loses ground in a leg is HELD, not chased down the vessel ---
def _straight_planned(tmp_path, **opts):
    import json

    from tests.actuation.helpers import make_ctx, make_twin
    from tests.actuation.test_planned_safety import FIXTURE_RETENTION, _plan_json
    from vistad.plugins.actuation.planned import PlannedActuation

    tw = make_twin("straight", 5.0)
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(_plan_json(tw)))
    ctx, faults = make_ctx(tw)
    return PlannedActuation(PlannedActuation.Options(plan=str(p), retention=FIXTURE_RETENTION, **opts), ctx), faults, tw


def _push_back(act, feed, s0=95.0, speed=-5.0, t_max=19.0):
    """Start at s0 (forward leg), then the robot is pushed back at ``speed``: (s at the end, the
    commands after the start)."""
    s = s0
    act.request("start", feed.at(s), feed.t)
    t0, cmds = feed.t, []
    while feed.t - t0 < t_max and act.phase.value == "active":
        s = max(0.0, s + speed / feed.fps)
        c = act.on_state(feed.at(s), feed.t)
        if c is not None:
            cmds.append(c)
    return s, cmds


@pytest.mark.parametrize("limit", [30.0, 10.0])
def test_planned_holds_a_robot_that_lost_more_than_max_setback_mm_in_its_leg(tmp_path, limit):
    # max_attempts out of reach: only the setback rule can hold this robot
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=limit)
    s, cmds = _push_back(act, Feed(tw))
    holds = [f for f in faults if f.level is FaultLevel.HOLD]
    assert holds and "pushed back" in holds[0].reason and f"max_setback_mm {limit:g}" in holds[0].reason, [f.reason for f in faults]
    # the rule judges the median s of 0.3 s (rev16c F3): up to 0.3 s x 5 mm/s later
    assert 95.0 - limit - 2.5 <= s <= 95.0 - limit + 0.5, f"held at s = {s:.1f} mm"
    assert cmds and not cmds[-1].rotating and cmds[-1].reason == "pushed_back" and not cmds[-1].arm_move
    assert act.phase.value == "paused"


def test_a_robot_that_wobbles_within_max_setback_mm_is_not_held(tmp_path):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=10.0)
    feed = Feed(tw)
    act.request("start", feed.at(50.0), feed.t)
    for k in range(300):                                # +-4 mm about 50 for 10 s
        act.on_state(feed.at(50.0 + 4.0 * np.sin(k / 10.0)), feed.t)
    assert not [f for f in faults if f.level is FaultLevel.HOLD and "pushed back" in f.reason]


def test_after_a_setback_hold_resume_counts_afresh(tmp_path):
    act, faults, tw = _straight_planned(tmp_path, max_attempts=1000, max_setback_mm=10.0)
    feed = Feed(tw)
    s, _ = _push_back(act, feed)
    n = len(faults)
    c = act.request("resume", feed.at(s), feed.t)
    assert act.phase.value == "active" and c is not None
    for _ in range(30):
        act.on_state(feed.at(s), feed.t)
    assert len([f for f in faults[n:] if f.level is FaultLevel.HOLD]) == 0


def test_margin_holds_a_robot_that_lost_more_than_max_setback_mm():
    from tests.actuation.helpers import make_ctx, make_twin
    from vistad.plugins.actuation.margin import MarginActuation

    tw = make_twin("straight", 5.0)
    ctx, faults = make_ctx(tw)
    act = MarginActuation(MarginActuation.Options(max_attempts=1000, max_setback_mm=15.0), ctx)
    s, cmds = _push_back(act, Feed(tw))
    holds = [f for f in faults if f.level is FaultLevel.HOLD]
    assert holds and "pushed back" in holds[0].reason and 78.0 <= s <= 80.5, (s, [f.reason for f in faults])


# -- shift_mm is bounded at start-up: the stall shift keeps the vessel clearance and the band ----
@pytest.mark.parametrize("files, plan, shift, where, most", [
    ("etc/vistad.toml", "helix", 45.0, "pose 2 at s = 179.6 mm (return leg) would put the magnet 21.3 mm from the vessel", "26"),
    ("etc/examples/flow.toml", "flow", 25.0, "pose 1 at s = 126.5 mm (return leg) would put the magnet 38.2 mm from the vessel", "18.5"),
])
def test_a_shift_mm_that_would_leave_the_vessel_clearance_is_refused_naming_the_key(files, plan, shift, where, most):
    from vistad.errors import ConfigError

    cfg, ctx, faults = _effective([files], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/{plan}/plan.json"',
                                            f"actuation.planned.shift_mm={shift}"])
    with pytest.raises(ConfigError) as e:
        cfg.selection("actuation").create(ctx)
    msg = str(e.value)
    assert "\n" not in msg and f"key 'shift_mm' = {shift:g}" in msg and where in msg, msg
    assert f"expected at most {most} mm" in msg and "route_clearance_mm 40" in msg, msg


def test_the_shipped_configs_shift_mm_holds_and_the_named_bound_does():
    from vistad.plugins.actuation.planned import PlannedActuation

    for files, plan in (("etc/examples/flow.toml", "flow"), ("etc/examples/sinusoid.toml", "sinusoid")):
        cfg, ctx, faults = _effective([files], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/{plan}/plan.json"'])
        act = cfg.selection("actuation").create(ctx)
        assert isinstance(act, PlannedActuation) and act._shift_worst(act.options.shift_mm)[0] is None
        if plan == "flow":   # the bound the flow refusal names holds, 1 mm more does not
            assert act._shift_worst(18.5)[0] is None and act._shift_worst(19.5)[0] is not None


# -- no route search on the event loop (request()) ---------------------------------------------
def test_a_request_never_searches_a_route_the_next_state_does(monkeypatch):
    import vistad.twin.plan as twin_plan

    calls = []
    real = twin_plan.route

    def counted(*a, **k):
        calls.append(k.get("start_commanded"))
        return real(*a, **k)

    cfg, ctx, faults, act = _sinusoid()
    monkeypatch.setattr(twin_plan, "route", counted)
    feed = Feed(ctx.twin)
    ctx.bus.publish(topics.ARM, _telemetry([36.1, 55.7, 17.8]))   # no precomputed way from here to pose 1
    act.request("goal", None, 0.0, goal=0)
    assert act.request("start", feed.at(56.5), feed.t) is None and not calls and not faults
    c = act.on_state(feed.at(56.5), feed.t)
    assert calls and c is not None and c.reason == "route" and not c.rotating and not faults
