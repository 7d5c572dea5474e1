"""Prediction-driven imaging against fixed-rate pulsing, closed loop, in virtual time (looptime).

For each bench config (helix: etc/vistad.toml, sinusoid: etc/examples/sinusoid.toml) and seed,
the same bench runs with ``[imaging] use = "fixed"`` and ``"adaptive"`` (both on the kalman
localizer, which adaptive needs; ``--baseline`` adds today's fixed + milestone). Per run:
success, navigation time, beam-on, dose, pulses fired/skipped, arm movements, wrong-milestone
commands and how far past the midpoint each milestone change was commanded, from the
simulator's truth in every frame record:

* a command derived from a state is *wrong* when the true s of its frame lies outside the
  commanded milestone's cell [mid(i-1), mid(i)] by more than ``--tolerance-mm`` (default 1 mm:
  twice the localizer's hysteresis plus its error);
* *past midpoint* = (true s at the commanded frame - the midpoint crossed) x sense, mm.

    .venv/bin/python bench/imaging.py --seeds 20 [--seed-list 3,4] [--workers 2] [--configs helix,sinusoid]
        [--no-free-twist]

``--no-free-twist`` runs the configs with ``[output.fri] free_twist = false`` (issue #15: on the
sinusoid cell, whose magnet is mounted across the flange, the twist-free IK put joint A4 on its
limit at a stall shift near the inlet and the run ended in an ik_failed HOLD; see
docs/imaging.md).

Prints one row per run (with ``--runs``) and a table per config x policy, then the ratios.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONFIGS = {"helix": "etc/vistad.toml", "sinusoid": "etc/examples/sinusoid.toml"}


def _config_path(name: str, free_twist: bool) -> Path:
    """The bench config; without free_twist a temp copy with ``free_twist = false`` (paths made absolute)."""
    root = Path(__file__).resolve().parents[1]
    path = root / CONFIGS[name]
    if free_twist:
        return path
    import tempfile

    text = path.read_text().replace("free_twist = true", "free_twist = false")
    for rel, folder in (('"../phantoms/', "etc/phantoms/"), ('"phantoms/', "etc/phantoms/"), ('"../../out/', "out/"), ('"../out/', "out/")):
        text = text.replace(rel, f'"{root}/{folder}')
    tmp = Path(tempfile.mkdtemp(prefix="vistad-imaging-")) / path.name
    tmp.write_text(text)
    return tmp


def run_one(args: tuple) -> dict:
    name, policy, localizer, seed, tol, adaptive_opts, free_twist = args
    import looptime
    import numpy as np

    from tests.bench.test_closed_loop import bench_config
    from vistad import bus as topics
    from vistad import logging as vlog
    from vistad.loop.daemon import Daemon, InlineExecutor

    vlog.configure("error", "console")
    cfg = bench_config(_config_path(name, free_twist), daemon={"max_run_s": 600.0}, sim={"seed": seed},
                       localizer={"use": localizer},
                       imaging={"use": policy, **({"adaptive": adaptive_opts} if policy == "adaptive" and adaptive_opts else {})})
    d = Daemon(cfg, executor=InlineExecutor())
    rows: list[tuple[float, int, int]] = []     # (true s, commanded milestone, sense) per state-derived command

    def on_record(rec) -> None:
        if rec.command is not None and rec.truth and rec.truth.get("s_mm") is not None:
            rows.append((float(rec.truth["s_mm"]), rec.command.milestone, int(rec.command.sense)))

    d.bus.subscribe(topics.RECORD, on_record)
    loop = looptime.new_event_loop(start=0.0)
    w0 = time.perf_counter()
    try:
        s = loop.run_until_complete(d.serve())
    finally:
        loop.close()
    ms = np.asarray(d.ctx.twin.milestone_s_mm, dtype=float)
    mids = 0.5 * (ms[:-1] + ms[1:])
    wrong, past, prev = 0, [], None
    for s_true, i, sense in rows:
        lo = mids[i - 1] if i > 0 else -math.inf
        hi = mids[i] if i < len(mids) else math.inf
        if s_true < lo - tol or s_true > hi + tol:
            wrong += 1
        if prev is not None and i != prev:
            crossed = mids[min(i, prev)]
            past.append((s_true - crossed) * (1 if i > prev else -1))
        prev = i
    return {
        "config": name, "free_twist": free_twist, "policy": policy, "localizer": localizer, "seed": seed,
        "result": s["result"], "navigation_time_s": s["navigation_time_s"], "xray_on_time_s": s["xray_on_time_s"],
        "dose_mgy": s["dose_mgy"], "pulses_fired": s["pulses_fired"], "pulses_skipped": s["pulses_skipped"],
        "arm_movements": s["arm_movements"], "holds": s["holds"], "safe_stops": s["safe_stops"],
        "wrong_commands": wrong, "past_mid_mean_mm": statistics.fmean(past) if past else None,
        "past_mid_max_mm": max(past) if past else None, "milestone_changes": len(past),
        "by_reason": s["imaging"].get("by_reason"), "wall_s": round(time.perf_counter() - w0, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="helix,sinusoid")
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1")
    ap.add_argument("--seed-list", default=None, help="explicit seeds, comma-separated (overrides --seeds)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tolerance-mm", type=float, default=1.0)
    ap.add_argument("--baseline", action="store_true", help="also fixed imaging on the milestone localizer")
    ap.add_argument("--runs", action="store_true", help="print every run")
    ap.add_argument("--only", default="", help="run only these policies (fixed,adaptive)")
    ap.add_argument("--adaptive", default="", help="adaptive options, e.g. sigma_mm=1.0,floor_hz=3")
    ap.add_argument("--json", type=Path, default=None, help="write every run as JSON lines here")
    ap.add_argument("--no-free-twist", action="store_true", help="run with [output.fri] free_twist = false")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seed_list.split(",")] if args.seed_list else list(range(args.seeds))
    variants = [("fixed", "kalman"), ("adaptive", "kalman")] + ([("fixed", "milestone")] if args.baseline else [])
    if args.only:
        variants = [v for v in variants if v[0] in args.only.split(",")]
    opts = {k: float(v) if "." in v else int(v) for k, v in (kv.split("=") for kv in args.adaptive.split(",") if kv)}
    jobs = [(c, p, loc, seed, args.tolerance_mm, opts, not args.no_free_twist) for c in args.configs.split(",") for p, loc in variants for seed in seeds]
    w0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = []
        for r in pool.imap_unordered(run_one, jobs):
            results.append(r)
            if args.runs:
                print(json.dumps(r), flush=True)
    if args.json:
        args.json.write_text("".join(json.dumps(r, allow_nan=False) + "\n" for r in results))
    hdr = (f"{'config':<9} {'policy':<9} {'loc':<9} {'runs':>4} {'success':>7} {'nav s':>7} {'beam s':>7} {'mGy':>6} "
           f"{'fired':>6} {'skipped':>7} {'moves':>6} {'holds':>5} {'wrong':>5} {'past mid mean/max mm':>21}")
    print(hdr)
    table = {}
    for c in args.configs.split(","):
        for p, loc in variants:
            rs = [r for r in results if r["config"] == c and r["policy"] == p and r["localizer"] == loc]
            ok = [r for r in rs if r["result"] == "done"]
            mean = lambda k: statistics.fmean([r[k] for r in ok if r[k] is not None]) if ok else float("nan")  # noqa: E731
            pm = [r["past_mid_mean_mm"] for r in ok if r["past_mid_mean_mm"] is not None]
            px = [r["past_mid_max_mm"] for r in ok if r["past_mid_max_mm"] is not None]
            row = dict(success=len(ok) / max(1, len(rs)), nav=mean("navigation_time_s"), beam=mean("xray_on_time_s"), dose=mean("dose_mgy"),
                       fired=mean("pulses_fired"), skipped=mean("pulses_skipped"), moves=mean("arm_movements"),
                       holds=sum(r["holds"] for r in rs), wrong=sum(r["wrong_commands"] for r in rs),
                       pm=statistics.fmean(pm) if pm else float("nan"), px=max(px) if px else float("nan"))
            table[(c, p, loc)] = row
            print(f"{c:<9} {p:<9} {loc:<9} {len(rs):>4} {row['success']:>7.0%} {row['nav']:>7.1f} {row['beam']:>7.1f} {row['dose']:>6.3f} "
                  f"{row['fired']:>6.0f} {row['skipped']:>7.0f} {row['moves']:>6.1f} {row['holds']:>5} {row['wrong']:>5} "
                  f"{row['pm']:>10.2f} / {row['px']:>6.2f}")
    for c in args.configs.split(","):
        f, a = table.get((c, "fixed", "kalman")), table.get((c, "adaptive", "kalman"))
        if f and a and f["dose"] > 0:
            print(f"{c}: adaptive dose {a['dose'] / f['dose']:.1%} of fixed, navigation time {a['nav'] / f['nav'] - 1:+.1%}")
    print(f"wall {time.perf_counter() - w0:.0f} s, {len(jobs)} runs, {args.workers} workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
