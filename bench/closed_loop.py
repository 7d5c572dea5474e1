"""The simulated bench, closed loop, in virtual time (looptime): navigation time, arm movements,
beam-on time and dose per phantom and actuation strategy, next to the paper's helical-phantom
figures (VISTA 80.7 s, 2.67 movements, 1.02 mGy; expert 152.3 s, 101.7, 1.93 mGy), and the wall
and CPU time each run took (goal: <= 7 s wall per helix run on a quiet 2-core machine).

    .venv/bin/python bench/closed_loop.py [--strategies margin,rotation,continuous]
    .venv/bin/python bench/closed_loop.py --configs etc/vistad.toml --strategies margin --seeds 0,1,2
    # same seeds -> same summaries: record on one commit, check on another
    .venv/bin/python bench/closed_loop.py --configs etc/vistad.toml --seeds 0,1,2 --record /tmp/before.json
    .venv/bin/python bench/closed_loop.py --configs etc/vistad.toml --seeds 0,1,2 --check /tmp/before.json

Each run is the bench config of tests/bench (free UDP ports, inline rendering) on a virtual-time
loop. ``--noop-cycles`` is looptime's count of empty loop iterations before each jump of
virtual time (looptime's default is 42; 1 is what `vistad sweep` uses, and gives the same
summaries: tests/sweep/test_sweep_identity.py); ``--loop-lag-ms`` the loop-lag monitor's
interval (the config's key; since session 6 the monitor is not started on a virtual-time loop,
where every lag is 0 by construction, so the key no longer changes a run here and the summary's
``loop_lag_ms`` / ``timer_lag_ms`` are null; an older --record file's all-zero lags compare
equal to null). ``--no-recording`` leaves out the per-frame
recording output (as `vistad sweep` does). ``--record`` / ``--check`` write / compare every
run's summary (everything but the session id, the plugin list and the recording's own stats),
so that a speed change can be shown to change no result; ``--check`` exits 1 on a difference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import looptime

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.bench.test_closed_loop import REPO, bench_config  # noqa: E402
from vistad import logging as vlog  # noqa: E402
from vistad.loop.daemon import Daemon, InlineExecutor  # noqa: E402


def comparable(s: dict) -> dict:
    """The summary less what legitimately differs between identical runs (session id, plugin
    versions, the recording's own file stats, the loop-lag sample counts); idempotent."""
    out = {k: v for k, v in s.items() if k not in ("session", "outputs", "plugins")}
    out["outputs"] = {k: v for k, v in s.get("outputs", {}).items() if k != "recording"}
    for k in ("loop_lag_ms", "timer_lag_ms"):
        # virtual time: the monitor is not started (null: not measured); a --record file from
        # before that change has all-zero lags there (0 by construction): the same "not measured"
        v = out.get(k)
        if isinstance(v, dict):
            v = {q: x for q, x in v.items() if q != "n"}
            out[k] = None if not any(v.values()) else v
    return json.loads(json.dumps(out, sort_keys=True, default=str))


def diff(a: object, b: object, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'before' if k in a else 'after'}")
            else:
                out += diff(a[k], b[k], f"{path}.{k}")
        return out
    return [] if a == b else [f"{path}: {a!r} -> {b!r}"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="etc/vistad.toml,etc/examples/sinusoid.toml")
    ap.add_argument("--strategies", default="margin,rotation,continuous")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--max-run-s", type=float, default=600.0, help="virtual seconds before a run ends as a failure")
    ap.add_argument("--noop-cycles", type=int, default=1, help="looptime's empty loop iterations per time jump (its default: 42)")
    ap.add_argument("--no-recording", action="store_true", help="leave out the recording output (as vistad sweep does)")
    ap.add_argument("--loop-lag-ms", type=float, default=5.0,
                    help="the loop-lag monitor's sampling interval (5: the config's default; in virtual time every lag is 0)")
    ap.add_argument("--cv-threads", type=int, default=None,
                    help="OpenCV's thread count (default: its own, a thread per core; 1: as a vistad sweep task runs)")
    ap.add_argument("--record", type=Path, default=None, help="write every run's summary here (JSON)")
    ap.add_argument("--check", type=Path, default=None, help="compare every run's summary with this --record file; exit 1 on a difference")
    args = ap.parse_args()
    vlog.configure("error", "console")
    if args.cv_threads is not None:
        import cv2

        cv2.setNumThreads(args.cv_threads)
    before = json.loads(args.check.read_text()) if args.check else None
    recorded: dict[str, dict] = {}
    differ = 0
    walls, cpus = [], []
    print(f"{'config':<28} {'strategy':<11} {'seed':>4} {'result':<8} {'nav s':>7} {'moves':>6} {'beam s':>7} {'mGy':>6} {'holds':>5} {'wall s':>6} {'cpu s':>6}"
          + ("  same" if before is not None else ""))
    for cfgname in args.configs.split(","):
        for strategy in args.strategies.split(","):
            for seed in (int(x) for x in args.seeds.split(",")):
                if args.no_recording:
                    cfg = _without_recording(cfgname, strategy, seed, args.max_run_s, args.loop_lag_ms)
                else:
                    cfg = bench_config(REPO / cfgname, daemon={"max_run_s": args.max_run_s}, actuation={"use": strategy}, sim={"seed": seed},
                                       deadline={"loop_lag_interval_ms": args.loop_lag_ms})
                loop = looptime.new_event_loop(start=0.0, noop_cycles=args.noop_cycles)
                w0, c0 = time.perf_counter(), time.process_time()
                try:
                    s = loop.run_until_complete(Daemon(cfg, executor=InlineExecutor()).serve())
                finally:
                    loop.close()
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                walls.append(wall)
                cpus.append(cpu)
                key = f"{cfgname}|{strategy}|{seed}|{args.max_run_s}"
                recorded[key] = comparable(s)
                same = ""
                if before is not None:
                    if key not in before:
                        same = "  (not in --check file)"
                    else:
                        d = diff(comparable(before[key]), recorded[key])
                        same = "  yes" if not d else f"  NO: {len(d)} differences"
                        if d:
                            differ += 1
                            for line in d[:20]:
                                print(f"      {line}")
                print(f"{cfgname:<28} {strategy:<11} {seed:>4} {s['result']:<8} {s['navigation_time_s'] or 0:>7.1f} {s['arm_movements']:>6} "
                      f"{s['xray_on_time_s'] or 0:>7.1f} {s['dose_mgy'] or 0:>6.3f} {s['holds']:>5} {wall:>6.1f} {cpu:>6.1f}{same}", flush=True)
    print(f"mean wall {sum(walls) / len(walls):.2f} s, mean cpu {sum(cpus) / len(cpus):.2f} s per run; "
          f"noop_cycles {args.noop_cycles}, opencv threads {_cv_threads()}, loop lag every {args.loop_lag_ms:g} ms, recording {'off' if args.no_recording else 'on'}; "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    if args.record:
        args.record.write_text(json.dumps(recorded, indent=1, sort_keys=True))
    if before is not None:
        print(f"summaries identical to {args.check}: {'yes' if not differ else f'NO ({differ} runs differ)'}")
        return 1 if differ else 0
    return 0


def _cv_threads() -> int:
    import cv2

    return cv2.getNumThreads()


def _without_recording(cfgname: str, strategy: str, seed: int, max_run_s: float, loop_lag_ms: float):
    from tests.bench.test_closed_loop import free_udp_ports
    from vistad.config import load_config, read_toml

    path = REPO / cfgname
    raw = read_toml(path)
    client, controller = free_udp_ports(2)
    raw["output"]["fri"].update(local_port=client, controller_port=controller)
    raw["output"]["sim_robot"].update(bind_port=controller, client_port=client)
    raw["output"]["use"] = [u for u in raw["output"]["use"] if u != "recording"]
    raw["output"].pop("recording", None)
    raw["daemon"].update(loop="asyncio", max_run_s=max_run_s)
    raw["source"]["sim"]["render_thread"] = False
    raw.setdefault("deadline", {})["loop_lag_interval_ms"] = loop_lag_ms
    raw.setdefault("actuation", {})["use"] = strategy
    raw.setdefault("sim", {})["seed"] = seed
    return load_config(path, raw=raw)


if __name__ == "__main__":
    sys.exit(main())
