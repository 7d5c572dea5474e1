"""PLAN.json read strictly and compared with the config (rev15 #1, #4, #5: each failed before the
strict reader), kept from the safety review with the messages they now get."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.actuation.helpers import Feed, make_ctx, make_twin
from vistad.errors import ConfigError, InputError
from vistad.plugins.actuation.planned import PlannedActuation
from vistad.twin.magnet import spin_axis_for
from vistad.twin.plan import twin_id

# the crafted straight-twin plans hold the field within ~28 deg of the tangent over their feasible
# ranges (magnet 90 mm above the line, ranges +-28 mm): consistent with retention 0.85 (31.8 deg),
# which the load-time field check (rev16 F4) holds them to
FIXTURE_RETENTION = 0.85



def _plan_json(twin, *, poses=None, switch=(50.0,), h=1.5, feasible=((0.0, 60.0), (40.0, 100.0)), length=None):
    if poses is None:
        poses = [(25.0, 0.0, 90.0), (75.0, 0.0, 90.0)]
    out = []
    for k, (P, (fa, fb)) in enumerate(zip(poses, feasible)):
        P = np.asarray(P, float)
        robot = np.array([P[0], 0.0, 0.0])
        w = spin_axis_for(robot - P, np.array([1.0, 0.0, 0.0]))
        a = 0.0 if k == 0 else switch[k - 1]
        b = twin.length_mm if k == len(poses) - 1 else switch[k]
        out.append({"position_mm": list(map(float, P)), "spin_axis": list(map(float, w)), "motor_sign": 1,
                    "stretch_mm": [a, b], "feasible_mm": [fa, fb], "worst_mismatch_deg": 30.0, "min_field_mT": 10.0,
                    "distance_mm": [90.0, 100.0], "max_pull_mN": 0.1, "joints_deg": None})
    s = list(np.arange(0.0, twin.length_mm + 0.5, 1.0))
    return {"format": "vistad-plan", "format_version": 1, "twin_id": twin_id(twin),
            "length_mm": twin.length_mm if length is None else length, "poses": out,
            "switch_s_mm": list(switch), "hysteresis_mm": h,
            "retention_along_s": {"s_mm": s, "mismatch_deg": [10.0] * len(s)}, "options": {}}


def _load(twin, tmp_path, raw, text=None, **opts):
    p = tmp_path / "plan.json"
    p.write_text(text if text is not None else json.dumps(raw))
    ctx, faults = make_ctx(twin)
    return PlannedActuation(PlannedActuation.Options(plan=str(p), **{"retention": FIXTURE_RETENTION, **opts}), ctx), faults


@pytest.fixture
def straight():
    return make_twin("straight", 5.0)


def test_crafted_plan_itself_loads(straight, tmp_path):
    # control: the crafted plan is accepted (so the refusals below are about the bad value only)
    _load(straight, tmp_path, _plan_json(straight))


@pytest.mark.parametrize("what", ["switch_nan", "feasible_nan", "length_nan", "mismatch_nan_key"])
def test_nan_in_plan_is_refused(straight, tmp_path, what):
    raw = _plan_json(straight)
    if what == "switch_nan":
        text = json.dumps(raw).replace('"switch_s_mm": [50.0]', '"switch_s_mm": [NaN]')
    elif what == "feasible_nan":
        text = json.dumps(raw).replace('"feasible_mm": [40.0, 100.0]', '"feasible_mm": [NaN, NaN]')
    elif what == "length_nan":
        text = json.dumps(raw).replace('"length_mm": 100.0', '"length_mm": NaN')
    else:
        text = json.dumps(raw).replace('"worst_mismatch_deg": 30.0', '"worst_mismatch_deg": Infinity', 1)
    with pytest.raises(ConfigError, match="plan"):
        _load(straight, tmp_path, None, text=text)


def test_pose_outside_the_workspace_or_band_is_refused_at_load(straight, tmp_path):
    raw = _plan_json(straight, poses=[(25.0, 0.0, 5000.0), (75.0, 0.0, 90.0)])
    with pytest.raises(ConfigError, match=r"poses\[0\]"):
        _load(straight, tmp_path, raw)


def test_pose_inside_the_vessel_is_refused_at_load(straight, tmp_path):
    # 10 mm from the robot: far inside min_distance_mm
    raw = _plan_json(straight, poses=[(25.0, 0.0, 10.0), (75.0, 0.0, 90.0)])
    with pytest.raises(ConfigError, match=r"poses\[0\]"):
        _load(straight, tmp_path, raw)


def test_switch_point_outside_the_twin_is_refused(straight, tmp_path):
    raw = _plan_json(straight, switch=(-40.0,))
    # the crafted stretches follow the switch point: [0, -40] is refused first
    with pytest.raises(ConfigError, match=r"key 'poses\[0\].stretch_mm' = \[0.0, -40.0\], expected"):
        _load(straight, tmp_path, raw)


def test_plan_length_must_match_the_twin(straight, tmp_path):
    raw = _plan_json(straight, length=250.0)
    with pytest.raises(ConfigError, match="length_mm"):
        _load(straight, tmp_path, raw)


def test_guard_wider_than_the_hysteresis_flip_flops_the_arm(straight, tmp_path):
    """Forward leg, pose 0 -> 1 once s > switch + h (51.5); pose 1 is left BACKWARD once
    s < feasible_from(1) + guard_mm. With guard_mm = 15 (no upper bound on the option) and a
    generated-looking feasible range starting at 40 mm, every s in (51.5, 55) satisfies both:
    the arm alternates between the two poses on consecutive frames."""
    raw = _plan_json(straight, poses=[(17.0, 0.0, 90.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)], switch=(35.0, 70.0),
                     feasible=((0.0, 45.0), (25.0, 80.0), (60.0, 100.0)))
    try:
        act, faults = _load(straight, tmp_path, raw, guard_mm=15.0)
    except ConfigError as e:
        assert "flip back and forth" in str(e)
        return   # refused at start-up: fine
    feed = Feed(straight)
    act.request("start", feed.at(30.0), feed.t)
    moves = []
    for _ in range(10):
        c = act.on_state(feed.at(37.0), feed.t)
        if c is not None and c.arm_move:
            moves.append(tuple(np.round(c.position_mm, 1)))
    assert len(moves) <= 1, f"arm moved {len(moves)} times with the robot still at s = 52 mm: {moves}"


def test_a_plan_whose_feasible_range_starts_after_the_switch_is_refused(straight, tmp_path):
    # the same flip-flop with the default guard_mm, from a plan whose pose 1 is feasible only from 51 mm
    raw = _plan_json(straight, poses=[(17.0, 0.0, 90.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)], switch=(35.0, 70.0),
                     feasible=((0.0, 45.0), (36.2, 80.0), (60.0, 100.0)))
    try:
        act, _ = _load(straight, tmp_path, raw)
    except ConfigError:
        return   # refused at load: fine
    feed = Feed(straight)
    act.request("start", feed.at(30.0), feed.t)
    moves = 0
    for _ in range(10):
        c = act.on_state(feed.at(36.6), feed.t)
        moves += int(c is not None and c.arm_move)
    assert moves <= 1, f"accepted, and the arm moved {moves} times at a fixed s"


def test_a_plan_made_for_another_cell_or_band_is_detected(straight, tmp_path):
    """PLAN.json records the cell (base_from_twin) and band it was planned for; only twin_id is
    compared. A plan for another cell / a wider band loads into a config whose [output.fri]
    base_from_twin and [safety] band differ."""
    from pathlib import Path
    raw = _plan_json(straight)
    raw["options"] = {"min_distance_mm": 20.0, "max_distance_mm": 400.0,
                      "base_from_twin": [[1.0, 0, 0, 0.0], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.0], [0, 0, 0, 1.0]]}
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(raw))
    ctx, _ = make_ctx(straight)
    ctx.config_path = Path(__file__).resolve().parents[2] / "etc/examples/flow.toml"   # base_from_twin 471.59, 0.035, 190.41; band 60..130
    with pytest.raises(ConfigError, match="base_from_twin|cell|distance"):
        PlannedActuation(PlannedActuation.Options(plan=str(p)), ctx)
