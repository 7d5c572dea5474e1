"""Fewer arm movements (issue #16), measured on the simulated bench, closed loop, in virtual time:
helix, sinusoid and flow phantoms x {margin today, adaptive milestones, planned placement}.

Per run: arm movements (forward, back), navigation time (forward, back), success, the lowest
field retention cos(theta) AT THE ROBOT along the path (the simulator's field, sampled every
0.1 s of virtual time while the field rotates and the measured magnet is within 2 mm of its
commanded pose), and the total
commanded magnet travel (mm, and degrees of spin-axis turn). The flow rows are printed beside
the paper's 15 s / 9 movements forward and 29 s / 15 back.

* margin: ``[actuation] use = "margin"`` on the shipped uniform twin (``twin.json``);
* adaptive: the same strategy on ``twin_adaptive.json`` (``vistad twin build --spacing adaptive``);
* planned: ``use = "planned"`` with ``plan.json`` (``vistad twin plan``).

Every run gets ``[safety] max_step_mm = 150`` (the planned poses are far apart; the milestone
strategies never step that far, so it changes nothing for them) and on the sinusoid no
free_twist (see ``_config``). The runs reuse the closed-loop
bench's code path (tests/bench/test_closed_loop.py ``bench_config``, the Daemon with an inline
executor under looptime).

    nice -n 5 .venv/bin/python bench/placement.py --seeds 0-9 [--phantoms helix,sinusoid,flow]
        [--strategies margin,adaptive,planned] [--json out.json] [--jobs 2]

``--jobs N`` runs the (phantom, strategy, seed) cells in N worker processes (each run is its own
event loop in virtual time, so the numbers do not depend on N; only the wall time does).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import time
from pathlib import Path

import looptime
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.bench.test_closed_loop import REPO, bench_config  # noqa: E402
from vistad import logging as vlog  # noqa: E402
from vistad.config import read_toml  # noqa: E402
from vistad.loop.daemon import Daemon, InlineExecutor  # noqa: E402
from vistad.plugins.actuation import base as actuation_base  # noqa: E402

CONFIGS = {"helix": "etc/vistad.toml", "sinusoid": "etc/examples/sinusoid.toml", "flow": "etc/examples/flow.toml"}
PAPER_FLOW = {"forward_s": 15.0, "forward_moves": 9, "back_s": 29.0, "back_moves": 15}
SAMPLE_S = 0.1

_commands: list = []
_original_issue = actuation_base.EventActuation._issue


def _recording_issue(self, *args, **kwargs):
    cmd = _original_issue(self, *args, **kwargs)
    _commands.append(cmd)
    return cmd


PLANNED_EXTRA: dict = {}


def _config(phantom: str, strategy: str, seed: int):
    path = REPO / CONFIGS[phantom]
    # A temp copy of the config for every run (paths made absolute) and, on the sinusoid, no
    # free_twist (its magnet is mounted across the flange: the twist-free IK tracks the flange
    # and lands the magnet tens of mm off a far pose, docs/placement.md). The same for every
    # strategy. The arm speed is the config's (flow.toml: 100 mm/s, 60 deg/s; the others the FRI
    # output's 50 mm/s, 30 deg/s: at 100 mm/s the helix's margin runs tripped the FRI IK).
    import tempfile

    text = path.read_text()
    if PLANNED_EXTRA.get("_free_twist"):
        # --free-twist: the free-twist IK about the magnet's own axis (tool_point_mm) on every cell
        text = text.replace("free_twist = false", "free_twist = true")
    elif phantom == "sinusoid":
        text = text.replace("free_twist = true", "free_twist = false")
    folder_rel = path.parent
    text = text.replace('"../phantoms/', f'"{REPO}/etc/phantoms/').replace('"../../out/', f'"{REPO}/out/')
    text = text.replace('"phantoms/', f'"{REPO}/etc/phantoms/').replace('"../out/', f'"{REPO}/out/')
    del folder_rel
    tmp = Path(tempfile.mkdtemp(prefix="vistad-placement-")) / path.name
    tmp.write_text(text)
    path = tmp
    raw = read_toml(path)
    folder = REPO / "etc" / "phantoms" / phantom
    act = dict(raw.get("actuation") or {})
    margin_table = dict(act.get("margin") or {})
    nav = {}
    if strategy == "margin":
        act = {"use": "margin", "margin": margin_table}
        nav = {"twin": str(folder / "twin.json")}
    elif strategy == "adaptive":
        act = {"use": "margin", "margin": margin_table}
        nav = {"twin": str(folder / "twin_adaptive.json")}
    elif strategy == "planned":
        fri = (raw.get("output") or {}).get("fri") or {}
        planned = {**margin_table, **dict(act.get("planned") or {}), "plan": str(folder / "plan.json"),
                   "transit_mm_s": float(fri.get("v_max_mm_s", 50.0)), "transit_deg_s": float(fri.get("w_max_deg_s", 30.0)),
                   **{k: v for k, v in PLANNED_EXTRA.items() if not k.startswith("_")}}
        act = {"use": "planned", "planned": planned}
        nav = {"twin": str(folder / "twin.json")}
    else:
        raise SystemExit(f"unknown strategy {strategy!r}; expected margin, adaptive or planned")
    safety = {**dict(raw.get("safety") or {}), "max_step_mm": 150.0}
    return bench_config(path, daemon={"max_run_s": 600.0, "log_level": "error"}, actuation=act, navigation=nav,
                        sim={"seed": seed}, safety=safety)


async def _run(cfg) -> tuple[dict, list, list]:
    d = Daemon(cfg, executor=InlineExecutor())
    samples: list[tuple[float, float, float]] = []   # (t, s, theta) while rotating
    stop = asyncio.Event()

    async def sample() -> None:
        while not stop.is_set():
            await asyncio.sleep(SAMPLE_S)
            world = getattr(d, "ctx", None) and d.ctx.shared.get("sim.world")
            if world is None or world.t is None:
                continue
            st = world.robot_state(asyncio.get_running_loop().time())
            cmd = getattr(d, "actuation", None) and d.actuation.last_command
            magnet = world._magnet_mm   # the measured magnet (arm telemetry), bench-only peek
            # count only where the arm is at its commanded pose (not in transit)
            if st.rotating and cmd is not None and magnet is not None and \
                    float(np.linalg.norm(np.asarray(magnet) - np.asarray(cmd.position_mm))) <= 2.0:
                samples.append((st.t, st.s_mm, st.theta_deg))

    task = asyncio.create_task(sample())
    try:
        s = await d.serve()
    finally:
        stop.set()
        await task
    act = getattr(d, "actuation", None)
    stats = act.stats() if act is not None else {}
    return {**s, "_actuation": stats}, list(_commands), samples


def measure(phantom: str, strategy: str, seed: int) -> dict:
    _commands.clear()
    cfg = _config(phantom, strategy, seed)
    loop = looptime.new_event_loop(start=0.0)
    w0 = time.perf_counter()
    try:
        summary, cmds, samples = loop.run_until_complete(_run(cfg))
    finally:
        loop.close()
    moves_f = moves_b = 0
    t_start = t_turn = t_end = None
    travel_mm = travel_deg = 0.0
    last_pose = None
    move_reasons: dict[str, int] = {}
    for c in cmds:
        if c.rotating and t_start is None:
            t_start = c.t_issued
        if c.rotating and int(c.sense) < 0 and t_turn is None:
            t_turn = c.t_issued
        if c.reason == "done":
            t_end = c.t_issued
        if c.arm_move:
            move_reasons[c.reason] = move_reasons.get(c.reason, 0) + 1
            # a routed move (the planned strategy's waypoints, reason "route", then its target)
            # is one arm movement, as the strategy counts it
            if c.reason == "route":
                pass
            elif t_turn is None:
                moves_f += 1
            else:
                moves_b += 1
            p, a = np.asarray(c.position_mm), np.asarray(c.spin_axis)
            if last_pose is not None:
                step = float(np.linalg.norm(p - last_pose[0]))
                travel_mm += step
                travel_deg += math.degrees(math.acos(min(1.0, abs(float(a @ last_pose[1])))))
            last_pose = (p, a)
    thetas = [th for (_, _, th) in samples]
    worst = max(thetas) if thetas else float("nan")
    ok = summary.get("result") == "done" and summary.get("final_milestone") == 0
    return {
        "phantom": phantom, "strategy": strategy, "seed": seed, "result": summary.get("result"), "success": ok,
        "nav_s": summary.get("navigation_time_s"),
        "forward_s": None if t_start is None or t_turn is None else t_turn - t_start,
        "back_s": None if t_turn is None or t_end is None else t_end - t_turn,
        "moves": summary.get("arm_movements"), "moves_forward": moves_f, "moves_back": moves_b,
        "min_retention": math.cos(math.radians(worst)) if thetas else None, "worst_theta_deg": worst if thetas else None,
        "travel_mm": travel_mm, "travel_deg": travel_deg, "holds": summary.get("holds"),
        "waypoints": move_reasons.get("route", 0),
        # the largest loss of s against a leg's sense (margin/planned: max_setback_mm is held to it)
        # and the routed moves routed again because the robot moved meanwhile (planned)
        "max_setback_mm": summary["_actuation"].get("max_setback_mm"), "reroutes": summary["_actuation"].get("reroutes"),
        "move_reasons": move_reasons, "wall_s": time.perf_counter() - w0,
    }


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def _mean(rows, key):
    vals = [r[key] for r in rows if r[key] is not None and not (isinstance(r[key], float) and math.isnan(r[key]))]
    return statistics.fmean(vals) if vals else float("nan")


def _worker_init(planned_extra: dict) -> None:
    PLANNED_EXTRA.update(planned_extra)
    vlog.configure("error", "console")
    actuation_base.EventActuation._issue = _recording_issue


def _measure_cell(cell: tuple[str, str, int]) -> dict:
    return measure(*cell)


def _print_row(r: dict) -> None:
    ret = "-" if r["min_retention"] is None else f"{r['min_retention']:.3f}"
    def t(v):   # a leg time the commands did not show (no "done" command seen): "-", not 0.0
        return f"{'-':>6}" if v is None else f"{v:>6.1f}"

    print(f"{r['phantom']:<9} {r['strategy']:<9} {r['seed']:>4} {r['result']:<7} {t(r['nav_s'])} {t(r['forward_s'])} "
          f"{t(r['back_s'])} {r['moves']:>5} {r['moves_forward']:>3}/{r['moves_back']:<3} {ret:>7} "
          f"{r['travel_mm']:>7.0f} {r['travel_deg']:>7.0f} {r['wall_s']:>6.1f}", flush=True)


def _table(rows: list[dict], phantoms: list[str], strategies: list[str]) -> None:
    """The per (phantom, strategy) means over the seeds, the flow rows beside the paper's."""
    print()
    print(f"{'phantom':<9} {'strategy':<9} {'runs':>4} {'success':>7} {'nav s':>6} {'fwd s':>6} {'back s':>6} {'moves':>6} "
          f"{'fwd':>5} {'back':>5} {'min ret':>7} {'arm mm':>7} {'arm deg':>7}")
    for phantom in phantoms:
        for strategy in strategies:
            rs = [r for r in rows if r["phantom"] == phantom and r["strategy"] == strategy]
            if not rs:
                continue
            rets = [r["min_retention"] for r in rs if r["min_retention"] is not None]
            print(f"{phantom:<9} {strategy:<9} {len(rs):>4} {sum(r['success'] for r in rs) / len(rs):>7.0%} "
                  f"{_mean(rs, 'nav_s'):>6.1f} {_mean(rs, 'forward_s'):>6.1f} {_mean(rs, 'back_s'):>6.1f} "
                  f"{_mean(rs, 'moves'):>6.1f} {_mean(rs, 'moves_forward'):>5.1f} {_mean(rs, 'moves_back'):>5.1f} "
                  f"{(min(rets) if rets else float('nan')):>7.3f} {_mean(rs, 'travel_mm'):>7.0f} {_mean(rs, 'travel_deg'):>7.0f}")
            if phantom == "flow":
                p = PAPER_FLOW
                print(f"{'':<9} {'paper':<9} {'':>4} {'':>7} {p['forward_s'] + p['back_s']:>6.1f} {p['forward_s']:>6.1f} "
                      f"{p['back_s']:>6.1f} {p['forward_moves'] + p['back_moves']:>6} {p['forward_moves']:>5} {p['back_moves']:>5}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", default="helix,sinusoid,flow")
    ap.add_argument("--strategies", default="margin,adaptive,planned")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--json", type=Path, help="write every run's numbers here")
    ap.add_argument("--transit-pause", action="store_true", help="planned: stop the rotation while the arm travels")
    ap.add_argument("--free-twist", action="store_true",
                    help="every cell with [output.fri] free_twist = true (the IK turns about the magnet's own axis)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (cells in parallel; default 1)")
    ap.add_argument("--table-from", type=Path, nargs="+", metavar="JSON",
                    help="run nothing: print the table from these --json files (runs split over several invocations)")
    args = ap.parse_args()
    if args.transit_pause:
        PLANNED_EXTRA["transit_pause"] = True
    if args.free_twist:
        PLANNED_EXTRA["_free_twist"] = True
    if args.table_from:
        rows = [r for f in args.table_from for r in json.loads(f.read_text())]
        _table(rows, args.phantoms.split(","), args.strategies.split(","))
        return 0
    print(f"{'phantom':<9} {'strategy':<9} {'seed':>4} {'result':<7} {'nav s':>6} {'fwd s':>6} {'back s':>6} {'moves':>5} "
          f"{'f/b':>7} {'min ret':>7} {'arm mm':>7} {'arm deg':>7} {'wall s':>6}", flush=True)
    cells = [(phantom, strategy, seed) for phantom in args.phantoms.split(",")
             for strategy in args.strategies.split(",") for seed in _seeds(args.seeds)]
    rows: list[dict] = []

    def keep(r: dict) -> None:
        rows.append(r)
        if args.json:   # after every run, so a cut-short table keeps what it measured
            ordered = sorted(rows, key=lambda x: cells.index((x["phantom"], x["strategy"], x["seed"])))
            args.json.write_text(json.dumps(ordered, indent=1, allow_nan=False, default=lambda x: None))
        _print_row(r)

    if args.jobs <= 1:
        _worker_init(dict(PLANNED_EXTRA))
        for cell in cells:
            keep(measure(*cell))
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn"),
                                    initializer=_worker_init, initargs=(dict(PLANNED_EXTRA),)) as pool:
            for r in pool.map(_measure_cell, cells):
                keep(r)
    rows.sort(key=lambda x: cells.index((x["phantom"], x["strategy"], x["seed"])))
    _table(rows, args.phantoms.split(","), args.strategies.split(","))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, allow_nan=False, default=lambda x: None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
