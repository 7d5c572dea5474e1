"""CPU per frame of the ``yolo`` detector by configuration: what it takes from a 2-core bench.

Wall latency on a shared, loaded machine says little; the CPU a call consumes (``process_time``
of this process: the calling thread plus onnxruntime's pool threads, spinning included) is what
the detector takes away from the renderer, the world physics and the loop on the bench, and it
barely moves with the load. Per configuration (``threads``, ``spin``, ``crop_px``) and path:

* ``crop``  - a fresh hint 3 px off the truth, radius ``--hint-radius`` (the tracking path);
* ``full``  - no hint: the band around the twin's projected centerline (start-up, after a loss).

Columns: wall p50 / p99 and CPU p50 / mean (ms per call), CPU / wall (cores busy during a call).

    .venv/bin/python bench/detector_cpu.py [--frames 140] [--configs "t=2,spin=1,crop=320;t=1,spin=0,crop=320"]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus  # noqa: E402
from vistad.clock import ManualClock  # noqa: E402
from vistad.plugins.detectors.yolo import YoloDetector  # noqa: E402
from vistad.protocols import PluginContext  # noqa: E402
from vistad.sim.dataset import carm_view, heldout_phantom, render_sequence  # noqa: E402
from vistad.sim.xray_variants import twin_from_phantom  # noqa: E402
from vistad.types import SearchHint  # noqa: E402

DEFAULT_CONFIGS = "t=2,spin=1,crop=320;t=2,spin=0,crop=320;t=1,spin=0,crop=320;t=1,spin=0,crop=224;t=1,spin=0,crop=160"


def _ctx() -> PluginContext:
    ph = heldout_phantom()
    proj, _ = carm_view(ph, None, 1024)
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin_from_phantom(ph), projection=proj)


def _parse(spec: str) -> dict:
    kv = dict(p.split("=", 1) for p in spec.split(","))
    return {"threads": int(kv.get("t", 2)), "spin": kv.get("spin", "0") in ("1", "true"), "crop_px": int(kv.get("crop", 320))}


def _measure(det: YoloDetector, frames, hinted: bool, radius_px: float, warm: int = 10) -> tuple[np.ndarray, np.ndarray]:
    def hint(fr):
        return SearchHint(fr.pixel[0] + 3.0, fr.pixel[1] - 2.0, radius_px) if hinted else None

    for fr in frames[:warm]:
        det.detect(fr.image, hint(fr))
    wall, cpu = [], []
    for fr in frames:
        h = hint(fr)
        c0, t0 = time.process_time(), time.perf_counter()
        det.detect(fr.image, h)
        wall.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return np.asarray(wall), np.asarray(cpu)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=140)
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help="';'-separated t=THREADS,spin=0|1,crop=PX")
    ap.add_argument("--hint-radius", type=float, default=20.0, help="the fresh hint's radius (px)")
    ap.add_argument("--no-full", action="store_true", help="only the crop path")
    a = ap.parse_args()
    per = max(1, a.frames // 7)
    frames = [f for tilt in (0, 15, 30, 45, 60, 75, 90) for f in render_sequence(float(tilt), per)]
    ctx = _ctx()
    print(f"yolo detector CPU per call: {len(frames)} frames 1024x1024, band ROI, hint radius {a.hint_radius:.0f} px")
    print(f"{'config':<28}{'path':<6}{'wall p50':>9}{'wall p99':>9}{'cpu p50':>9}{'cpu mean':>9}{'cpu/wall':>9}{'found':>7}")
    for spec in a.configs.split(";"):
        o = _parse(spec)
        det = YoloDetector(YoloDetector.Options(**o), ctx)
        for path in ("crop",) if a.no_full else ("crop", "full"):
            wall, cpu = _measure(det, frames, path == "crop", a.hint_radius)
            ratio = cpu.sum() / max(wall.sum(), 1e-9)
            print(f"{spec:<28}{path:<6}{np.median(wall):9.2f}{np.percentile(wall, 99):9.2f}{np.median(cpu):9.2f}{cpu.mean():9.2f}{ratio:9.2f}"
                  f"{det.stats['detections']:>7}")
            det.stats["detections"] = 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
