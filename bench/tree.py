"""The closed loop on the branched bench (#17 acceptance), in virtual time (looptime): every leaf
of the tree phantom as ``[navigation] target``, several seeds each, with the ``reverse``
off-route policy. Per run: did the robot reach the target leaf (the daemon finished AND the
simulated robot is in the target's branch at its end), the wrong turns the physics made
(sim/branching.py's choices), how many the localizer flagged, and whether any command came
from an off-route state other than the deliberate reverse.

    .venv/bin/python bench/tree.py                          # every leaf x seeds 0..9, 2 workers
    .venv/bin/python bench/tree.py --leaves 4 --seeds 0 --jobs 1
    .venv/bin/python bench/tree.py --aim-mm 0               # no aiming before junctions: wrong turns are common

Each run is etc/examples/tree.toml as the bench tests run configs (free UDP ports, inline
rendering, recording to a temp folder: the recording is what "no command from an off-route
state" is checked on). Virtual time: machine load does not change the figures, only the wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONFIG = "etc/examples/tree.toml"


def run_one(leaf: int, seed: int, aim_mm: float, retries: int, max_run_s: float, config: str = CONFIG) -> dict:
    import looptime

    from tests.bench.test_closed_loop import REPO, bench_config
    from vistad import logging as vlog
    from vistad.loop.daemon import Daemon, InlineExecutor

    vlog.configure("error", "console")
    cfg = bench_config(REPO / config, daemon={"max_run_s": max_run_s}, sim={"seed": seed},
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
    """The run's figures from the daemon, its summary, the world's truth and the recording."""
    twin = d.ctx.twin
    world = d.ctx.shared.get("sim.world")
    policy = d.pipeline.off_route
    tree = world.branching.tree
    # the target node -> the tree phantom's leaf: the phantom end nearest the twin's node
    import numpy as np

    target_mm = twin.graph.node(leaf).position_mm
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
    bad_cmds = off_frames = reverse_cmds = 0
    if rec_path is not None and rec_path.exists():
        for line in rec_path.read_text().splitlines():
            r = json.loads(line)
            st, cmd = r.get("state"), r.get("command")
            if st and st.get("off_route"):
                off_frames += 1
                if cmd is not None and cmd.get("reason") != "off_route_reverse":
                    bad_cmds += 1
            if cmd is not None and cmd.get("reason") == "off_route_reverse":
                reverse_cmds += 1
    flagged = policy.wrong_turns
    return {"leaf": leaf, "seed": seed, "result": s["result"], "reached": bool(reached), "nav_s": s.get("navigation_time_s"),
            "wrong_turns": len(wrong), "flagged": flagged, "reverses": policy.reverses, "recovered": policy.recovered,
            "off_route_frames": off_frames, "commands_from_off_route": bad_cmds, "reverse_commands": reverse_cmds,
            "safe_stops": s.get("safe_stops"), "holds": s.get("holds"), "choices": [c["branch"] for c in choices],
            "recording": rec_path is not None, "wall_s": round(wall_s, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--leaves", default="3,4,5", help="target node ids (the tree's leaves)")
    ap.add_argument("--seeds", default="0-9", help="A-B or a comma list")
    ap.add_argument("--aim-mm", type=float, default=5.0, help="[navigation] junction_aim_mm (0: no aiming)")
    ap.add_argument("--retries", type=int, default=3, help="[navigation] off_route_retries")
    ap.add_argument("--max-run-s", type=float, default=400.0, help="virtual seconds before a run ends as a failure")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="write every run's row here")
    args = ap.parse_args()
    if "-" in args.seeds:
        a, b = args.seeds.split("-")
        seeds = list(range(int(a), int(b) + 1))
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    leaves = [int(x) for x in args.leaves.split(",")]
    jobs = [(leaf, seed) for leaf in leaves for seed in seeds]
    w0 = time.perf_counter()
    rows = []
    print(f"{'leaf':>4} {'seed':>4} {'result':<9} {'reached':<7} {'nav s':>6} {'wrong':>5} {'flag':>4} {'rev':>3} {'retry':>5} {'off fr':>6} {'bad cmd':>7} {'wall s':>6}  choices")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futs = [pool.submit(run_one, leaf, seed, args.aim_mm, args.retries, args.max_run_s) for leaf, seed in jobs]
        for f in futs:
            r = f.result()
            rows.append(r)
            print(f"{r['leaf']:>4} {r['seed']:>4} {r['result']:<9} {str(r['reached']):<7} {r['nav_s'] or 0:>6.1f} {r['wrong_turns']:>5} "
                  f"{r['flagged']:>4} {r['reverses']:>3} {r['recovered']:>5} {r['off_route_frames']:>6} {r['commands_from_off_route']:>7} "
                  f"{r['wall_s']:>6.1f}  {'>'.join(r['choices'])}", flush=True)
    print()
    print(f"{'leaf':>4} {'runs':>4} {'reached':>8} {'wrong turns':>11} {'flagged':>7} {'recovered':>9} {'cmds from off-route':>19}")
    for leaf in leaves:
        rr = [r for r in rows if r["leaf"] == leaf]
        print(f"{leaf:>4} {len(rr):>4} {sum(r['reached'] for r in rr):>4} ({100.0 * sum(r['reached'] for r in rr) / len(rr):3.0f}%) "
              f"{sum(r['wrong_turns'] for r in rr):>11} {sum(r['flagged'] for r in rr):>7} {sum(r['recovered'] for r in rr):>9} "
              f"{sum(r['commands_from_off_route'] for r in rr):>19}")
    n = len(rows)
    reached = sum(r["reached"] for r in rows)
    wrong = sum(r["wrong_turns"] for r in rows)
    flagged = sum(r["flagged"] for r in rows)
    bad = sum(r["commands_from_off_route"] for r in rows)
    ok = reached >= 0.95 * n and flagged >= wrong and bad == 0
    print(f"all  {n:>4} {reached:>4} ({100.0 * reached / n:3.0f}%) wrong turns {wrong}, flagged {flagged}, commands from an off-route state {bad}; "
          f"aim {args.aim_mm:g} mm, retries {args.retries}; wall {time.perf_counter() - w0:.0f} s, {args.jobs} workers, "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"acceptance (>= 95 % reached, every wrong turn flagged, no command from an off-route state): {'PASS' if ok else 'FAIL'}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
