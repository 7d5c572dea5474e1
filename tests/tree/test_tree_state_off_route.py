"""The pipeline's check of a localizer state's off-route fields (loop/validate.py
off_route_problem): a localizer that lies about them (an unknown junction or edge, a non-bool
flag, a NaN depth, "on route" with a junction) is refused like any other bad state, with one
clear reason, and nothing is commanded from it."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from tests.core import fakes
from tests.tree import fakes_route
from vistad.config import load_config
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.loop.validate import state_problem
from vistad.types import NavState


def _state(twin, s_mm=45.0, **kw):
    return dataclasses.replace(NavState(1, 1.0, int(round(s_mm / 5.0)), s_mm, tuple(twin.point_at(s_mm)), (1.0, 0.0, 0.0), 0.9, 0.0), **kw)


def test_good_off_route_state_passes():
    tw = fakes_route.route_twin()
    assert state_problem(_state(tw), tw) is None
    assert state_problem(_state(tw, off_route=True, off_route_junction=0, off_route_edge=2, off_route_mm=5.0), tw) is None
    assert state_problem(_state(tw, off_route=True, off_route_junction=0, off_route_edge=2, off_route_mm=None), tw) is None


@pytest.mark.parametrize("fields, words", [
    ({"off_route": "yes", "off_route_junction": 0, "off_route_edge": 2}, "off_route = 'yes', expected true or false"),
    ({"off_route": 1, "off_route_junction": 0, "off_route_edge": 2}, "off_route = 1, expected true or false"),
    ({"off_route": True, "off_route_junction": 5, "off_route_edge": 2}, "off_route_junction = 5, expected 0..0"),
    ({"off_route": True, "off_route_junction": -1, "off_route_edge": 2}, "off_route_junction = -1"),
    ({"off_route": True, "off_route_junction": None, "off_route_edge": 2}, "off_route_junction = None"),
    ({"off_route": True, "off_route_junction": True, "off_route_edge": 2}, "off_route_junction = True"),
    ({"off_route": True, "off_route_junction": 0, "off_route_edge": 9}, "off_route_edge = 9 at junction 0, expected one of its branches not taken [2]"),
    ({"off_route": True, "off_route_junction": 0, "off_route_edge": None}, "off_route_edge = None"),
    ({"off_route": True, "off_route_junction": 0, "off_route_edge": 2, "off_route_mm": math.nan}, "off_route_mm = nan"),
    ({"off_route": True, "off_route_junction": 0, "off_route_edge": 2, "off_route_mm": -3.0}, "off_route_mm = -3.0"),
    ({"off_route": False, "off_route_junction": 0, "off_route_edge": 2}, "off_route = false with an off-route junction"),
])
def test_lying_off_route_fields_are_refused(fields, words):
    tw = fakes_route.route_twin()
    why = state_problem(_state(tw, **fields), tw)
    assert why is not None and words in why, why


def test_off_route_on_a_twin_without_a_route_is_refused():
    tw = fakes.straight_twin()
    why = state_problem(_state(tw, off_route=True, off_route_junction=0, off_route_edge=2), tw)
    assert why == "returned off_route = true on a twin without route junctions"


@pytest.mark.looptime
@pytest.mark.parametrize("lie, words", [("junction", "off_route_junction = 5"), ("edge", "off_route_edge = 9"), ("bool", "off_route = 'yes'"),
                                        ("mm", "off_route_mm = nan"), ("silent", "off_route = false with")])
async def test_daemon_holds_on_a_lying_localizer_and_never_commands_from_it(tmp_path, lie, words):
    path = fakes.write_bench(tmp_path, localizer={"use": "lying_off_route", "lying_off_route": {"lie": lie}}, daemon={"max_run_s": 12.0},
                             navigation={"off_route": "reverse"},
                             output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl"}})
    fakes_route.route_twin().save(tmp_path / "twin.json")
    cfg = load_config(path, extra_plugins=(fakes, fakes_route))
    d = Daemon(cfg, executor=InlineExecutor())
    s = await d.serve()
    holds = [t for t in s["transitions"] if t["to"] == "HOLD"]
    assert holds and words in holds[0]["reason"], s["transitions"]
    recs = [json.loads(x) for x in (tmp_path / "rec.jsonl").read_text().splitlines()]
    cmds = [r["command"] for r in recs if r.get("command")]
    assert cmds, "the robot drove before the lie"
    # no reverse (it would be built from the lying junction/edge), nothing after the first lying frame
    assert all(c.get("reason") != "off_route_reverse" for c in cmds), cmds[-1]
    frames = [r for r in recs if r.get("state")]
    assert all(r["state"]["s_mm"] < 40.0 + 1.0 for r in frames if r.get("command")), "a command from a refused state"
