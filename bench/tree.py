"""The closed loop on the branched bench (#17 acceptance), in virtual time (looptime): every leaf
of the tree phantom as ``[navigation] target``, several seeds each, with the ``reverse``
off-route policy. Per run: did the robot reach the target leaf (the daemon finished AND the
simulated robot is in the target's branch at its end), the wrong turns the physics made
(sim/branching.py's choices), how many the localizer flagged, and whether any command came
from an off-route state other than the deliberate reverse.

    .venv/bin/python bench/tree.py                          # every leaf x seeds 0..9, 2 workers
    .venv/bin/python bench/tree.py --leaves 4 --seeds 0 --jobs 1
    .venv/bin/python bench/tree.py --aim-mm 0               # no aiming before junctions: wrong turns are common
    .venv/bin/python bench/tree.py --alignment-weight 0.3 --temperature 0.2 --seeds 100-109   # other branch physics
    .venv/bin/python bench/tree.py --config etc/examples/tree_v.toml --leaves 2,4,5 --seeds 200-209   # held-out tree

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

from tests.tree.closed_loop import CONFIG, run_one  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--leaves", default="3,4,5", help="target node ids (the tree's leaves)")
    ap.add_argument("--seeds", default="0-9", help="A-B or a comma list")
    ap.add_argument("--aim-mm", type=float, default=5.0, help="[navigation] junction_aim_mm (0: no aiming)")
    ap.add_argument("--retries", type=int, default=3, help="[navigation] off_route_retries")
    ap.add_argument("--max-run-s", type=float, default=400.0, help="virtual seconds before a run ends as a failure")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--config", default=CONFIG, help="the bench config (etc/examples/tree_v.toml: the held-out tree)")
    ap.add_argument("--alignment-weight", type=float, default=None, help="[sim] branch_alignment_weight (default: the config's)")
    ap.add_argument("--temperature", type=float, default=None, help="[sim] branch_temperature (default: the config's)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's row here")
    args = ap.parse_args()
    if "-" in args.seeds:
        a, b = args.seeds.split("-")
        seeds = list(range(int(a), int(b) + 1))
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    leaves = [int(x) for x in args.leaves.split(",")]
    jobs = [(leaf, seed) for leaf in leaves for seed in seeds]
    sim = {k: v for k, v in (("branch_alignment_weight", args.alignment_weight), ("branch_temperature", args.temperature)) if v is not None}
    print(f"config {args.config}, [sim] {sim or 'as configured'}, aim {args.aim_mm:g} mm, retries {args.retries}, seeds {args.seeds}, leaves {args.leaves}")
    w0 = time.perf_counter()
    rows = []
    print(f"{'leaf':>4} {'seed':>4} {'result':<9} {'reached':<7} {'nav s':>6} {'wrong':>5} {'flag':>4} {'rev':>3} {'retry':>5} {'off fr':>6} {'bad cmd':>7} {'wdr':>3} {'wall s':>6}  choices")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futs = [pool.submit(run_one, leaf, seed, args.aim_mm, args.retries, args.max_run_s, args.config, sim) for leaf, seed in jobs]
        for f in futs:
            r = f.result()
            rows.append(r)
            print(f"{r['leaf']:>4} {r['seed']:>4} {r['result']:<9} {str(r['reached']):<7} {r['nav_s'] or 0:>6.1f} {r['wrong_turns']:>5} "
                  f"{r['flagged']:>4} {r['reverses']:>3} {r['recovered']:>5} {r['off_route_frames']:>6} {r['commands_from_off_route']:>7} "
                  f"{r.get('withdrawn', 0):>3} {r['wall_s']:>6.1f}  {'>'.join(r['choices'])}", flush=True)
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
    print(f"latches withdrawn by the localizer (not a back-out): {sum(r.get('withdrawn', 0) for r in rows)}, "
          f"retracted as parked: {sum(r.get('retracted', 0) for r in rows)}")
    print(f"acceptance (>= 95 % reached, every wrong turn flagged, no command from an off-route state): {'PASS' if ok else 'FAIL'}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
