"""Acceptance (#17, 1): `vistad twin build` on a tree mesh keeps the tree.

The tree phantom (vistad.sim.phantoms ``tree``): a 45 mm trunk (radius 1.25 mm, the inlet at
the origin), a first bifurcation into A (40 mm) and B (30 mm), a second at B's end into C and D
(35 mm each), deflections of 25-35 deg, C and D leaving the x-y plane. Its mesh is the union of
the tubes by marching cubes (what a segmentation gives). Ground truth: the analytic branch curves.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from vistad.twin.build import build_twin
from vistad.twin.model import Twin

from .conftest import curve_distance_mm


def test_two_junctions_four_ends(tree, tree_twin):
    g = tree_twin.graph
    assert len(g.ends) == 4 and len(g.junctions) == 2 and len(g.edges) == 5
    truth = tree.nodes_mm
    for name in tree.junctions:
        err = min(np.linalg.norm(n.position_mm - truth[name]) for n in g.junctions)
        assert err < 1.5, (name, err)
    for name in tree.ends:
        err = min(np.linalg.norm(n.position_mm - truth[name]) for n in g.ends)
        assert err < 1.0, (name, err)


def test_every_branch_matched_by_an_edge(tree, tree_twin):
    g = tree_twin.graph
    used = set()
    for b in tree.branches:
        ph = b.phantom()
        errs = {e.id: float(curve_distance_mm(ph, e.centerline_mm).mean()) for e in g.edges}
        best = min(errs, key=errs.get)
        assert errs[best] < 0.3, (b.name, errs)
        assert best not in used
        used.add(best)
        e = g.edge(best)
        assert e.length_mm == pytest.approx(ph.length_mm, rel=0.02)
        assert e.radius_mm == pytest.approx(b.radius_mm, rel=0.05)
        # the edge's own centerline is near the branch everywhere, not just on average
        assert curve_distance_mm(ph, e.centerline_mm).max() < 0.5


def test_edges_meet_at_nodes_and_are_resampled(tree_twin):
    g = tree_twin.graph
    for e in g.edges:
        assert np.linalg.norm(e.centerline_mm[0] - g.node(e.from_node).position_mm) < 1e-3
        assert np.linalg.norm(e.centerline_mm[-1] - g.node(e.to_node).position_mm) < 1e-3
        assert np.linalg.norm(np.diff(e.centerline_mm, axis=0), axis=1).max() <= 0.5
    # numbered outward from the inlet: node 0 is the inlet end, every edge runs away from it
    assert g.inlet == 0 and g.node(0).kind == "end"
    d = g.distances_from(0)
    assert all(d[e.from_node] < d[e.to_node] for e in g.edges)


def test_default_route_inlet_to_farthest_end(tree, tree_twin):
    g = tree_twin.graph
    truth = tree.nodes_mm
    # the widest end is the trunk's start: the route starts there, never at a leaf
    assert np.linalg.norm(tree_twin.centerline_mm[0] - truth["inlet"]) < 0.6
    dist = g.distances_from(0)
    far = max((n.id for n in g.ends if n.id != 0), key=lambda n: dist[n])
    assert np.linalg.norm(tree_twin.centerline_mm[-1] - g.node(far).position_mm) < 1e-3
    assert tree_twin.route["nodes"][0] == 0 and tree_twin.route["nodes"][-1] == far
    assert len(tree_twin.route["junctions"]) == 2
    # adaptive milestones: the junction bends do not drive the whole route to the 0.3 mm floor
    assert tree_twin.provenance["spacing"]["rule"].startswith("adaptive")
    assert tree_twin.n_milestones < 40
    assert tree_twin.provenance["worst_mismatch_deg"] <= 18.26 + 1e-6


def test_inlet_option_picks_the_start(tree, tree_stl):
    e_a = tree.nodes_mm["E_A"]
    tw = build_twin(tree_stl, inlet_mm=e_a + [0.5, 0.5, 0.0])
    assert np.linalg.norm(tw.centerline_mm[0] - e_a) < 0.6
    assert tw.graph.node(0).kind == "end" and np.linalg.norm(tw.graph.node(0).position_mm - e_a) < 0.6
    # from A's end the farthest end is C or D (through both junctions)
    assert len(tw.route["junctions"]) == 2


def test_file_keeps_todays_fields_and_the_graph(tree_twin_path):
    raw = json.loads(tree_twin_path.read_text())
    for key in ("centerline_mm", "length_mm", "spacing_mm", "milestones_mm", "tangents", "actuator_milestones", "provenance"):
        assert key in raw
    gj = raw["graph"]
    assert {n["kind"] for n in gj["nodes"]} == {"end", "junction"}
    for e in gj["edges"]:
        assert set(e) >= {"id", "from", "to", "centerline_mm", "length_mm", "radius_mm"}
    back = Twin.load(tree_twin_path)
    assert len(back.graph.edges) == 5 and back.route["edges"] == raw["route"]["edges"]


def test_bad_graph_in_a_file_is_one_clear_error(tree_twin_path, tmp_path):
    from vistad.errors import InputError

    raw = json.loads(tree_twin_path.read_text())
    raw["graph"]["edges"][1]["to"] = 99
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(raw))
    with pytest.raises(InputError, match=r"bad\.json: key 'graph\.edges\[1\]\.to' = 99 is not a node id"):
        Twin.load(bad)
    raw = json.loads(tree_twin_path.read_text())
    raw["graph"]["edges"].append(dict(raw["graph"]["edges"][0], id=7, **{"from": 3, "to": 4}))
    bad.write_text(json.dumps(raw))
    with pytest.raises(InputError, match="not a tree"):
        Twin.load(bad)


def test_show_draws_the_tree_with_node_ids(tree_twin_path, tmp_path):
    import cv2

    from vistad.cli import main
    from vistad.twin.show import JUNCTION, TREE

    out = tmp_path / "tree.png"
    assert main(["twin", "show", str(tree_twin_path), "-o", str(out)]) == 0
    img = cv2.imread(str(out))
    # the branches not on the route (grey) and the node markers/ids (purple) are drawn
    assert (np.all(img == TREE, axis=2)).sum() > 500
    assert (np.all(img == JUNCTION, axis=2)).sum() > 200


def test_sim_phantom_writes_the_tree_mesh(tmp_path, capsys):
    import trimesh

    from vistad.cli import main

    out = tmp_path / "tree.stl"
    assert main(["sim", "phantom", "tree", "-o", str(out)]) == 0
    assert "2 junctions, 4 ends" in capsys.readouterr().out
    mesh = trimesh.load(out)
    assert mesh.is_watertight and len(mesh.faces) > 10_000


def test_held_out_variant_tree():
    """A deliberately different tree (not the one the build was developed on): narrower 20-25 deg
    deflections, a symmetric second split, thinner vessels (0.9-1.4 mm), a trunk bending the
    other way and branches climbing or diving up to 0.15 mm/mm."""
    from vistad.sim.phantoms import TreeBranch, TreePhantom
    from vistad.twin.centerline import centerline_from_mesh

    t = TreeBranch("T", "inlet", "J1", (5.0, -3.0, 2.0), 10.0, 50.0, -1.0 / 90.0, z_slope=0.05, radius_mm=1.4)
    j1, h1 = t.end_point(), t.end_heading_deg()
    a = TreeBranch("A", "J1", "J2", j1, h1 + 20.0, 28.0, 1.0 / 120.0, z_slope=-0.1, radius_mm=1.1)
    b = TreeBranch("B", "J1", "E_B", j1, h1 - 25.0, 45.0, -1.0 / 70.0, z_slope=0.12, radius_mm=1.0)
    j2, h2 = a.end_point(), a.end_heading_deg()
    c = TreeBranch("C", "J2", "E_C", j2, h2 + 22.0, 30.0, 0.0, radius_mm=0.9)
    d = TreeBranch("D", "J2", "E_D", j2, h2 - 22.0, 32.0, 1.0 / 50.0, z_slope=-0.15, radius_mm=0.9)
    tree = TreePhantom("variant", (t, a, b, c, d))
    cl = centerline_from_mesh(tree.mesh(), source="variant")
    g = cl.graph
    assert len(g.ends) == 4 and len(g.junctions) == 2
    for name in tree.junctions:
        assert min(np.linalg.norm(n.position_mm - tree.nodes_mm[name]) for n in g.junctions) < 1.5
    for br in tree.branches:
        assert min(float(curve_distance_mm(br.phantom(), e.centerline_mm).mean()) for e in g.edges) < 0.3, br.name
    assert np.linalg.norm(cl.points_mm[0] - tree.nodes_mm["inlet"]) < 0.6   # the widest end
