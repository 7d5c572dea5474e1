"""Regression tests for the rev16 safety review of ``planned`` (/work/notes/rev16.md, F1-F7).

Helix plan as shipped; a simulated arm is its telemetry (``ARM`` on the bus)."""
from pathlib import Path

import numpy as np
import pytest

from tests.actuation.helpers import Feed
from vistad import bus as topics
from vistad.types import ArmTelemetry, FaultLevel

# the crafted straight-twin plans hold the field within ~28 deg of the tangent over their feasible
# ranges (magnet 90 mm above the line, ranges +-28 mm): consistent with retention 0.85 (31.8 deg),
# which the load-time field check (rev16 F4) holds them to
FIXTURE_RETENTION = 0.85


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


# -- F2: every move's END keeps the vessel clearance (stall shifts included) ---------------------
def test_a_stall_shift_keeps_the_vessel_clearance_over_every_pose_range():
    # a 45 mm shift is refused at start-up now (test_planned_session5.py); the run-time shortening
    # (_clear_shift) stays, checked here for the 45 mm case directly
    from vistad.plugins.actuation.planned import _clear_shift

    ctx, faults, act = _helix()
    lim, tw = act._limits, ctx.twin
    worst = np.inf
    for p in act.plan.poses:
        for s in np.arange(p.feasible_from_mm, p.feasible_to_mm + 1e-9, 2.0):
            robot, t = np.asarray(tw.point_at(s), float), tw.tangent_at(s)
            for sense in (1, -1):
                P = _clear_shift(p.position_mm, robot, t, sense, 45.0, lim)
                worst = min(worst, float(lim.vessel_distance(P)[0]))
                assert lim.min_distance_mm <= float(np.linalg.norm(P - robot)) <= lim.max_distance_mm
    assert worst >= act.options.route_clearance_mm - 1e-6, f"a shift comes {worst:.1f} mm from the vessel"


def test_a_target_nearer_the_vessel_than_the_clearance_is_refused_without_a_command():
    from vistad.plugins.actuation.base import Target

    ctx, faults, act = _helix("safety.max_step_mm=150.0")
    feed = Feed(ctx.twin)
    ctx.bus.publish(topics.ARM, _telemetry(act.plan.poses[0].position_mm))
    act.request("start", feed.at(0.0), feed.t)
    st = feed.at(60.0)
    robot = np.asarray(st.position_mm, float)
    # 25 mm off the centerline a little ahead of the robot: inside the band, not clear of the vessel
    P = np.asarray(ctx.twin.point_at(40.0), float) + np.array([0.0, 0.0, 25.0])
    n0 = act._seq
    c = act._issue(Target(P, np.array([0.0, 0.0, 1.0]), ctx.twin.tangent_at(60.0)), st, feed.t, act.sense, True, "test")
    assert (c is None or not c.arm_move) and all(not np.allclose(k, P) for k in [c.position_mm] if c is not None)
    assert any(f.level is FaultLevel.HOLD and "from the vessel" in f.reason for f in faults)
    del n0, robot


def test_the_declared_stall_shifts_keep_the_vessel_clearance():
    from vistad.config import load_layered
    from vistad.plugins.actuation.planned import PlannedActuation

    cfg = load_layered([REPO / "etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                     "actuation.planned.shift_mm=45.0"])
    opts = cfg.slots["actuation"].options
    from vistad.twin.model import Twin

    tw = Twin.load(cfg.resolve(cfg.navigation.twin))
    poses = PlannedActuation.commanded_poses(opts, tw, cfg)
    c = np.asarray(tw.centerline_mm, float)
    dv = [float(np.sqrt(((c - pp.magnet_mm) ** 2).sum(-1).min())) for pp in poses]
    assert min(dv) >= opts.route_clearance_mm - 0.05, [pp.label for pp, d in zip(poses, dv) if d < opts.route_clearance_mm]


def test_the_cell_check_fails_a_declared_pose_too_near_the_vessel(monkeypatch):
    from vistad.cell.check import check_cell
    from vistad.plugins.actuation.planned import PlannedActuation
    from dataclasses import replace as dc_replace

    cfg, _, _ = _effective(["etc/examples/flow.toml"])
    real = PlannedActuation.commanded_poses.__func__

    def near(cls, options, twin, config):
        out = real(cls, options, twin, config)
        pp = out[-1]
        s = pp.s_mm
        P = np.asarray(twin.point_at(s), float) + 20.0 * np.cross(twin.tangent_at(s), [0.0, 0.0, 1.0])
        return out + [dc_replace(pp, label="planted near the vessel", magnet_mm=P)]

    monkeypatch.setattr(PlannedActuation, "commanded_poses", classmethod(near))
    report = check_cell(cfg)
    text = " ".join(str(f) for f in report.failures)
    assert not report.ok and "from the vessel centerline" in text, text


# -- F6: no rotating command for a pose whose range the robot has left ---------------------------
def test_no_rotating_command_for_a_pose_whose_range_the_robot_has_left(tmp_path):
    import json

    from tests.actuation.helpers import make_ctx, make_twin
    from tests.actuation.test_planned_safety import _plan_json
    from vistad.plugins.actuation.planned import PlannedActuation

    tw = make_twin("straight", 5.0)
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(_plan_json(tw)))
    ctx, faults = make_ctx(tw)
    act = PlannedActuation(PlannedActuation.Options(plan=str(p), retention=FIXTURE_RETENTION), ctx)
    feed = Feed(tw)
    act.request("start", feed.at(30.0), feed.t)
    c = act.on_state(feed.at(40.0), feed.t)          # past the switch: pose 1 (feasible 25..80), the arm travels
    assert c is not None and c.arm_move and act._pose_index == 1
    lo, hi = act.plan.poses[1].feasible_from_mm, act.plan.poses[1].feasible_to_mm
    bad, stopped = [], False
    for s in (30.0, 24.0, 20.0, 17.0):               # set back during the transit, crossing milestones
        for _ in range(3):
            c = act.on_state(feed.at(s), feed.t)
            if c is not None and act._pose_index == 1 and not lo <= s <= hi:
                bad += [(s, c.reason)] if c.rotating else []
                stopped = True
    assert not bad, f"rotating commands for pose 1 ({lo:g}..{hi:g}) with the robot at {bad}"
    assert stopped and act.last_command is not None and not act.last_command.rotating
    # back inside the range: the rotation resumes for the pose (no arm movement)
    cmds = [act.on_state(feed.at(40.0), feed.t) for _ in range(5)]
    cmds = [c for c in cmds if c is not None]
    assert cmds and cmds[-1].rotating and act._pose_index == 1


# -- F3: only signed progress counts: a robot pushed back is HELD --------------------------------
def _drift(act, feed, s0=95.0, speed=-5.0, t_max=19.0):
    s = s0
    act.request("start", feed.at(s), feed.t)
    t0, moves = feed.t, 0
    while feed.t - t0 < t_max:
        s = max(0.0, s + speed / feed.fps)
        c = act.on_state(feed.at(s), feed.t)
        moves += int(c is not None and c.arm_move)
        if act.phase.value != "active":
            break
    return s, moves


def test_margin_holds_a_robot_that_is_pushed_back():
    from tests.actuation.helpers import make_ctx, make_twin
    from vistad.plugins.actuation.margin import MarginActuation

    tw = make_twin("straight", 5.0)
    ctx, faults = make_ctx(tw)
    act = MarginActuation(MarginActuation.Options(), ctx)
    s, _ = _drift(act, Feed(tw))
    holds = [f for f in faults if f.level is FaultLevel.HOLD]
    assert holds and "stalled" in holds[0].reason and act.failed_attempts == act.options.max_attempts
    assert s > 60.0, f"held only at s = {s:.0f} mm"


def test_planned_holds_a_robot_that_is_pushed_back(tmp_path):
    import json

    from tests.actuation.helpers import make_ctx, make_twin
    from tests.actuation.test_planned_safety import _plan_json
    from vistad.plugins.actuation.planned import PlannedActuation

    tw = make_twin("straight", 5.0)
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(_plan_json(tw)))
    ctx, faults = make_ctx(tw)
    act = PlannedActuation(PlannedActuation.Options(plan=str(p), retention=FIXTURE_RETENTION), ctx)
    s, moves = _drift(act, Feed(tw))
    holds = [f for f in faults if f.level is FaultLevel.HOLD]
    assert holds, f"pushed back from 95 to {s:.0f} mm: no HOLD, {moves} arm movements, {act.failed_attempts} failed attempts"
    assert s > 40.0, f"held only at s = {s:.0f} mm"


# -- F5: one pose per call, every move declared, shifts sampled over the feasible range ----------
def test_a_robot_that_crossed_a_stretch_gets_the_poses_one_at_a_time():
    cfg, ctx, faults = _effective(["etc/examples/sinusoid.toml"], ['actuation.use="planned"',
                                                                   f'actuation.planned.plan="{REPO}/etc/phantoms/sinusoid/plan.json"'])
    act = cfg.selection("actuation").create(ctx)
    plan = act.plan
    act._pose_index, act._leg_sense = 4, act._leg_sense or __import__("vistad.types", fromlist=["Sense"]).Sense.FORWARD
    s = plan.switch_s_mm[5] + plan.hysteresis_mm + 1.0      # past pose 5's stretch: measured 4 -> 6 before
    assert act._track(s, 0.0) == 5


def test_the_cell_check_is_told_every_release_into_the_next_stretch_and_shifts_over_the_range():
    from vistad.config import load_layered
    from vistad.plugins.actuation.planned import PlannedActuation
    from vistad.twin.model import Twin

    cfg = load_layered([REPO / "etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"'])
    opts = cfg.slots["actuation"].options
    tw = Twin.load(cfg.resolve(cfg.navigation.twin))
    poses = PlannedActuation.commanded_poses(opts, tw, cfg)
    act_plan = PlannedActuation._make_plan(opts, tw, cfg.effective(), cfg.resolve, cfg.path)
    P = np.array([p.position_mm for p in act_plan.poses])

    def pose_of(d):
        k = int(np.argmin(np.linalg.norm(P - d.magnet_mm, axis=1)))
        return k if np.linalg.norm(P[k] - d.magnet_mm) < 1e-6 else None

    n = len(act_plan.poses)
    pairs = {(a.label.split()[0], pose_of(b)) for a, b in zip(poses[:-1], poses[1:]) if a.kind == "shift" and b.kind in ("pose", "via")}
    for j in range(n - 1):
        nxt = [b for a, b in zip(poses[:-1], poses[1:]) if a.kind == "shift" and a.label.startswith(f"p{j} fwd")]
        assert any(pose_of(b) == j + 1 or b.kind == "via" for b in nxt), f"shift of p{j} -> p{j + 1} not declared"
    del pairs
    for j, p in enumerate(act_plan.poses):
        s_decl = np.array(sorted(d.s_mm for d in poses if d.kind == "shift" and d.label.startswith(f"p{j} fwd")))
        grid = np.arange(p.feasible_from_mm, p.feasible_to_mm, 1.0)
        gap = float(np.max(np.min(np.abs(grid[:, None] - s_decl[None, :]), axis=1)))
        assert gap <= 5.0 + 1e-6, f"pose {j}: a run-time shift is {gap:.1f} mm of s from every declared one"


# -- F4: the plan's field is re-evaluated at load -------------------------------------------------
def _edited_plan(tmp_path, how):
    import json

    from scipy.spatial.transform import Rotation

    raw = json.loads((REPO / "etc/phantoms/helix/plan.json").read_text())
    p = raw["poses"][1]
    if how == "spin_axis_30deg":
        w = np.asarray(p["spin_axis"], float)
        perp = np.cross(w, [1.0, 0.0, 0.0])
        perp /= np.linalg.norm(perp)
        p["spin_axis"] = Rotation.from_rotvec(np.radians(30.0) * perp).apply(w).tolist()
    elif how == "motor_sign":
        p["motor_sign"] = -int(p["motor_sign"])
    elif how == "feasible_wider":
        p["feasible_mm"] = [0.0, raw["length_mm"]]
    f = tmp_path / "plan.json"
    f.write_text(json.dumps(raw))
    return f


@pytest.mark.parametrize("how, key", [("spin_axis_30deg", "poses[1].spin_axis"), ("motor_sign", "poses[1].motor_sign"),
                                      ("feasible_wider", "poses[1]")])
def test_an_edited_plan_whose_field_is_wrong_is_refused_naming_the_key(tmp_path, how, key):
    from vistad.errors import ConfigError

    f = _edited_plan(tmp_path, how)
    cfg, ctx, _ = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{f}"'])
    with pytest.raises(ConfigError, match="key '" + key.replace("[", r"\[").replace("]", r"\]") + "'"):
        cfg.selection("actuation").create(ctx)


def test_a_plan_made_for_another_retention_is_refused():
    from vistad.errors import ConfigError

    cfg, ctx, _ = _effective(["etc/vistad.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/helix/plan.json"',
                                                   "actuation.planned.retention=0.97"])
    with pytest.raises(ConfigError, match=r"key 'options.retention'"):
        cfg.selection("actuation").create(ctx)


def test_the_shipped_plans_pass_the_field_check():
    for files, phantom in ((["etc/vistad.toml"], "helix"), (["etc/examples/flow.toml"], "flow"), (["etc/examples/sinusoid.toml"], "sinusoid")):
        cfg, ctx, _ = _effective(files, ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/{phantom}/plan.json"'])
        cfg.selection("actuation").create(ctx)
