"""The closed loop on the branched bench, one run: etc/examples/tree.toml with a target leaf and
a seed, in virtual time, judged from the daemon, the world's truth and the recording (used by
tests/tree/test_tree_closed_loop.py and bench/tree.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path

CONFIG = "etc/examples/tree.toml"


def run_one(leaf: int, seed: int, aim_mm: float = 5.0, retries: int = 3, max_run_s: float = 400.0, config: str = CONFIG,
            sim: dict | None = None) -> dict:
    """One closed-loop run to node ``leaf`` (see :func:`judge` for the row it returns); ``sim``:
    extra ``[sim]`` keys (the branch-choice physics of a variant, e.g. branch_temperature)."""
    import looptime

    from tests.bench.test_closed_loop import REPO, bench_config
    from vistad import logging as vlog
    from vistad.loop.daemon import Daemon, InlineExecutor

    vlog.configure("error", "console")
    cfg = bench_config(REPO / config, daemon={"max_run_s": max_run_s}, sim={**(sim or {}), "seed": seed},
                       navigation={"target": leaf, "junction_aim_mm": aim_mm, "off_route": "reverse", "off_route_retries": retries})
    loop = looptime.new_event_loop(start=0.0, noop_cycles=1)
    w0 = time.perf_counter()
    d = Daemon(cfg, executor=InlineExecutor())
    try:
        s = loop.run_until_complete(d.serve())
        t_end = loop.time()
    finally:
        loop.close()
    wall = time.perf_counter() - w0
    return judge(d, s, leaf, seed, wall, t_end)


def judge(d, s: dict, leaf: int, seed: int, wall_s: float, t_end: float) -> dict:
    """The run's figures from the daemon, its summary, the world's truth and the recording:
    ``reached`` (the daemon finished, the robot is on the target leaf's path within 10 mm of its
    end), ``wrong_turns`` (the physics' branch choices off the target's path), ``flagged`` (the
    off-route episodes the policy saw), ``commands_from_off_route`` (recorded commands of an
    off-route frame other than the reverse manoeuvre)."""
    twin = d.ctx.twin
    world = d.ctx.shared.get("sim.world")
    policy = d.pipeline.off_route
    tree = world.branching.tree
    # the target node -> the tree phantom's leaf: the phantom end nearest the twin's node
    import numpy as np

    node = twin.graph.node(leaf)
    if node.kind != "end":
        # judged by the nearest phantom end below: a junction target would be misjudged
        raise ValueError(f"target node {leaf} is a {node.kind}, expected an end (a leaf) of the tree")
    target_mm = node.position_mm
    ends = {n: p for n, p in tree.nodes_mm.items() if n in tree.ends and n != tree.inlet}
    target_leaf = min(ends, key=lambda n: float(np.linalg.norm(ends[n] - target_mm)))
    on_target_path = {b.name for b in tree.path_to(target_leaf)}
    choices = list(world.branching.choices)
    wrong = [c for c in choices if c["branch"] not in on_target_path]
    final = world.robot_state(t_end)
    in_leaf_path = world.branching.leaf == target_leaf
    reached = s["result"] == "done" and in_leaf_path and final.s_mm >= world.length_mm - 10.0
    # the recording: every command with its frame's state
    rec_path = None
    for o in d.pipeline.outputs:
        if o.name == "recording":
            rec_path = Path(o.path)
    bad_cmds = off_frames = 0
    reverse_seqs: set[int] = set()
    if rec_path is not None and rec_path.exists():
        for line in rec_path.read_text().splitlines():
            r = json.loads(line)
            st, cmd = r.get("state"), r.get("command")
            if st and st.get("off_route"):
                off_frames += 1
                if cmd is not None and cmd.get("reason") != "off_route_reverse":
                    bad_cmds += 1
            if cmd is not None and cmd.get("reason") == "off_route_reverse":
                reverse_seqs.add(int(cmd["seq"]))   # in its frame record and its command event line
    reverse_cmds = len(reverse_seqs)
    flagged = policy.wrong_turns
    # the localizer's own latch withdrawals (twin/projected.py LatchWitness) and parked-blob
    # retractions: distinct from a real back-out in the policy's "recovered" (rev17e item 6)
    from vistad.protocols import plugin_stats

    lst = plugin_stats(d.pipeline.localizer, "localizer")
    return {"withdrawn": int(lst.get("off_route_withdrawn", 0)), "retracted": int(lst.get("off_route_retracted", 0)),
            "leaf": leaf, "seed": seed, "result": s["result"], "reached": bool(reached), "nav_s": s.get("navigation_time_s"),
            "wrong_turns": len(wrong), "flagged": flagged, "reverses": policy.reverses, "recovered": policy.recovered,
            "off_route_frames": off_frames, "commands_from_off_route": bad_cmds, "reverse_commands": reverse_cmds,
            "safe_stops": s.get("safe_stops"), "holds": s.get("holds"), "choices": [c["branch"] for c in choices],
            "recording": rec_path is not None, "wall_s": round(wall_s, 1)}
