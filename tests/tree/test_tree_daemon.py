"""The daemon's reaction to a wrong turn: HOLD with the junction and edge, no command from an
off-route state (virtual time, test-only plugins of tests/core plus a wrong-turn localizer)."""

from __future__ import annotations

import json

import pytest
import structlog

from tests.core import fakes
from tests.tree import fakes_route
from vistad.config import load_config
from vistad.loop.daemon import Daemon, InlineExecutor


@pytest.mark.looptime
async def test_off_route_holds_and_never_commands(tmp_path):
    path = fakes.write_bench(tmp_path, localizer={"use": "wrong_turn"}, daemon={"max_run_s": 12.0},
                             output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl"}})
    fakes_route.route_twin().save(tmp_path / "twin.json")   # a route with junction 0 / branch edge 2
    cfg = load_config(path, extra_plugins=(fakes, fakes_route))
    d = Daemon(cfg, executor=InlineExecutor())
    with structlog.testing.capture_logs() as logs:
        s = await d.serve()
    holds = [t for t in s["transitions"] if t["to"] == "HOLD"]
    assert holds and "off route after junction 0 (entered edge 2)" in holds[0]["reason"], s["transitions"]
    assert s["result"] != "done"
    recs = [json.loads(x) for x in (tmp_path / "rec.jsonl").read_text().splitlines()]
    frames = [r for r in recs if r.get("state")]
    assert frames and all("off_route" in r["state"] for r in frames)  # every state line carries it
    off = [r for r in frames if r["state"]["off_route"]]
    assert off and off[0]["state"]["off_route_junction"] == 0 and off[0]["state"]["off_route_edge"] == 2
    # commands came only from on-route states: none from an off-route frame, none after the first
    commanded = [r["frame"] for r in frames if r.get("command")]
    assert commanded and max(commanded) < off[0]["frame"]
    assert all(r.get("command") is None for r in off)
    assert [e for e in logs if e["event"] == "command"]
