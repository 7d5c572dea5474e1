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
    cmds = [act.request("start", st, st.t)]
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
