"""`vistad sweep` throughput on this machine: 1 vs N local Ray workers (goal >= 1.7x with 2 on a
quiet 2-core machine), the per-task overhead against the run itself (goal < 5 %), and the wall
time of a whole sweep.

    python bench/sweep.py                                  # short: 4 runs of 20 virtual s, 1 and 2 workers
    python bench/sweep.py --runs 8 --max-run-s 400         # full helix runs (forward and back)
    python bench/sweep.py --runs 100 --max-run-s 400 --workers 2 --keep DIR   # the 100-run sweep's wall time (results kept)
    python bench/sweep.py --ab 3                           # one helix run: the tests/bench way vs the sweep way

``--ab N`` runs one full helix bench run (margin, seed 0) N times each way, alternating, in this
process: the way tests/bench and bench/closed_loop.py run it (looptime's default 42 no-op cycles,
the recording output on) and the sweep's way (1 no-op cycle, no recording), and checks that both
give the same summary.

Each measurement is a fresh results folder and a fresh local Ray (started before the clock: the
start-up is reported apart). Overhead = (wall x workers - sum of the tasks' own wall times) / sum
of the tasks' own wall times: scheduling, (de)serialisation, writing records and the table, idle
workers at the tail; "+ set-up" measures against the daemon runs alone, so it adds each task's
imports (the first task of a worker process; Ray keeps the process for the next) and config
building. Use full helix runs (--max-run-s 400): with runs of a few virtual seconds a worker's
first imports dominate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def write_spec(folder: Path, runs: int, max_run_s: float, base: Path) -> Path:
    strategies = ["margin", "rotation"] if runs % 2 == 0 else ["margin"]
    seeds = runs // len(strategies)
    p = folder / "bench-sweep.toml"
    p.write_text(f'base = "{base}"\nseeds = {seeds}\n[set]\n"daemon.max_run_s" = {max_run_s}\n'
                 f'[axes]\n"actuation.use" = {json.dumps(strategies)}\n')
    return p


def measure(spec_path: Path, workers: int, keep: Path | None = None) -> dict:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    from vistad.sweep.engine import run_sweep
    from vistad.sweep.results import read_records
    from vistad.sweep.spec import load_spec

    spec = load_spec(spec_path)
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="error", _node_ip_address="127.0.0.1")
    t_init = time.perf_counter() - t0
    try:
        with tempfile.TemporaryDirectory(prefix="vistad-bench-sweep-") as tmp:
            folder = Path(tmp) / "results" if keep is None else keep / f"workers-{workers}"
            if keep is not None and folder.exists():
                raise SystemExit(f"bench/sweep.py: error: --keep: {folder} exists (a measurement starts from an empty folder)")
            t1 = time.perf_counter()
            out = run_sweep(spec, folder, progress=False, report=True)
            wall = time.perf_counter() - t1
            records = list(read_records(folder).values())
    finally:
        ray.shutdown()
    task_wall = sum(float(r.get("wall_s") or 0.0) for r in records)
    setup = sum(float(r.get("setup_s") or 0.0) for r in records)
    run_wall = task_wall - setup          # the daemon's own run (run_bench_virtual)
    cpu = sum(float(r.get("cpu_s") or 0.0) for r in records)
    ok = sum(1 for r in out.rows if r["status"] == "ok")
    return {
        "workers": workers, "runs": out.total, "ok": ok, "ray_init_s": round(t_init, 2), "wall_s": round(wall, 2),
        "runs_per_min": round(60.0 * out.total / wall, 2), "sum_task_wall_s": round(task_wall, 2),
        "mean_task_wall_s": round(task_wall / max(1, out.total), 2), "mean_run_wall_s": round(run_wall / max(1, out.total), 2),
        "mean_task_cpu_s": round(cpu / max(1, out.total), 2), "sum_setup_s": round(setup, 2),
        # scheduling, (de)serialisation, records and table, idle workers at the tail
        "overhead_frac": round((wall * workers - task_wall) / task_wall, 4) if task_wall > 0 else None,
        # the same plus each task's imports (once per worker) and config building
        "overhead_total_frac": round((wall * workers - run_wall) / run_wall, 4) if run_wall > 0 else None,
    }


def ab(n: int, base: Path) -> int:
    from vistad.sweep import runner

    def comparable(s: dict) -> dict:
        out = {k: v for k, v in s.items() if k not in ("session", "outputs", "plugins")}
        out["outputs"] = {k: v for k, v in s["outputs"].items() if k != "recording"}
        return out

    ov = {"daemon.max_run_s": 600.0, "actuation.use": "margin"}
    keys = ("sim.seed", "source.sim.seed")
    times: dict[str, list[tuple[float, float]]] = {"bench way (42 no-op cycles, recording)": [], "sweep way (1 no-op cycle, no recording)": []}
    summaries = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            for name in times:
                slow = name.startswith("bench")
                runner.NOOP_CYCLES = 42 if slow else 1
                rec = runner.execute(str(base), ov, 0, keys, recording=str(Path(tmp) / f"r{i}.jsonl") if slow else None)
                if rec["status"] != "ok":
                    print(rec["error"])
                    return 1
                times[name].append((rec["wall_s"], rec["cpu_s"]))
                summaries.setdefault(name, comparable(rec["summary"]))
                assert comparable(rec["summary"]) == summaries[name], "a run differs from its own repeat"
    same = len({json.dumps(s, sort_keys=True) for s in summaries.values()}) == 1
    for name, ts in times.items():
        w = sorted(t[0] for t in ts)
        c = sorted(t[1] for t in ts)
        print(f"{name:42s} wall median {w[len(w) // 2]:6.2f} s  cpu median {c[len(c) // 2]:6.2f} s  (n={len(ts)})")
    print(f"identical summaries: {same}; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0 if same else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ab", type=int, default=0, help="compare one helix run the bench way and the sweep way, N times each")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--max-run-s", type=float, default=20.0, help="virtual seconds per run (400: a full helix run)")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--base", type=Path, default=REPO / "etc/vistad.toml")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep each measurement's results folder (runs.parquet, runs.csv, report.html) as KEEP/workers-N")
    a = ap.parse_args()
    if a.ab:
        return ab(a.ab, a.base.resolve())
    with tempfile.TemporaryDirectory() as tmp:
        spec = write_spec(Path(tmp), a.runs, a.max_run_s, a.base.resolve())
        results = [measure(spec, int(w), a.keep) for w in a.workers.split(",")]
    print(f"{'workers':>7} {'runs':>5} {'ok':>4} {'ray init s':>10} {'wall s':>8} {'runs/min':>9} {'task s':>7} {'run s':>7} {'task cpu s':>10}"
          f" {'overhead':>9} {'+ set-up':>9}")
    for r in results:
        ov = f"{100 * r['overhead_frac']:.1f} %" if r["overhead_frac"] is not None else "–"
        ovt = f"{100 * r['overhead_total_frac']:.1f} %" if r["overhead_total_frac"] is not None else "–"
        print(f"{r['workers']:>7} {r['runs']:>5} {r['ok']:>4} {r['ray_init_s']:>10.2f} {r['wall_s']:>8.2f} {r['runs_per_min']:>9.2f} "
              f"{r['mean_task_wall_s']:>7.2f} {r['mean_run_wall_s']:>7.2f} {r['mean_task_cpu_s']:>10.2f} {ov:>9} {ovt:>9}")
    print("task s: a task's wall time (execute); run s: of which the daemon's run; overhead: (wall x workers - sum of task"
          " times) / sum of task times; + set-up: against the runs alone (imports, once per worker, and config building)")
    if len(results) >= 2:
        print(f"throughput {results[-1]['workers']} vs {results[0]['workers']} workers: {results[-1]['runs_per_min'] / results[0]['runs_per_min']:.2f}x")
    print(f"machine: {os.cpu_count()} cores, load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} (a loaded machine understates both numbers)")
    if a.json:
        a.json.write_text(json.dumps({"results": results, "loadavg": os.getloadavg()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
