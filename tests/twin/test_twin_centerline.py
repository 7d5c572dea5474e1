"""Centerline accuracy on the golden phantoms, branches, inlet choice, point input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from structlog.testing import capture_logs

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin.centerline import (
    RESAMPLE_STEP_MM,
    centerline_from_mesh,
    centerline_from_points,
    estimate_lumen_radius_mm,
)

from .conftest import GOLDEN, curve_distance_mm, y_mesh


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_centerline_accuracy(golden_centerlines, name):
    ph, cl = golden_centerlines(name)
    d = curve_distance_mm(ph, cl.points_mm)
    assert d.mean() < 0.25, f"{name}: mean error {d.mean():.3f} mm"
    assert d.max() < 0.6, f"{name}: max error {d.max():.3f} mm"
    # the ends reach the true vessel ends (the skeleton alone stops ~1 radius short)
    assert np.linalg.norm(cl.points_mm[0] - ph.point_at(0.0)) < 0.6
    assert np.linalg.norm(cl.points_mm[-1] - ph.point_at(ph.length_mm)) < 0.6
    assert abs(cl.length_mm / ph.length_mm - 1.0) < 0.01, f"{name}: length {cl.length_mm:.2f} vs {ph.length_mm:.2f}"


@pytest.mark.parametrize("name", GOLDEN)
def test_default_pitch_is_quarter_radius_and_resampled(golden_centerlines, name):
    ph, cl = golden_centerlines(name)
    assert cl.lumen_radius_mm == pytest.approx(ph.lumen_radius_mm, rel=0.05)
    assert cl.pitch_mm == pytest.approx(cl.lumen_radius_mm / 4.0)
    step = np.linalg.norm(np.diff(cl.points_mm, axis=0), axis=1)
    assert step.max() <= RESAMPLE_STEP_MM + 1e-3
    assert step.min() >= 0.9 * step.max()  # uniform in arc length
    assert cl.branch_points_mm == ()
    assert cl.warnings == ()


def test_shipped_s_bend_with_its_kink(golden_centerlines):
    # the shipped phantom turns 90 deg abruptly after its second bend; a smooth lumen centerline
    # must cut that corner, so only the length criterion is loosened here (1 % -> 1.5 %)
    ph, cl = golden_centerlines("s_bend")
    d = curve_distance_mm(ph, cl.points_mm)
    assert d.mean() < 0.25 and d.max() < 0.6
    assert abs(cl.length_mm / ph.length_mm - 1.0) < 0.015


def test_helix_matches_paper_geometry(golden_centerlines):
    _, cl = golden_centerlines("helix")
    ext = cl.points_mm.max(axis=0) - cl.points_mm.min(axis=0)
    # centerline extents: 181 mm axial, 2 x 19 mm across (the mesh adds the 1.05 mm lumen)
    assert ext == pytest.approx([181.0, 38.0, 38.0], abs=0.5)
    assert cl.length_mm == pytest.approx(243.0, rel=0.01)


def test_estimate_lumen_radius_of_tube():
    mesh = get_phantom("straight").mesh()
    # 2V/A underestimates by the caps' area only: r L / (L + r) for a capped tube
    assert estimate_lumen_radius_mm(mesh) == pytest.approx(1.05 * 100 / 101.05, rel=0.01)


def test_inlet_reverses_the_path(golden_centerlines):
    ph, cl = golden_centerlines("arc")
    end = ph.point_at(ph.length_mm)
    rev = centerline_from_mesh(ph.mesh(), inlet_mm=end + 0.5)
    assert np.linalg.norm(rev.points_mm[0] - end) < 0.6
    assert np.linalg.norm(rev.points_mm[-1] - ph.point_at(0.0)) < 0.6
    assert rev.length_mm == pytest.approx(cl.length_mm, abs=0.2)


def test_branch_is_reported_and_the_tree_kept():
    with capture_logs() as logs:
        cl = centerline_from_mesh(y_mesh(), source="y.stl")
    assert len(cl.branch_points_mm) == 1
    assert np.linalg.norm(np.array(cl.branch_points_mm[0]) - [25.0, 0.0, 0.0]) < 3.0
    g = cl.graph
    assert len(g.ends) == 3 and len(g.junctions) == 1 and len(g.edges) == 3
    assert np.linalg.norm(g.junctions[0].position_mm - [25.0, 0.0, 0.0]) < 1.5
    assert any("branches" in w and "keeps the tree" in w for w in cl.warnings)
    # three equally wide ends: the inlet is a guess, and the warning says how to choose it
    assert any("equally wide" in w and "--inlet" in w for w in cl.warnings)
    ev = [e for e in logs if e["event"] == "centerline_branches"]
    assert len(ev) == 1 and ev[0]["log_level"] == "warning"
    # the guess is the end of the longest path that sorts first, E2 = (55, 30, 0); the route runs
    # from there to the farthest end along the tree, E1 = (60, 0, 0), through the junction
    assert np.linalg.norm(cl.points_mm[0] - [55.0, 30.0, 0.0]) < 0.6
    assert np.linalg.norm(cl.points_mm[-1] - [60.0, 0.0, 0.0]) < 0.6
    assert cl.length_mm == pytest.approx(35.0 + 30.0 * math.sqrt(2), abs=1.0)
    # the edges meet exactly at the junction node
    for e in g.edges:
        assert np.linalg.norm(e.centerline_mm[0] - g.node(e.from_node).position_mm) < 1e-9
        assert np.linalg.norm(e.centerline_mm[-1] - g.node(e.to_node).position_mm) < 1e-9


def test_branch_with_inlet_starts_there():
    cl = centerline_from_mesh(y_mesh(), inlet_mm=(-1.0, 0.0, 0.0))
    assert np.linalg.norm(cl.points_mm[0] - [0.0, 0.0, 0.0]) < 0.6
    # the farthest end from E0 along the tree is E2 (25 + 42.4 mm) rather than E1 (60 mm)
    assert np.linalg.norm(cl.points_mm[-1] - [55.0, 30.0, 0.0]) < 0.6


def test_too_fine_pitch_is_refused():
    with pytest.raises(InputError, match="voxels"):
        centerline_from_mesh(get_phantom("straight").mesh(), pitch_mm=0.005, source="h.stl")


def test_coarse_pitch_warns():
    with capture_logs() as logs:
        cl = centerline_from_mesh(get_phantom("straight").mesh(), pitch_mm=1.2)
    assert any(e["event"] == "centerline_coarse_pitch" for e in logs)
    assert any("exceeds the lumen radius" in w for w in cl.warnings)


def test_points_input_skips_voxels():
    ph = get_phantom("helix")
    cl = centerline_from_points(ph.sample(2.0))
    assert cl.pitch_mm is None and cl.details["method"] == "points"
    d = curve_distance_mm(ph, cl.points_mm)
    assert d.max() < 0.02
    assert cl.length_mm == pytest.approx(ph.length_mm, rel=1e-4)


def test_points_inlet_and_bad_points():
    ph = get_phantom("arc")
    cl = centerline_from_points(ph.sample(1.0), inlet_mm=ph.point_at(ph.length_mm))
    assert np.allclose(cl.points_mm[0], ph.point_at(ph.length_mm), atol=1e-6)
    with pytest.raises(InputError, match="NaN"):
        centerline_from_points(np.array([[0, 0, 0], [np.nan, 1, 1.0]]))
    with pytest.raises(InputError, match="fewer than 2 distinct"):
        centerline_from_points(np.zeros((5, 3)))
    with pytest.raises(InputError, match="x, y, z"):
        centerline_from_points(np.zeros((5, 2)))


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_spacing_and_milestone_count(golden_centerlines, name):
    from vistad.twin.spacing import choose_spacing, milestones_at

    ph, cl = golden_centerlines(name)
    twin_rule = choose_spacing(cl.points_mm)
    true_rule = choose_spacing(ph.sample(0.25))
    # the mesh-derived centerline is smooth enough that the rule lands near the analytic answer
    assert twin_rule.spacing_mm >= 0.75 * true_rule.spacing_mm
    assert twin_rule.spacing_mm <= true_rule.spacing_mm + 0.5
    ms, _ = milestones_at(cl.points_mm, twin_rule.spacing_mm)
    assert abs(len(ms) - (math.floor(cl.length_mm / twin_rule.spacing_mm) + 1)) <= 1
    assert ms[0] == 0.0
