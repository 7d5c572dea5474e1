"""Thread or process executor for the detector, beside a busy event loop (one process, the GIL).

The daemon's loop thread answers FRI every few ms and runs the world's physics; the renderer has
its own thread. In ``[daemon] detector_executor = "thread"`` the detector's Python parts
(pre-processing, decoding, NMS) take the same interpreter lock; in ``"process"`` they run in a
worker (the frame is pickled across). This bench runs the yolo detector (the bench config's
options, on the bench's own rendered helix frames at 15 fps) while a stand-in loop thread does
``--loop-work-ms`` of pure-Python work every ``--loop-period-ms`` and records how late each of
its ticks starts. Blocks of ``--block`` frames alternate between the two executors so that both
see the same machine load. Columns: detect wall p50 / p99 (ms, submit to result), loop tick
lateness p50 / p99 (ms).

    .venv/bin/python bench/detector_executor.py FRAMES_DIR [-c etc/examples/yolo.toml] [--frames 240]

FRAMES_DIR: ``vistad sim render etc/phantoms/helix/twin.json --fiducials --distractor --png --seed 3 -o DIR`` (DIR/frames).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus  # noqa: E402
from vistad.clock import MonotonicClock  # noqa: E402
from vistad.config import load_layered  # noqa: E402
from vistad.loop import detect_process  # noqa: E402
from vistad.loop.pipeline import make_context  # noqa: E402
from vistad.types import SearchHint  # noqa: E402


class StandInLoop(threading.Thread):
    """Pure-Python work of ``work_ms`` every ``period_ms``; the lateness of each tick."""

    def __init__(self, period_ms: float, work_ms: float) -> None:
        super().__init__(daemon=True)
        self.period_s, self.work_s = period_ms / 1e3, work_ms / 1e3
        self.late_ms: list[float] = []
        self.stop = False

    def run(self) -> None:
        nxt = time.perf_counter()
        while not self.stop:
            nxt += self.period_s
            while time.perf_counter() < nxt:
                time.sleep(max(0.0, min(0.001, nxt - time.perf_counter())))
            self.late_ms.append(1e3 * (time.perf_counter() - nxt))
            t_end = time.perf_counter() + self.work_s
            x = 0
            while time.perf_counter() < t_end:  # holds the GIL, like decode + IK + bookkeeping
                x += 1
            nxt = max(nxt, time.perf_counter() - self.period_s)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frames_dir", type=Path)
    ap.add_argument("-c", "--config", type=Path, default=Path("etc/examples/yolo.toml"))
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--block", type=int, default=20)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--loop-period-ms", type=float, default=10.0)
    ap.add_argument("--loop-work-ms", type=float, default=1.5)
    a = ap.parse_args()
    cfg = load_layered([a.config])
    sel = cfg.selection("detector")
    ctx = make_context(cfg, MonotonicClock(), Bus(), lambda f: None, {})
    files = sorted(a.frames_dir.glob("*.png"))[: a.frames]
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    truth = None
    tj = a.frames_dir.parent / "truth.jsonl"
    if tj.is_file():
        import json

        truth = [json.loads(line)["pixel"] for line in tj.read_text().splitlines()[: len(imgs)]]
    local = sel.create(ctx)
    executors = {
        "thread": (concurrent.futures.ThreadPoolExecutor(max_workers=1), local.detect),
        "process": (detect_process.make_executor(sel.info.cls, sel.options, ctx), detect_process.detect),
    }
    executors["process"][0].submit(detect_process.ping).result()
    loop = StandInLoop(a.loop_period_ms, a.loop_work_ms)
    loop.start()
    res: dict[str, dict[str, list[float]]] = {k: {"detect": [], "late": []} for k in executors}
    period = 1.0 / a.fps
    t_next = time.perf_counter()
    for b0 in range(0, len(imgs), a.block):
        for name, (ex, fn) in executors.items():
            n0 = len(loop.late_ms)
            for i in range(b0, min(b0 + a.block, len(imgs))):
                t_next += period
                time.sleep(max(0.0, t_next - time.perf_counter()))
                hint = SearchHint(truth[i][0] + 2.0, truth[i][1] - 2.0, 21.7) if truth else None
                t0 = time.perf_counter()
                ex.submit(fn, imgs[i], hint).result()
                res[name]["detect"].append(1e3 * (time.perf_counter() - t0))
            res[name]["late"].extend(loop.late_ms[n0:])
    loop.stop = True
    detect_process.kill_workers(executors["process"][0])
    print(f"detector executor beside a busy loop thread ({a.loop_work_ms} ms Python every {a.loop_period_ms} ms), "
          f"{len(imgs)} frames per executor, {a.config}")
    print(f"{'executor':<10}{'detect p50':>11}{'detect p99':>11}{'loop late p50':>14}{'loop late p99':>14}")
    for name, r in res.items():
        d, late = np.asarray(r["detect"]), np.asarray(r["late"])
        print(f"{name:<10}{np.median(d):11.2f}{np.percentile(d, 99):11.2f}{np.median(late):14.2f}{np.percentile(late, 99):14.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
