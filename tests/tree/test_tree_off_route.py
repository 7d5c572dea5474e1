"""Acceptance (#17, 3): wrong-turn detection with `vistad replay` on rendered frames.

A route twin from the inlet to end A (through junction J1, B not taken). Two rendered runs of
the robot, forward and back, seen top-down by the true simulated C-arm (0.2 mm/px):

* along the route (inlet -> A): ``off_route`` must be false on >= 99 % of the frames;
* a wrong turn (inlet -> J1 -> B -> J2 -> C): true on >= 95 % of the frames where the robot is
  more than 5 mm into B (or beyond, in C), and false before the junction.

Both twin-constrained localizers (milestone, kalman) run through the daemon's own pipeline.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from vistad.cli import main
from vistad.sim.carm import CArm
from vistad.sim.render_cmd import render_sequence
from vistad.twin.model import Twin


@pytest.fixture(scope="module")
def scene(tree, tree_twin, tree_twin_path, tmp_path_factory):
    d = tmp_path_factory.mktemp("off_route")
    g = tree_twin.graph
    e_a = min(g.ends, key=lambda n: np.linalg.norm(n.position_mm - tree.nodes_mm["E_A"])).id
    route = d / "route.json"
    assert main(["twin", "route", str(tree_twin_path), "--to-node", str(e_a), "-o", str(route)]) == 0
    allp = np.vstack([b.phantom().sample(0.5) for b in tree.branches])
    iso = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
    projection = CArm(image_size=(640, 400)).top_down(iso)   # 0.2 mm/px, 128 x 80 mm
    reg = d / "registration.json"
    reg.write_text(json.dumps(projection.to_json()))
    runs = {}
    for name, leaf in (("route", "E_A"), ("wrong", "E_C")):
        out = d / name
        out.mkdir()
        render_sequence(tree.path_phantom(leaf), projection, out, fps=15.0, seed=7 if name == "route" else 11, speed_mm_s=8.0)
        runs[name] = out
    return {"route": route, "reg": reg, "runs": runs, "j1_s_mm": tree.branch("T").phantom().length_mm}


def _replay(scene, run: str, localizer: str, tmp_path) -> list[tuple[dict, dict]]:
    out = tmp_path / f"{run}-{localizer}.jsonl"
    d = scene["runs"][run]
    assert main(["replay", str(d / "video.avi"), "--twin", str(scene["route"]), "--registration", str(scene["reg"]),
                 "--localizer", localizer, "--quiet", "-o", str(out)]) == 0
    states = [json.loads(x) for x in out.read_text().splitlines()]
    truth = [json.loads(x) for x in (d / "truth.jsonl").read_text().splitlines()]
    assert len(states) == len(truth)
    return [(s, t) for s, t in zip(states, truth) if s.get("milestone") is not None]


@pytest.mark.slow
@pytest.mark.parametrize("localizer", ["milestone", "kalman"])
def test_along_the_route_off_route_stays_false(scene, localizer, tmp_path):
    pairs = _replay(scene, "route", localizer, tmp_path)
    assert len(pairs) > 200
    assert all("off_route" in s for s, _ in pairs)
    on = sum(not s["off_route"] for s, _ in pairs) / len(pairs)
    assert on >= 0.99, on


@pytest.mark.slow
@pytest.mark.parametrize("localizer", ["milestone", "kalman"])
def test_wrong_turn_is_flagged(scene, localizer, tmp_path):
    pairs = _replay(scene, "wrong", localizer, tmp_path)
    j1 = scene["j1_s_mm"]
    deep = [s for s, t in pairs if t["s_mm"] - j1 > 5.0]
    before = [s for s, t in pairs if t["s_mm"] < j1 - 1.0]
    assert len(deep) > 100 and len(before) > 100
    flagged = sum(s["off_route"] for s in deep) / len(deep)
    assert flagged >= 0.95, flagged
    assert sum(not s["off_route"] for s in before) / len(before) >= 0.99
    # the line says where: junction 0 of the route (J1), the edge not taken (B)
    s0 = next(s for s in deep if s["off_route"])
    assert s0["off_route_junction"] == 0 and s0["off_route_mm"] > 0
    route = Twin.load(scene["route"]).route
    assert s0["off_route_edge"] == route["junctions"][0]["other_edges"][0]["edge"]
    # and back on the route once the robot returns to the trunk
    back = [s for s, t in pairs[len(pairs) // 2:] if t["s_mm"] < j1 - 5.0]
    assert back and sum(not s["off_route"] for s in back) / len(back) >= 0.95
