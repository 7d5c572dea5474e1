"""Loop overhead with a no-op detector on 1024x1024 uint8 frames (issue 2's measurement).

Runs the real daemon (uvloop, real time, the detector on its thread pool) with a source that
hands out pre-made 1024x1024 frames at --fps, a detector that returns nothing, a localizer that
returns a fixed state and the null output. Prints per-stage and end-to-end p50/p99/max and the
event-loop lag p99. Goal: loop overhead p99 <= 1 ms, lag p99 <= 0.5 ms.

    .venv/bin/python bench/loop_overhead.py --seconds 30 --fps 30
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.config import dump_toml, load_config  # noqa: E402
from vistad.hookspecs import hookimpl  # noqa: E402
from vistad.loop.daemon import run  # noqa: E402
from vistad.types import Frame, NavState  # noqa: E402


class PremadeSource:
    name = "premade"
    kind = "source"

    @dataclass(frozen=True)
    class Options:
        fps: float = 30.0
        size: int = 1024

    def __init__(self, o, ctx):
        self.o, self.ctx = o, ctx
        rng = np.random.default_rng(0)
        self.images = [rng.integers(0, 255, (o.size, o.size), dtype=np.uint8) for _ in range(8)]

    async def frames(self):
        clock = self.ctx.clock
        t0 = clock.now()
        i = 0
        while True:
            await clock.sleep_until(t0 + i / self.o.fps)
            yield Frame(i, clock.now(), self.images[i % 8], "premade")
            i += 1

    async def close(self):
        pass


class NoopDetector:
    name = "noop"
    kind = "detector"

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, o, ctx):
        pass

    def detect(self, image, hint):
        return []


class FixedLocalizer:
    name = "fixed"
    kind = "localizer"

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, o, ctx):
        pass

    def update(self, seq, t, cands):
        return NavState(seq, t, 0, 0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))

    def hint(self, t):
        return None

    def reset(self):
        pass


class IdleActuation:
    name = "idle"
    kind = "actuation"
    arm_movements = 0
    done = False

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, o, ctx):
        pass

    def on_state(self, state, now):
        return None

    def request(self, what, state, now, goal=None):
        return None


class Plugins:
    @hookimpl
    def vistad_register_actuations(self):
        return [IdleActuation]

    @hookimpl
    def vistad_register_sources(self):
        return [PremadeSource]

    @hookimpl
    def vistad_register_detectors(self):
        return [NoopDetector]

    @hookimpl
    def vistad_register_localizers(self):
        return [FixedLocalizer]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--loop", default="uvloop", choices=("uvloop", "asyncio"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / "bench.toml"
        cfg_path.write_text(dump_toml({
            "daemon": {"loop": args.loop, "max_run_s": args.seconds, "exit_when_done": False, "status_interval_s": 5.0, "log_level": "warning"},
            "source": {"use": "premade", "premade": {"fps": args.fps}},
            "detector": {"use": "noop"},
            "localizer": {"use": "fixed"},
            "actuation": {"use": "idle"},
            "output": {"use": ["null"]},
            "rotor": {"use": "null"},
        }))
        from vistad import logging as vlog

        vlog.configure("warning", "console")
        cfg = load_config(cfg_path, extra_plugins=(Plugins(),))
        summary_path = Path(tmp) / "summary.json"
        run(cfg, summary_path=summary_path)
        s = json.loads(summary_path.read_text())
    print(f"loop overhead, no-op detector, 1024x1024 uint8, {args.fps:g} fps, {args.seconds:g} s, {args.loop}; frames {s['frames']}, dropped {s['frames_dropped']}")
    print(f"{'stage':<12} {'p50 ms':>9} {'p99 ms':>9} {'max ms':>9}")
    for k, v in s["latency_ms"].items():
        print(f"{k:<12} {v['p50']:>9.3f} {v['p99']:>9.3f} {v['max']:>9.3f}")
    lag = s["loop_lag_ms"]
    print(f"{'ready lag':<12} {lag['p50']:>9.3f} {lag['p99']:>9.3f} {lag['max']:>9.3f}   (call_soon -> run)")
    lag = s["timer_lag_ms"]
    print(f"{'timer lag':<12} {lag['p50']:>9.3f} {lag['p99']:>9.3f} {lag['max']:>9.3f}   (includes the loop's timer granularity)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
