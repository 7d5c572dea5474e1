"""Acceptance (#17, 2): `vistad twin route` writes a linear twin along a way through the tree."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vistad.cli import main
from vistad.twin.model import Twin

from .conftest import curve_distance_mm


def _route(tree_twin_path, tmp_path, *args) -> Twin:
    out = tmp_path / "route.json"
    assert main(["twin", "route", str(tree_twin_path), *args, "-o", str(out)]) == 0
    return Twin.load(out)


@pytest.mark.parametrize("leaf", ["E_A", "E_C", "E_D"])
def test_inlet_to_leaf_matches_the_true_path(tree, tree_twin, tree_twin_path, tmp_path, leaf):
    g = tree_twin.graph
    node = min(g.ends, key=lambda n: np.linalg.norm(n.position_mm - tree.nodes_mm[leaf])).id
    rt = _route(tree_twin_path, tmp_path, "--to-node", str(node))
    true_path = tree.path_phantom(leaf)
    err = curve_distance_mm(true_path, rt.centerline_mm)
    assert err.mean() < 0.3, err.mean()
    assert err.max() < 0.6
    assert rt.length_mm == pytest.approx(true_path.length_mm, rel=0.01)
    # the route record: one junction per bifurcation passed, at the true arc length
    chain = tree.path_to(leaf)
    assert len(rt.route["junctions"]) == len(chain) - 1
    s_true = np.cumsum([b.phantom().length_mm for b in chain])[:-1]
    for j, s in zip(rt.route["junctions"], s_true):
        assert j["s_mm"] == pytest.approx(s, abs=1.0)
        assert len(j["other_edges"]) == 1
        o = j["other_edges"][0]
        c = np.asarray(o["centerline_mm"])
        assert np.linalg.norm(c[0] - j["position_mm"]) < 1e-3      # starts at the junction
        assert 25.0 <= np.linalg.norm(np.diff(c, axis=0), axis=1).sum() <= 30.0 + 1e-3
        assert o["edge"] not in rt.route["edges"] and j["taken_edge"] in rt.route["edges"]
    # today's linear schema, milestones on the route
    assert rt.milestone_s_mm[0] == 0.0 and rt.milestone_s_mm[-1] == pytest.approx(rt.length_mm)
    assert len(rt.actuator_milestones) == rt.n_milestones
    np.testing.assert_allclose(rt.milestones_mm, rt.point_at(rt.milestone_s_mm), atol=2e-3)  # 4-decimal file


def test_junction_bend_does_not_collapse_the_spacing(tree, tree_twin, tree_twin_path, tmp_path):
    node = min(tree_twin.graph.ends, key=lambda n: np.linalg.norm(n.position_mm - tree.nodes_mm["E_A"])).id
    adaptive = _route(tree_twin_path, tmp_path, "--to-node", str(node))
    uniform = _route(tree_twin_path, tmp_path, "--to-node", str(node), "--spacing", "uniform")
    assert adaptive.provenance["route"]["spacing"] == "adaptive"
    assert adaptive.provenance["worst_mismatch_deg"] <= 18.26 + 1e-6
    # one uniform spacing is set by the 35 deg turn at the junction; adaptive keeps long gaps
    # elsewhere (route twins cap them at MAX_GAP_MM, so that a goal's cell ends near the goal)
    from vistad.twin.route import MAX_GAP_MM

    assert uniform.spacing_mm < 2.0
    assert float(np.max(np.diff(adaptive.milestone_s_mm))) > 0.9 * MAX_GAP_MM
    assert adaptive.n_milestones * 5 < uniform.n_milestones


def test_points_on_edges(tree, tree_twin_path, tmp_path):
    # from the trunk's middle to a point on D, 0.5 mm off the centerline
    p0 = tree.branch("T").phantom().point_at(20.0) + [0.0, 0.5, 0.0]
    p1 = tree.branch("D").phantom().point_at(25.0) + [0.0, 0.0, 0.4]
    rt = _route(tree_twin_path, tmp_path, "--from", ",".join(map(str, p0)), "--to", ",".join(map(str, p1)))
    assert rt.route["from"]["edge"] is not None and rt.route["to"]["edge"] is not None
    true_len = (45.0 - 20.0) + 30.0 + tree.branch("D").phantom().u_of_s(25.0) * 0 + 25.0
    assert rt.length_mm == pytest.approx(true_len, rel=0.01)
    assert len(rt.route["junctions"]) == 2
    assert np.linalg.norm(rt.centerline_mm[0] - tree.branch("T").phantom().point_at(20.0)) < 0.3


def test_bad_input_is_one_clear_line(tree_twin_path, tmp_path, capsys):
    out = tmp_path / "r.json"
    cases = [
        (["--to-node", "42"], "--to-node 42 is not a node of the tree; expected one of [0, 1, 2, 3, 4, 5]"),
        (["--to", "50,60,0"], "mm from the vessel tree"),
        (["--from", "0,0,40", "--to-node", "3"], "--from (0.0, 0.0, 40.0) mm is 40.0 mm from the vessel tree"),
        (["--to-node", "3", "--to", "1,2,3"], "expected exactly one of --to X,Y,Z and --to-node ID"),
        (["--to-node", "0"], "twin.json: the route starts and ends at node 0; expected two different places"),
    ]
    for args, text in cases:
        capsys.readouterr()
        assert main(["twin", "route", str(tree_twin_path), *args, "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("vistad: error: ") and text in err[0], err
        assert not out.exists()


def test_not_a_tree_twin(tmp_path, capsys):
    from tests.perception.twins import straight_twin

    lin = tmp_path / "linear.json"
    straight_twin().save(lin)
    assert main(["twin", "route", str(lin), "--to-node", "1", "-o", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"vistad: error: {lin}: no key 'graph': not a tree twin; expected a twin built from a lumen mesh by " \
                  "`vistad twin build` (this vistad keeps the vessel tree)"
    junk = tmp_path / "junk.json"
    junk.write_text(json.dumps({"hello": 1}))
    assert main(["twin", "route", str(junk), "--to-node", "1", "-o", str(tmp_path / "r.json")]) == 2
    assert capsys.readouterr().err.startswith("vistad: error: ")
