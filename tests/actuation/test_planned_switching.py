"""The planned strategy's pose switching cannot flip-flop, and its start-up plan comes from the
effective config (review of #16): a plan or a guard_mm under which the 'ahead' and 'behind' rules
undo each other is refused at start-up; a consistent plan moves the arm once past a switch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.actuation.helpers import Feed, make_ctx, make_twin
from vistad.errors import ConfigError
from vistad.plugins.actuation.planned import PlannedActuation
from vistad.twin.magnet import spin_axis_for
from vistad.twin.plan import twin_id

# the crafted straight-twin plans hold the field within ~28 deg of the tangent over their feasible
# ranges (magnet 90 mm above the line, ranges +-28 mm): consistent with retention 0.85 (31.8 deg),
# which the load-time field check (rev16 F4) holds them to
FIXTURE_RETENTION = 0.85


REPO = Path(__file__).resolve().parents[2]
POSES = [(17.0, 0.0, 90.0), (52.0, 0.0, 90.0), (85.0, 0.0, 90.0)]


def _plan_json(twin, feasible, switch=(35.0, 70.0), h=1.5):
    out = []
    for k, (P, (fa, fb)) in enumerate(zip(POSES, feasible)):
        P = np.asarray(P, float)
        w = spin_axis_for(np.array([P[0], 0.0, 0.0]) - P, np.array([1.0, 0.0, 0.0]))
        a = 0.0 if k == 0 else switch[k - 1]
        b = twin.length_mm if k == len(POSES) - 1 else switch[k]
        out.append({"position_mm": list(map(float, P)), "spin_axis": list(map(float, w)), "motor_sign": 1,
                    "stretch_mm": [a, b], "feasible_mm": [fa, fb], "worst_mismatch_deg": 30.0, "min_field_mT": 10.0,
                    "distance_mm": [90.0, 100.0], "max_pull_mN": 0.1, "joints_deg": None})
    s = list(np.arange(0.0, twin.length_mm + 0.5, 1.0))
    return {"format": "vistad-plan", "format_version": 1, "twin_id": twin_id(twin), "length_mm": twin.length_mm,
            "poses": out, "switch_s_mm": list(switch), "hysteresis_mm": h,
            "retention_along_s": {"s_mm": s, "mismatch_deg": [10.0] * len(s)}, "options": {}}


def _make(twin, tmp_path, raw, **opts):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(raw))
    ctx, _ = make_ctx(twin)
    return PlannedActuation(PlannedActuation.Options(plan=str(p), **{"retention": FIXTURE_RETENTION, **opts}), ctx)


@pytest.fixture
def straight():
    return make_twin("straight", 5.0)


GOOD = ((0.0, 45.0), (25.0, 80.0), (60.0, 100.0))


def test_a_guard_wider_than_the_overlap_is_refused(straight, tmp_path):
    # past the switch (35 + 1.5) s = 37 would also be 'behind' pose 1 (25 + 15): every frame a move
    with pytest.raises(ConfigError, match="flip back and forth.*guard_mm"):
        _make(straight, tmp_path, _plan_json(straight, GOOD), guard_mm=15.0)


def test_a_plan_whose_next_pose_is_feasible_only_past_the_switch_is_refused(straight, tmp_path):
    # refused at reading: the feasible range must contain the stretch (and so the switch point)
    with pytest.raises(ConfigError, match=r"key 'poses\[1\].feasible_mm' = \[36.2, 80.0\], expected a range containing"):
        _make(straight, tmp_path, _plan_json(straight, ((0.0, 45.0), (36.2, 80.0), (60.0, 100.0))))


def test_a_plan_whose_pose_ends_before_the_switch_back_is_refused(straight, tmp_path):
    with pytest.raises(ConfigError, match=r"key 'poses\[0\].feasible_mm' = \[0.0, 34.0\], expected a range containing"):
        _make(straight, tmp_path, _plan_json(straight, ((0.0, 34.0), (25.0, 80.0), (60.0, 100.0))))


@pytest.mark.parametrize("s_mm", [37.0, 40.0, 72.0])
def test_past_a_switch_the_arm_moves_once_at_a_fixed_s(straight, tmp_path, s_mm):
    act = _make(straight, tmp_path, _plan_json(straight, GOOD))
    feed = Feed(straight)
    act.request("start", feed.at(30.0), feed.t)
    moves = []
    for _ in range(12):
        c = act.on_state(feed.at(s_mm), feed.t)
        if c is not None and c.arm_move:
            moves.append(tuple(np.round(c.position_mm, 1)))
    # one pose per call (rev16 F5): s = 72 crosses two switches, so two moves (pose 1, then 2),
    # never one back
    assert len(moves) == len(set(moves)) <= (2 if s_mm > 70.0 else 1), f"the arm alternated between poses at s = {s_mm} mm: {moves}"


def _effective(files, sets):
    from vistad.bus import Bus
    from vistad.clock import ManualClock
    from vistad.config import load_layered
    from vistad.loop.pipeline import make_context

    cfg = load_layered([REPO / f for f in files], sets)
    return cfg, make_context(cfg, ManualClock(), Bus(), lambda f: None, {})


def test_a_loaded_plan_outside_the_effective_band_is_refused_at_start_up():
    """flow.toml ships a PLAN.json made for 60..130 mm; narrowed by --set, it is refused with one
    line (it used to load, and the validator HOLDs the first command that used such a pose)."""
    cfg, ctx = _effective(["etc/examples/flow.toml"], ["safety.max_distance_mm=100.0"])
    with pytest.raises(ConfigError, match=r"key 'options.max_distance_mm' = 130.0, but the effective config has \[safety\] max_distance_mm = 100"):
        cfg.selection("actuation").create(ctx)


@pytest.mark.slow
def test_the_start_up_plan_uses_the_effective_config_not_only_the_last_file():
    """No PLAN.json: the plan made at start-up honours a --set that narrows the distance band.
    The helix cannot be covered within 60..120 mm from this cell, so start-up refuses with one
    line (it used to plan with the file's 130 mm and let the validator HOLD mid-run)."""
    cfg, ctx = _effective(["etc/vistad.toml"], ["actuation.use=planned", "safety.max_distance_mm=120.0"])
    # the line names the move limit between poses too (a user's likeliest fix after the band)
    with pytest.raises(ConfigError, match=r"\[actuation.planned\]: plan: no reachable magnet pose .*at most 35 mm from "
                       r"the previous pose .*or a larger \[safety\] max_step_mm"):
        cfg.selection("actuation").create(ctx)
