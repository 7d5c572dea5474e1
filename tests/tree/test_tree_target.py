"""[navigation] target: validated in the config (one line naming the key, the value and what was
expected), the route twin built at start-up from the branched twin, aimed along the taken
branch before each junction; the API's goal by node id."""

from __future__ import annotations

import numpy as np
import pytest

from tests.bench.test_closed_loop import REPO
from vistad.cli import main
from vistad.errors import InputError
from vistad.twin.model import Twin
from vistad.twin.route import MAX_GAP_MM, milestone_of_node, navigation_twin, parse_target

TREE_TWIN = REPO / "etc/phantoms/tree/twin.json"


@pytest.fixture(scope="module")
def tree_graph_twin():
    return Twin.load(TREE_TWIN)


@pytest.mark.parametrize("value, shown", [('"abc"', "'abc'"), ("-3", "-3"), ('"1,2"', "'1,2'"), ('"1,2,nan"', "'1,2,nan'")])
def test_bad_target_is_one_line_naming_key_value_and_expectation(tmp_path, capsys, value, shown):
    cfg = tmp_path / "t.toml"
    cfg.write_text(f"[navigation]\ntarget = {value}\n")
    assert main(["check-config", "-c", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("vistad: error: ") and str(cfg) in err[0] and f"[navigation] target = {shown}" in err[0]
    assert "expected a node id" in err[0] and '"X,Y,Z"' in err[0]


def test_parse_target_forms():
    assert parse_target(4, "f") == 4 and parse_target("4", "f") == 4
    assert parse_target(" 10.5, 2, -1 ", "f") == (10.5, 2.0, -1.0)
    for bad in (True, 1.5, [1, 2, 3], "x,y,z"):
        with pytest.raises(InputError, match=r"f: \[navigation\] target = "):
            parse_target(bad, "f")


def test_target_errors_at_start_up_name_the_key(tree_graph_twin):
    with pytest.raises(InputError, match=r"cfg.toml: \[navigation\] target = 9 is not a node of the tree; expected one of \[0, 1, 2, 3, 4, 5\]"):
        navigation_twin(tree_graph_twin, 9, source="cfg.toml")
    with pytest.raises(InputError, match=r"cfg.toml: \[navigation\] target = .* mm from the vessel tree"):
        navigation_twin(tree_graph_twin, "500,0,0", source="cfg.toml")
    with pytest.raises(InputError, match="is the inlet"):
        navigation_twin(tree_graph_twin, 0, source="cfg.toml")
    helix = Twin.load(REPO / "etc/phantoms/helix/twin.json")
    with pytest.raises(InputError, match=r"target = 3: the twin has no vessel tree"):
        navigation_twin(helix, 3, source="cfg.toml")
    assert navigation_twin(helix, None, source="cfg.toml") is helix


@pytest.mark.parametrize("leaf", [3, 4, 5])
def test_route_twin_aims_the_field_along_the_taken_branch_before_each_junction(tree_graph_twin, leaf):
    r = navigation_twin(tree_graph_twin, leaf, source="t", aim_mm=5.0)
    plain = navigation_twin(tree_graph_twin, leaf, source="t", aim_mm=0.0)
    assert plain.provenance["route"]["aimed_milestones"] == []
    ms = r.milestone_s_mm
    assert np.diff(ms).max() <= MAX_GAP_MM + 1e-6 and np.diff(plain.milestone_s_mm).max() <= MAX_GAP_MM + 1e-6
    aimed = set(r.provenance["route"]["aimed_milestones"])
    for j in r.route["junctions"]:
        s_j = j["s_mm"]
        # the taken branch's direction: the route's chord from 0.5 to 3 mm past the junction
        d = r.point_at(s_j + 3.0) - r.point_at(s_j + 0.5)
        d /= np.linalg.norm(d)
        before = [i for i in range(r.n_milestones) if s_j - 6.0 <= ms[i] < s_j]
        assert before, (s_j, ms)   # a milestone within 6 mm before every junction
        for i in before:
            assert i in aimed
            a = r.actuator_milestones[i]
            assert float(np.dot(a.field_axis, d)) > 0.999            # aimed along the taken branch
            # ... which the route's own tangent there is not (the fork turns by 25-35 deg)
            assert np.degrees(np.arccos(np.clip(np.dot(r.tangent_at(ms[i]), d), -1, 1))) > 15.0
        # without aiming the field follows the route's tangent there
        i0 = int(np.searchsorted(plain.milestone_s_mm, s_j)) - 1
        assert float(np.dot(plain.actuator_milestones[i0].field_axis, d)) < 0.97
    # the route file round-trips (schema checked on load)
    assert Twin.from_json(r.to_json()).n_milestones == r.n_milestones


def test_goal_by_node_id(tree_graph_twin):
    r = navigation_twin(tree_graph_twin, 4, source="t")
    nodes = r.route["nodes"]
    assert milestone_of_node(r, nodes[-1]) == r.n_milestones - 1 and milestone_of_node(r, nodes[0]) == 0
    k = milestone_of_node(r, nodes[1])        # the first junction
    assert isinstance(k, int) and abs(r.milestone_s_mm[k] - r.route["junctions"][0]["s_mm"]) < 5.0
    assert "not on the route" in milestone_of_node(r, 3)
    assert "expected an integer node id" in milestone_of_node(r, "2")
    assert "no route" in milestone_of_node(Twin.load(REPO / "etc/phantoms/helix/twin.json"), 1)


def test_search_polyline_covers_the_route_and_every_branch_not_taken(tree_graph_twin):
    from scipy.spatial import cKDTree

    from vistad.twin.route import search_polyline

    r = navigation_twin(tree_graph_twin, 3, source="t")    # inlet -> A: B (edge 1) not taken at J1
    pts, s = search_polyline(r)
    assert len(pts) == len(s) and np.all(np.isfinite(pts))
    # every route point and every kept branch point is on it
    near = cKDTree(pts)
    assert float(near.query(r.centerline_mm)[0].max()) < 1e-9
    b = np.asarray(r.route["junctions"][0]["other_edges"][0]["centerline_mm"])
    assert float(near.query(b)[0].max()) < 1e-9
    # and no segment jumps across the tree: consecutive points are neighbours on it
    assert float(np.linalg.norm(np.diff(pts, axis=0), axis=1).max()) < 2.0
    # without a route, the centerline itself
    helix = Twin.load(REPO / "etc/phantoms/helix/twin.json")
    p2, s2 = search_polyline(helix)
    assert np.array_equal(p2, helix.centerline_mm) and np.array_equal(s2, helix.centerline_s_mm)


def test_check_config_builds_the_route_as_the_daemon_does(capsys):
    cfg = str(REPO / "etc/examples/tree.toml")
    assert main(["check-config", "-c", cfg, "--set", "navigation.target=9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"vistad: error: {cfg}: [navigation] target = 9 is not a node of the tree; expected one of [0, 1, 2, 3, 4, 5] "
                   "(`vistad twin show` draws them)"]


def test_the_detectors_search_band_covers_the_branches_not_taken(tree_graph_twin):
    """A robot that took a wrong turn must still be searched for (or the localizer cannot flag
    it): the detectors' band (CenterlineBand) on a route twin covers the first centimetres of
    every branch not taken; a twin without a route keeps the centerline alone."""
    from vistad.plugins.detectors.roi import CenterlineBand
    from vistad.twin.projection import load_registration

    proj = load_registration(REPO / "etc/phantoms/tree/registration.json")
    r = navigation_twin(tree_graph_twin, 3, source="t")    # inlet -> A: B (edge 1) not taken at J1
    j = r.route["junctions"][0]
    branch = np.asarray(j["other_edges"][0]["centerline_mm"])
    s_b = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(branch, axis=0), axis=1))])
    inside = branch[np.searchsorted(s_b, min(8.0, s_b[-1] - 0.5))]    # 8 mm into the wrong branch
    u, v = (float(x) for x in np.asarray(proj.project(inside[None, :]))[0])
    band = CenterlineBand.from_twin(r, proj, half_width_mm=2.0)
    d_px, s_mm = band.nearest(u, v)
    assert band.contains(u, v) and d_px < 1.0
    assert s_mm == pytest.approx(float(j["s_mm"]), abs=1e-6)        # a branch point carries its junction's s
    w, h = proj.image_size
    assert band.mask(w, h)[int(round(v)), int(round(u))] == 255
    # the route alone (no junctions): the wrong branch 8 mm in is outside the band
    plain = CenterlineBand(band.points_px, band.s_mm, band.mm_per_px, 2.0)
    assert not plain.contains(u, v)
    # uv_at still follows the route
    assert band.uv_at(float(j["s_mm"]) - 5.0) == plain.uv_at(float(j["s_mm"]) - 5.0)
