"""The simulated bench, closed loop, in virtual time (looptime): navigation time, arm movements,
beam-on time and dose per phantom and actuation strategy, next to the paper's helical-phantom
figures (VISTA 80.7 s, 2.67 movements, 1.02 mGy; expert 152.3 s, 101.7, 1.93 mGy).

    .venv/bin/python bench/closed_loop.py [--strategies margin,rotation,continuous]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import looptime

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.bench.test_closed_loop import REPO, bench_config  # noqa: E402
from vistad import logging as vlog  # noqa: E402
from vistad.loop.daemon import Daemon, InlineExecutor  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="etc/vistad.toml,etc/examples/sinusoid.toml")
    ap.add_argument("--strategies", default="margin,rotation,continuous")
    ap.add_argument("--seeds", default="0")
    args = ap.parse_args()
    vlog.configure("error", "console")
    print(f"{'config':<28} {'strategy':<11} {'seed':>4} {'result':<8} {'nav s':>7} {'moves':>6} {'beam s':>7} {'mGy':>6} {'holds':>5} {'wall s':>6}")
    for cfgname in args.configs.split(","):
        for strategy in args.strategies.split(","):
            for seed in (int(x) for x in args.seeds.split(",")):
                cfg = bench_config(REPO / cfgname, daemon={"max_run_s": 600.0}, actuation={"use": strategy}, sim={"seed": seed})
                loop = looptime.new_event_loop(start=0.0)
                w0 = time.perf_counter()
                try:
                    s = loop.run_until_complete(Daemon(cfg, executor=InlineExecutor()).serve())
                finally:
                    loop.close()
                print(f"{cfgname:<28} {strategy:<11} {seed:>4} {s['result']:<8} {s['navigation_time_s'] or 0:>7.1f} {s['arm_movements']:>6} "
                      f"{s['xray_on_time_s'] or 0:>7.1f} {s['dose_mgy'] or 0:>6.3f} {s['holds']:>5} {time.perf_counter() - w0:>6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
