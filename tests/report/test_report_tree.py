"""`vistad report --twin ROUTE.json` on a session with a wrong turn (#17): the tree, the route,
the off-route episode and the reverse / retry commands are drawn and listed."""

from __future__ import annotations

import json

from tests.bench.test_closed_loop import REPO
from vistad.cli import main
from vistad.twin.model import Twin
from vistad.twin.route import navigation_twin


def _recording(path, route):
    s_j = route.route["junctions"][0]["s_mm"]
    branch = route.route["junctions"][0]["other_edges"][0]
    lines = []
    for k in range(60):
        t = k / 15.0
        off = 20 <= k < 35
        s = s_j if off else (s_j - 10.0 + 0.5 * k if k < 20 else s_j - 5.0 + 0.3 * (k - 35))
        pos = branch["centerline_mm"][min(len(branch["centerline_mm"]) - 1, 2 * (k - 20))] if off else list(route.point_at(s))
        state = {"seq": k, "t": t, "milestone": route.milestone_of_s(s), "s_mm": s, "position_mm": pos, "tangent": [1, 0, 0],
                 "off_route": off, **({"off_route_junction": 0, "off_route_edge": branch["edge"], "off_route_mm": 0.5 * (k - 19)} if off else {})}
        cmd = None
        if k == 20:
            cmd = {"seq": 5, "reason": "off_route_reverse", "milestone": state["milestone"], "arm_move": True}
        if k == 40:
            cmd = {"seq": 6, "reason": "off_route_retry", "milestone": state["milestone"], "arm_move": True}
        lines.append({"frame": k, "t": t, "state": state, "command": cmd, "supervisor": "NAVIGATING",
                      "truth": {"s_mm": s, "position_mm": pos}})
        if cmd:
            lines.append({"event": "command", "t": t, "command": cmd})
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))


def test_report_draws_the_tree_route_and_wrong_turn(tmp_path):
    route = navigation_twin(Twin.load(REPO / "etc/phantoms/tree/twin.json"), 3, source="t")
    route_path = tmp_path / "route.json"
    route.save(route_path)
    rec = tmp_path / "rec.jsonl"
    _recording(rec, route)
    out = tmp_path / "r.html"
    assert main(["report", str(rec), "--twin", str(route_path), "-o", str(out)]) == 0
    h = out.read_text()
    assert "The tree, the route and the robot" in h
    for e in route.graph.edges:
        assert f">e{e.id}<" in h           # every edge labelled
    assert "off route after junction 0 (entered edge 1)" in h      # the episode on the trajectory
    assert "<td>0</td><td>e1</td>" in h                          # and in the table
    assert "off_route_reverse (command 5)" in h and "off_route_retry (command 6)" in h
    assert "15 / 1 / 1 / 1" in h          # off-route frames / wrong turns / reverses / retries
    # without --twin: the episode table, and a pointer to --twin for the map
    assert main(["report", str(rec), "-o", str(tmp_path / "r2.html")]) == 0
    h2 = (tmp_path / "r2.html").read_text()
    assert "pass --twin ROUTE.json" in h2 and "The tree, the route" not in h2
