"""``yolo`` vs ``blob`` on the same held-out rendered sequences: detection rate, false
detections, 2D error and latency, per orientation (deg out of the image plane) and overall.

The sequences are :func:`vistad.sim.dataset.render_sequence` (a vessel curve and seeds never used
for training; the robot advancing 0.6 mm per frame). Each detector is driven as the loop would:
the first frame without a hint, then a fresh hint (radius ``--hint-radius``) at the previous
top candidate. ``--full`` instead searches every frame without a hint. The ROI is the operator's
box around the vessel (``--no-roi``: the whole frame).

    .venv/bin/python bench/detector_compare.py [--frames 30] [--full] [--no-roi]
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus  # noqa: E402
from vistad.clock import ManualClock  # noqa: E402
from vistad.protocols import PluginContext  # noqa: E402
from vistad.sim.carm import CArm  # noqa: E402
from vistad.sim.dataset import ORIENTATIONS_DEG, EvalStats, evaluate_detector, heldout_roi_px  # noqa: E402


def _ctx(roi) -> PluginContext:
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, roi_px=roi)


def _detectors(roi, args) -> dict[str, object]:
    out: dict[str, object] = {}
    from vistad.plugins.detectors.yolo import YoloDetector

    out["yolo"] = YoloDetector(YoloDetector.Options(threads=args.threads), _ctx(roi))
    if importlib.util.find_spec("vistad.plugins.detectors.blob") is not None:
        from vistad.plugins.detectors.blob import BlobDetector

        out["blob"] = BlobDetector(BlobDetector.Options(mm_per_px=CArm().mm_per_px_at_isocentre), _ctx(roi))
    else:
        print("(blob plugin not found: vistad/plugins/detectors/blob.py)")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30, help="frames per orientation")
    ap.add_argument("--full", action="store_true", help="no hints: search every frame whole")
    ap.add_argument("--no-roi", action="store_true", help="search the whole frame (no operator ROI)")
    ap.add_argument("--hint-radius", type=float, default=40.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--match-px", type=float, default=6.0, help="a top candidate this close to the truth is a detection")
    a = ap.parse_args()
    roi = None if a.no_roi else heldout_roi_px()
    dets = _detectors(roi, a)
    print(f"held-out sequences: {len(ORIENTATIONS_DEG)} orientations x {a.frames} frames, 1024x1024; "
          f"{'full-frame search' if a.full else 'tracking (hinted)'}; ROI {'none' if roi is None else tuple(round(x) for x in roi)}")
    hdr = f"{'detector':<8}{'tilt':>6}{'det %':>8}{'false %':>9}{'err px':>8}{'p50 ms':>8}{'p99 ms':>8}"
    print(hdr)
    for name, d in dets.items():
        res = evaluate_detector(d.detect, ORIENTATIONS_DEG, a.frames, match_px=a.match_px, hint_radius_px=a.hint_radius,
                                track=not a.full, timer=time.perf_counter)
        tot = EvalStats()
        for tilt, st in res.items():
            tot.add(st)
            s = st.summary()
            print(f"{name:<8}{tilt:6.0f}{100 * s['detection_rate']:8.1f}{100 * s['false_rate']:9.2f}{s['mean_error_px']:8.2f}"
                  f"{s['p50_ms']:8.2f}{s['p99_ms']:8.2f}")
        s = tot.summary()
        print(f"{name:<8}{'all':>6}{100 * s['detection_rate']:8.1f}{100 * s['false_rate']:9.2f}{s['mean_error_px']:8.2f}"
              f"{s['p50_ms']:8.2f}{s['p99_ms']:8.2f}   (missed {tot.missed}, false {tot.false}, extra-candidate frames {tot.extra})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
