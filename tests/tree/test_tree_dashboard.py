"""The dashboard's /api/twin on a route twin (#17) carries the whole tree and the route's
junctions (the 3-D view draws them; a wrong turn is shown from the state's off_route fields)."""

from __future__ import annotations

import json
import types

from tests.bench.test_closed_loop import REPO
from vistad.io.api import twin_json
from vistad.twin.model import Twin
from vistad.twin.route import navigation_twin


def test_twin_json_has_the_tree_and_the_route():
    route = navigation_twin(Twin.load(REPO / "etc/phantoms/tree/twin.json"), 4, source="t")
    out = twin_json(types.SimpleNamespace(twin=route, projection=None, roi_px=None))
    json.dumps(out, allow_nan=False)
    g = out["graph"]
    assert {n["id"] for n in g["nodes"]} == {n.id for n in route.graph.nodes}
    assert [e["id"] for e in g["edges"]] == [e.id for e in route.graph.edges]
    assert all(2 <= len(e["centerline_mm"]) <= 200 for e in g["edges"])
    assert [j["node"] for j in out["route"]["junctions"]] == [j["node"] for j in route.route["junctions"]]
    assert out["route"]["junctions"][0]["other_edges"] == [o["edge"] for o in route.route["junctions"][0]["other_edges"]]
    # a linear twin: neither key
    helix = twin_json(types.SimpleNamespace(twin=Twin.load(REPO / "etc/phantoms/helix/twin.json"), projection=None, roi_px=None))
    assert "graph" not in helix and "route" not in helix

