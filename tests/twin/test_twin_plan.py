"""Field-aware placement: the plan keeps the field axis at the robot within tolerance along the
whole path with few poses, respects band/workspace/reach, and its file is strict and checked."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import argparse

from vistad.twin import commands
from vistad.errors import InputError
from vistad.io import kinematics
from vistad.sim.field import field_at_robot
from vistad.sim.phantoms import get_phantom
from vistad.twin.build import twin_from_points
from vistad.twin.fieldmodel import evaluate
from vistad.twin.model import Twin
from vistad.twin.plan import Plan, PlanOptions, options_from_config, plan_twin, twin_id

REPO = Path(__file__).resolve().parents[2]


def cli_main(argv: list[str]) -> int:
    """The twin commands through argparse (not vistad.cli.main, which configures logging on the
    captured stdout for the rest of the session)."""
    p = argparse.ArgumentParser(prog="vistad")
    commands.register(p.add_subparsers(dest="command"))
    args = p.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def arc_twin():
    return twin_from_points(get_phantom("arc").sample(0.5), spacing_mm=5.0)


@pytest.fixture(scope="module")
def arc_plan(arc_twin):
    return plan_twin(arc_twin, PlanOptions(max_move_mm=150.0))


def test_field_model_agrees_with_the_simulators_sampled_field():
    """Two independent implementations of the rotating dipole (planner: closed form; simulator:
    phase-sampled) agree on the rotation axis and the weakest rotating field."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        robot = rng.normal(0, 20, 3)
        magnet = robot + rng.normal(0, 1, 3) / 1.0 * 0 + 90.0 * (lambda v: v / np.linalg.norm(v))(rng.normal(0, 1, 3))
        spin = rng.normal(0, 1, 3)
        spin /= np.linalg.norm(spin)
        t = rng.normal(0, 1, 3)
        t /= np.linalg.norm(t)
        ev = evaluate(magnet[None], spin[None], robot[None], t[None], magnet_moment_Am2=143.0, robot_moment_Am2=6e-4,
                      sense=np.array([1.0]), with_pull=False)
        sim = field_at_robot(robot, t, magnet, spin)
        assert min(ev["mismatch_deg"][0, 0], 180 - ev["mismatch_deg"][0, 0]) == pytest.approx(sim.theta_deg, abs=0.05)
        assert ev["distance_mm"][0, 0] == pytest.approx(sim.sample.distance_mm, abs=1e-6)


def test_plan_covers_the_path_within_tolerance(arc_plan, arc_twin):
    p = arc_plan
    tol = PlanOptions().tolerance_deg
    assert 1 <= len(p.poses) < arc_twin.n_milestones
    assert p.worst_mismatch_deg <= tol + 1e-6
    assert p.min_retention >= 0.95
    assert p.profile_s_mm[0] == 0.0 and p.profile_s_mm[-1] == pytest.approx(arc_twin.length_mm)
    # stretches chain: each switch point lies inside both neighbouring poses' feasible ranges,
    # hysteresis included
    for j, s in enumerate(p.switch_s_mm):
        a, b = p.poses[j], p.poses[j + 1]
        assert a.feasible_to_mm >= s + p.hysteresis_mm
        assert b.feasible_from_mm <= s - p.hysteresis_mm
    for pose in p.poses:
        lo, hi = pose.distance_mm
        assert 65.0 - 1e-6 <= lo and hi <= 125.0 + 1e-6
        assert pose.min_field_mT >= 8.0 - 1e-6


def test_pose_index_has_hysteresis(arc_plan):
    p = arc_plan
    if len(p.poses) < 2:
        pytest.skip("one pose covers the arc")
    s, h = p.switch_s_mm[0], p.hysteresis_mm
    assert p.pose_index(s + 0.5 * h, 0) == 0
    assert p.pose_index(s + 1.01 * h, 0) == 1
    assert p.pose_index(s - 0.5 * h, 1) == 1
    assert p.pose_index(s - 1.01 * h, 1) == 0
    assert p.pose_index(s - 0.1, None) == 0


def test_plan_file_roundtrip_is_strict_and_checked(arc_plan, arc_twin, tmp_path):
    path = tmp_path / "plan.json"
    arc_plan.save(path)
    text = path.read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    back = Plan.load(path, twin=arc_twin)
    assert len(back.poses) == len(arc_plan.poses)
    assert np.allclose(back.poses[0].position_mm, arc_plan.poses[0].position_mm, atol=1e-3)
    other = twin_from_points(get_phantom("straight").sample(0.5), spacing_mm=5.0)
    with pytest.raises(InputError, match="twin_id"):
        Plan.load(path, twin=other)
    raw = json.loads(text)
    raw["poses"][0]["spin_axis"] = [0.0, 0.0, 2.0]
    with pytest.raises(InputError, match="unit"):
        Plan.from_json(raw, "bad.json")
    with pytest.raises(InputError, match="not a vistad plan"):
        Plan.from_json({"format": "other"}, "bad.json")


def test_impossible_band_is_one_clear_error(arc_twin):
    with pytest.raises(InputError, match="distance band"):
        plan_twin(arc_twin, PlanOptions(min_distance_mm=100.0, max_distance_mm=105.0))


def test_shipped_helix_plan_meets_the_acceptance_numbers():
    twin = Twin.load(REPO / "etc/phantoms/helix/twin.json")
    plan = Plan.load(REPO / "etc/phantoms/helix/plan.json", twin=twin)
    assert 2 * len(plan.poses) - 1 <= 10          # arm movements forward + back (stretch goal)
    assert plan.min_retention >= 0.95             # everywhere along the path, in the plan
    # every pose is reachable: its joints put the magnet where the plan says
    cfg = options_from_config(REPO / "etc/vistad.toml")
    M_bt, M_fm = np.asarray(cfg.base_from_twin), np.asarray(cfg.flange_to_magnet)
    for pose in plan.poses:
        q = np.radians(pose.joints_deg)
        assert kinematics.within_limits(q, math.radians(9.9))
        M = np.linalg.inv(M_bt) @ kinematics.fk(q) @ M_fm
        assert np.allclose(M[:3, 3], pose.position_mm, atol=0.5)
        assert abs(float(M[:3, 2] @ pose.spin_axis)) == pytest.approx(1.0, abs=1e-3)


def test_options_from_config_read_band_workspace_cell_and_move_limit():
    o = options_from_config(REPO / "etc/examples/flow.toml")
    assert (o.min_distance_mm, o.max_distance_mm) == (60.0, 130.0)
    assert o.workspace_min_mm == (-150.0, -165.0, -150.0)
    assert o.max_move_mm == pytest.approx(132.0)   # max_step_mm 150 less the 18 mm stall shift (flow.toml [actuation.planned])
    assert o.base_from_twin is not None and o.flange_to_magnet is not None


@pytest.mark.slow
def test_cli_plan_writes_plan_and_png(tmp_path, capsys):
    twin = twin_from_points(get_phantom("arc").sample(0.5), spacing_mm=5.0)
    tp = tmp_path / "twin.json"
    twin.save(tp)
    out, png = tmp_path / "plan.json", tmp_path / "mismatch.png"
    assert cli_main(["twin", "plan", str(tp), "-o", str(out), "--png", str(png)]) == 0
    text = capsys.readouterr().out
    assert "poses" in text and "worst mismatch" in text
    assert Plan.load(out, twin=Twin.load(tp)).min_retention >= 0.95
    assert png.stat().st_size > 5000
