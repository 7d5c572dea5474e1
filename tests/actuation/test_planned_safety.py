"""The planned strategy's safety (rev15 #2, #4, #5, #12; the first move; long moves): bad plan
data never gives a motion command, the cell check checks what the strategy commands, every
intermediate pose of a move stays clear of the vessel and inside the band and workspace."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.actuation.helpers import Feed, make_ctx, make_twin
from vistad.errors import ConfigError
from vistad.plugins.actuation.planned import PlannedActuation
from vistad.safety import CommandValidator
from vistad.twin.magnet import spin_axis_for
from vistad.twin.plan import RouteLimits, twin_id
from vistad.types import FaultLevel

# the crafted straight-twin plans hold the field within ~28 deg of the tangent over their feasible
# ranges (magnet 90 mm above the line, ranges +-28 mm): consistent with retention 0.85 (31.8 deg),
# which the load-time field check (rev16 F4) holds them to
FIXTURE_RETENTION = 0.85


REPO = Path(__file__).resolve().parents[2]


def _plan_json(twin, poses=((17.0, 0.0, 90.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)), switch=(35.0, 70.0),
               feasible=((0.0, 45.0), (25.0, 80.0), (60.0, 100.0))):
    out = []
    for k, (P, (fa, fb)) in enumerate(zip(poses, feasible)):
        P = np.asarray(P, float)
        w = spin_axis_for(np.array([P[0], 0.0, 0.0]) - P, np.array([1.0, 0.0, 0.0]))
        a = 0.0 if k == 0 else switch[k - 1]
        b = twin.length_mm if k == len(poses) - 1 else switch[k]
        out.append({"position_mm": list(map(float, P)), "spin_axis": list(map(float, w)), "motor_sign": 1,
                    "stretch_mm": [a, b], "feasible_mm": [fa, fb], "worst_mismatch_deg": 30.0, "min_field_mT": 10.0,
                    "distance_mm": [90.0, 100.0], "max_pull_mN": 0.1, "joints_deg": None})
    s = list(np.arange(0.0, twin.length_mm + 0.5, 1.0))
    return {"format": "vistad-plan", "format_version": 1, "twin_id": twin_id(twin), "length_mm": twin.length_mm,
            "poses": out, "switch_s_mm": list(switch), "hysteresis_mm": 1.5,
            "retention_along_s": {"s_mm": s, "mismatch_deg": [10.0] * len(s)}, "options": {}}


@pytest.fixture
def straight():
    return make_twin("straight", 5.0)


def _load(twin, tmp_path, raw=None, text=None, **opts):
    p = tmp_path / "plan.json"
    p.write_text(text if text is not None else json.dumps(raw))
    ctx, faults = make_ctx(twin)
    return PlannedActuation(PlannedActuation.Options(plan=str(p), **{"retention": FIXTURE_RETENTION, **opts}), ctx), faults


# -- rev15 #4: strict PLAN.json ------------------------------------------------------------------
@pytest.mark.parametrize("edit, message", [
    (lambda r: r["poses"][1].__setitem__("feasible_mm", [float("nan"), float("nan")]),
     r"key 'poses\[1\].feasible_mm' = \[nan, nan\], expected finite numbers"),
    (lambda r: r.__setitem__("switch_s_mm", [35.0, float("inf")]), r"key 'switch_s_mm' = \[35.0, inf\], expected finite"),
    (lambda r: r["poses"][0].__setitem__("motor_sign", True), r"key 'poses\[0\].motor_sign' = True, expected one of 1, -1"),
    (lambda r: r["poses"][0].__setitem__("motor_sign", 1.0), r"key 'poses\[0\].motor_sign' = 1.0, expected 1 or -1"),
    (lambda r: r["poses"][1].__setitem__("stretch_mm", [70.0, 35.0]), r"key 'poses\[1\].stretch_mm' = \[70.0, 35.0\], expected two finite numbers \[from, to\] with from <= to"),
    (lambda r: r.__setitem__("hysteresis_mm", 1e9), r"key 'hysteresis_mm' = 1000000000.0, expected a number in \[0.0, 20.0\]"),
    (lambda r: r.__setitem__("switch_s_mm", [35.0, 99.5]), r"key 'switch_s_mm\[1\]' = 99.5, expected increasing points inside"),
    (lambda r: r.__setitem__("switch_s_mm", [50.0, 70.0]), r"key 'switch_s_mm\[0\]' = 50, expected a point inside the overlap"),
    (lambda r: r.__setitem__("length_mm", 250.0), r"key 'length_mm' = 250, expected the twin's length 100"),
    (lambda r: r.__setitem__("poses", {"a": 1}), r"key 'poses' = \{'a': 1\}, expected a JSON array"),
    (lambda r: r["poses"].__setitem__(0, "x"), r"key 'poses\[0\]' = 'x', expected a JSON object"),
    (lambda r: r["poses"][2].__setitem__("position_mm", [85.0, 0.0, 5000.0]), r"key 'poses\[2\].position_mm' = \[85.0, 0.0, 5000.0\], expected inside the effective \[safety\] workspace"),
    (lambda r: r["poses"][0].__setitem__("position_mm", [17.0, 0.0, 10.0]), r"key 'poses\[0\].position_mm' = \[17.0, 0.0, 10.0\] is 10.0 mm from the vessel, expected at least 40 mm"),
    (lambda r: r["poses"][1].__setitem__("distance_mm", [20.0, 300.0]), r"key 'poses\[1\].distance_mm' = \[20.0, 300.0\], expected inside the effective \[safety\] band 60..120"),
])
def test_a_bad_plan_is_refused_with_one_line_naming_the_key(straight, tmp_path, edit, message):
    raw = _plan_json(straight)
    edit(raw)
    with pytest.raises(ConfigError, match=message) as e:
        _load(straight, tmp_path, text=json.dumps(raw))   # json.dumps writes NaN/Infinity literals
    assert "\n" not in str(e.value) and "list indices" not in str(e.value)


def test_a_plan_whose_claimed_distances_lie_is_refused(straight, tmp_path):
    # distance_mm claims 90..100 but the pose is 55 mm above the vessel (and 61.7 mm from s = 45)
    raw = _plan_json(straight, poses=((17.0, 0.0, 55.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)))
    with pytest.raises(ConfigError, match=r"key 'poses\[0\]' keeps the magnet 55.0..61.7 mm from the robot over its feasible range"):
        _load(straight, tmp_path, raw)
    raw = _plan_json(straight, poses=((17.0, 0.0, 118.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)))
    with pytest.raises(ConfigError, match=r"key 'poses\[0\]' keeps the magnet .* expected inside the effective \[safety\] band 60..120"):
        _load(straight, tmp_path, raw)


# -- rev15 #5: a plan for another cell or band ------------------------------------------------------
def _effective(files, sets=()):
    from vistad.bus import Bus
    from vistad.clock import ManualClock
    from vistad.config import load_layered
    from vistad.loop.pipeline import make_context

    faults: list = []
    cfg = load_layered([REPO / f if not Path(f).is_absolute() else Path(f) for f in files], list(sets))
    return cfg, make_context(cfg, ManualClock(), Bus(), faults.append, {}), faults


@pytest.mark.parametrize("key, value, message", [
    ("base_from_twin", [[1.0, 0, 0, 0.0], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.0], [0, 0, 0, 1.0]],
     r"key 'options.base_from_twin' = \[\[1.0, 0, 0, 0.0\].*, but the effective \[output.fri\] base_from_twin is \[\[1.0, 0.0, 0.0, 471.59\]"),
    ("flange_to_magnet", None, r"key 'options.flange_to_magnet' = None, but the effective \[output.fri\] flange_to_magnet is \[\[0.0, 0.0, 1.0, 0.0\]"),
    ("min_distance_mm", 40.0, r"key 'options.min_distance_mm' = 40.0, but the effective config has \[safety\] min_distance_mm = 60"),
])
def test_a_plan_made_for_another_cell_or_band_is_refused(tmp_path, key, value, message):
    raw = json.loads((REPO / "etc/phantoms/flow/plan.json").read_text())
    raw["options"][key] = value
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(raw))
    cfg, ctx, _ = _effective(["etc/examples/flow.toml"], [f'actuation.planned.plan="{p}"'])
    with pytest.raises(ConfigError, match=message):
        cfg.selection("actuation").create(ctx)


# -- rev15 #2: the cell check checks what the strategy commands -------------------------------------
def test_the_cell_check_checks_every_plan_pose_and_its_shifts():
    from vistad.cell.check import commanded_poses

    cfg, ctx, _ = _effective(["etc/examples/flow.toml"])
    act = cfg.selection("actuation").create(ctx)
    poses = commanded_poses(cfg, ctx.twin)
    checked = np.array([p.magnet_mm for p in poses])
    for j, p in enumerate(act.plan.poses):
        assert np.min(np.linalg.norm(checked - p.position_mm, axis=1)) < 1e-9, f"plan pose {j} not checked"
    assert {p.leg for p in poses} == {"forward", "return"}
    shifts = [p for p in poses if p.kind == "shift"]
    assert len(shifts) >= 2 * 3 * len(act.plan.poses)   # every <= 10 mm of each feasible range, and the releases (rev16 F5)
    for sp in shifts:   # 25 mm from its pose (moved along its line to the robot where it would leave the band)
        d = np.min(np.linalg.norm(np.array([q.position_mm for q in act.plan.poses]) - sp.magnet_mm, axis=1))
        assert 5.0 < d < 40.0
    # the moves the strategy routes are declared with their waypoints
    assert any(p.kind == "via" for p in poses)


def test_the_start_up_cell_check_refuses_a_plan_whose_pose_is_unsafe(tmp_path):
    """A keep-out box around plan pose 1 (base frame): the check fails naming the plan pose (it
    checked the twin's actuator milestones before, and passed)."""
    from vistad.cell.check import check_cell

    cfg, ctx, _ = _effective(["etc/examples/flow.toml"])
    act = cfg.selection("actuation").create(ctx)
    fri = next(s for s in cfg.outputs if s.name == "fri").options
    from vistad.io.transforms import pose_from_config

    M = np.asarray(pose_from_config(fri.base_from_twin, "x").matrix)
    P = M[:3, :3] @ act.plan.poses[1].position_mm + M[:3, 3]
    layer = tmp_path / "cell.toml"
    layer.write_text('[cell]\nkeep_out = [ { name = "monitor", min_mm = [%f, %f, %f], max_mm = [%f, %f, %f] } ]\n'
                     % tuple(list(P - 15.0) + list(P + 15.0)))
    # (the plan's path absolute: "plan" is not among vistad.config.PATH_KEYS, so a second layer
    # would resolve flow.toml's relative one against its own folder)
    cfg2, _, _ = _effective(["etc/examples/flow.toml", str(layer)], [f'actuation.planned.plan="{REPO}/etc/phantoms/flow/plan.json"'])
    report = check_cell(cfg2)
    assert not report.ok
    text = " ".join(str(f) for f in report.failures)
    assert "plan pose, 'p1 fwd'" in text and "keep-out box 'monitor'" in text


def test_an_actuation_that_declares_no_poses_fails_the_cell_check(monkeypatch):
    from vistad.cell.check import check_cell

    cfg, _, _ = _effective(["etc/examples/flow.toml"])
    monkeypatch.setattr(PlannedActuation, "declares_poses", False)
    report = check_cell(cfg)
    assert not report.ok and "does not declare the magnet poses" in str(report.failures[0])


# -- the first move and long moves ------------------------------------------------------------------
def _drive_route(act, feed, s_mm=0.0, max_frames=2000):
    """Start, then feed fresh states with the robot waiting until a rotating command comes."""
    cmds = []
    c = act.request("start", feed.at(s_mm), feed.t)
    if c is not None:
        cmds.append(c)
    for _ in range(max_frames):
        if cmds and cmds[-1].rotating:
            break
        c = act.on_state(feed.at(s_mm), feed.t)
        if c is not None:
            cmds.append(c)
    return cmds


def _assert_safe_chain(chain, robot, lim, clearance):
    """Every point on the way (1 mm samples) clear of the vessel and of the robot's band minimum,
    inside the workspace; every commanded waypoint inside the band."""
    for k, (a, b) in enumerate(zip(chain[:-1], chain[1:])):
        n = max(2, int(np.ceil(np.linalg.norm(b - a))) + 1)
        Q = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        v = lim.vessel_distance(Q)
        end_v = min(lim.vessel_distance(a)[0], lim.vessel_distance(b)[0])
        assert v.min() >= min(clearance, end_v) - 0.1, f"step {k} passes {v.min():.1f} mm from the vessel"
        r = np.linalg.norm(Q - robot, axis=1)
        assert r.min() >= min(lim.min_distance_mm, np.linalg.norm(a - robot), np.linalg.norm(b - robot)) - 0.1
        assert np.all(Q >= lim.workspace_min_mm - 1e-6) and np.all(Q <= lim.workspace_max_mm + 1e-6)


def test_the_first_move_on_the_helix_goes_around_the_vessel_and_the_robot_waits():
    """The straight move from the start posture to the first pose passes 16 mm from the lumen
    (and drags the robot); it is routed: waypoints with the rotation off, each step clear of the
    vessel by route_clearance_mm, inside the band and the workspace, accepted by the validator,
    counted as one arm movement."""
    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    lim = act._limits
    start = act._start_pose_mm
    robot = np.asarray(ctx.twin.point_at(0.0), dtype=float)
    assert lim.segment_problem(start, act.plan.poses[0].position_mm, robot, check_step=False) is not None  # the old move
    feed = Feed(ctx.twin)
    cmds = _drive_route(act, feed)
    assert len(cmds) >= 2 and all(not c.rotating for c in cmds[:-1]) and cmds[-1].rotating
    assert [c.reason for c in cmds[:-1]] == ["route"] * (len(cmds) - 1) and cmds[-1].reason == "start"
    assert np.allclose(cmds[-1].position_mm, act.plan.poses[0].position_mm)
    chain = [start] + [np.asarray(c.position_mm) for c in cmds]
    _assert_safe_chain(chain, robot, lim, act.options.route_clearance_mm)
    for c in cmds[:-1]:
        assert lim.waypoint_problem(np.asarray(c.position_mm), robot) is None
    validator = CommandValidator(cfg.safety)
    for c in cmds:
        validator.validate(c, feed.at(0.0))
    assert act.arm_movements == 1 and act.routed_moves == 1 and not faults


def test_a_long_release_is_split_into_validated_steps():
    """Sinusoid x planned hit a 171 mm release from a shifted pose to the next pose (the
    planner's limit + the 25 mm shift): the move is split into steps the validator accepts."""
    cfg, ctx, faults = _effective(["etc/examples/sinusoid.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/sinusoid/plan.json"',
                                                                   "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    lim = act._limits
    plan = act.plan
    # the measured case: the robot passes pose 5's 13 mm stretch during a stall, and the release
    # goes from pose 4 straight to pose 6 (171 mm)
    P, Q = plan.poses[4].position_mm, plan.poses[6].position_mm
    assert np.linalg.norm(Q - P) > lim.max_step_mm   # the validator refuses it in one step
    robot = np.asarray(ctx.twin.point_at(plan.switch_s_mm[5] + plan.hysteresis_mm), dtype=float)
    S, vias = P, act._find_route(P, True, Q, robot)
    assert vias is not None
    chain = [S] + vias + [Q]
    assert max(np.linalg.norm(b - a) for a, b in zip(chain[:-1], chain[1:])) <= lim.max_step_mm + 1e-6
    _assert_safe_chain(chain, robot, lim, act.options.route_clearance_mm)


def test_a_move_with_no_allowed_way_is_a_hold_and_no_command(monkeypatch):
    import vistad.twin.plan as twin_plan
    from vistad.errors import InputError

    def no_route(*a, **k):
        raise InputError("no route")

    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    act._routes.clear()          # as if the start-up routes did not exist for this start
    monkeypatch.setattr(twin_plan, "route", no_route)   # and none could be found now
    feed = Feed(ctx.twin)
    c = act.request("start", feed.at(0.0), feed.t)
    # request() runs on the event loop: no search there, the move waits for the next state
    assert c is None and act.arm_movements == 0 and not faults
    c = act.on_state(feed.at(0.0), feed.t)
    assert c is None and act.arm_movements == 0
    assert [f.level for f in faults] == [FaultLevel.HOLD] and "move refused" in faults[0].reason


def test_telemetry_that_is_not_finite_gives_no_command():
    from vistad import bus as topics
    from vistad.types import ArmTelemetry

    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    ctx.bus.publish(topics.ARM, ArmTelemetry(0.0, (0.0,) * 7, None, "COMMANDING_ACTIVE", "GOOD",
                                             magnet_position_mm=(float("nan"), 0.0, 0.0), magnet_spin_axis=(0.0, 0.0, 1.0)))
    feed = Feed(ctx.twin)
    assert act.request("start", feed.at(0.0), feed.t) is None
    assert faults and faults[0].level is FaultLevel.HOLD and "not finite" in faults[0].reason


# -- rev15 #12: the robot outside its pose's feasible range at run time ------------------------------
def test_a_robot_outside_its_poses_range_is_warned_then_held(straight, tmp_path):
    act, faults = _load(straight, tmp_path, _plan_json(straight), keep_after_transit_s=30.0)
    feed = Feed(straight)
    act.request("start", feed.at(30.0), feed.t)
    c = act.on_state(feed.at(40.0), feed.t)        # past the switch: pose 1 (feasible 25..80)
    assert c is not None and c.arm_move and act._pose_index == 1
    for _ in range(60):                             # the transit (1.2 s), the robot where it is
        act.on_state(feed.at(40.0), feed.t)
    assert not faults
    held = None
    for _ in range(90):                             # set back to 20 mm: 5 mm outside, kept (keep_after_transit_s)
        held = act.on_state(feed.at(20.0), feed.t) or held
        if any(f.level is FaultLevel.HOLD for f in faults):
            break
    assert [f.level for f in faults] == [FaultLevel.WARN, FaultLevel.HOLD]
    assert "outside pose 1's feasible range 25.0..80.0" in faults[1].reason
    assert held is not None and not held.rotating and not held.arm_move


def test_a_robot_far_outside_its_poses_range_is_held_at_once(straight, tmp_path):
    # set back 35 mm: max_setback_mm out of reach, this is about the feasible-range check
    act, faults = _load(straight, tmp_path, _plan_json(straight), keep_after_transit_s=30.0, max_setback_mm=1000.0)
    feed = Feed(straight)
    act.request("start", feed.at(30.0), feed.t)
    act.on_state(feed.at(40.0), feed.t)
    for _ in range(60):
        act.on_state(feed.at(40.0), feed.t)
    act.on_state(feed.at(5.0), feed.t)              # 20 mm outside (> outside_hold_mm 15)
    assert [f.level for f in faults] == [FaultLevel.WARN, FaultLevel.HOLD]


def _telemetry(P):
    from vistad.types import ArmTelemetry

    return ArmTelemetry(0.0, (0.0,) * 7, None, "COMMANDING_ACTIVE", "GOOD", magnet_position_mm=tuple(map(float, P)),
                        magnet_spin_axis=(0.0, 0.0, 1.0))


def test_the_next_waypoint_waits_for_the_arm_and_a_stuck_arm_is_held():
    from vistad import bus as topics

    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    start = act._start_pose_mm
    ctx.bus.publish(topics.ARM, _telemetry(start))
    feed = Feed(ctx.twin)
    first = act.request("start", feed.at(0.0), feed.t)
    assert first is not None and first.reason == "route" and not first.rotating
    # the arm stays where it was: no further step, however long, then a HOLD (no command)
    later = [act.on_state(feed.at(0.0), feed.t) for _ in range(30 * 5)]
    assert all(c is None for c in later) and not faults
    for _ in range(30 * 6):
        c = act.on_state(feed.at(0.0), feed.t)
        assert c is None or (not c.arm_move and not c.rotating)
    assert [f.level for f in faults] == [FaultLevel.HOLD] and "did not reach the waypoint" in faults[0].reason


def test_the_next_waypoint_follows_the_arms_arrival():
    from vistad import bus as topics

    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    ctx.bus.publish(topics.ARM, _telemetry(act._start_pose_mm))
    feed = Feed(ctx.twin)
    first = act.request("start", feed.at(0.0), feed.t)
    # the transit time from the START (the 140 mm first step at 50 mm/s: ~3.3 s), not from the waypoint
    for _ in range(int(30 * 2.5)):
        assert act.on_state(feed.at(0.0), feed.t) is None
    ctx.bus.publish(topics.ARM, _telemetry(first.position_mm))
    cmds = [c for c in (act.on_state(feed.at(0.0), feed.t) for _ in range(60)) if c is not None]
    assert cmds and cmds[0].rotating and np.allclose(cmds[0].position_mm, act.plan.poses[0].position_mm)
    assert not faults


def test_a_first_step_longer_than_max_step_from_the_measured_start_is_allowed_but_checked():
    """The first step leaves the arm's MEASURED pose (not a command: the validator has no previous
    target), so it is not step-limited; it is still checked for the vessel and the robot."""
    from vistad import bus as topics

    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=100.0"])
    act = cfg.selection("actuation").create(ctx)
    ctx.bus.publish(topics.ARM, _telemetry(act._start_pose_mm))
    feed = Feed(ctx.twin)
    first = act.request("start", feed.at(0.0), feed.t)
    assert first is not None and first.reason == "route" and not faults
    assert np.linalg.norm(np.asarray(first.position_mm) - act._start_pose_mm) > 100.0


def test_an_arm_whose_pose_is_unknown_is_not_moved(monkeypatch):
    cfg, ctx, faults = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                        "safety.max_step_mm=150.0"])
    act = cfg.selection("actuation").create(ctx)
    act._start_pose_mm = None     # a CELL.json: no start posture from the config, and no telemetry yet
    feed = Feed(ctx.twin)
    assert act.request("start", feed.at(0.0), feed.t) is None
    assert faults and faults[0].level is FaultLevel.HOLD and "not known" in faults[0].reason


def test_the_planned_stall_shift_stays_inside_the_band():
    """The flow plan's pose 1 is 124 mm from a robot at s = 127 mm; margin's 25 mm shift backward
    put it 141.6 mm away (the cell check found it; the validator would refuse it mid-run)."""
    from vistad.cell.check import commanded_poses

    cfg, ctx, _ = _effective(["etc/examples/flow.toml"])
    for p in commanded_poses(cfg, ctx.twin):
        d = float(np.linalg.norm(p.magnet_mm - p.robot_mm))
        if p.kind == "shift":
            assert cfg.safety.min_distance_mm <= d <= cfg.safety.max_distance_mm, p.label
    act = cfg.selection("actuation").create(ctx)
    robot = np.asarray(ctx.twin.point_at(127.3))
    P = act._shifted(act.plan.poses[1].position_mm, robot, ctx.twin.tangent_at(127.3), -1)
    assert np.linalg.norm(P - robot) <= cfg.safety.max_distance_mm
