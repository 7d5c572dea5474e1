"""Per-frame latency of the ``yolo`` detector on 1024 x 1024 frames (batch 1, after warm-up).

Paths compared (all with 2 threads by default):

* ``ort crop``  - onnxruntime on a ``crop_px`` crop around a fresh hint (the tracking path);
* ``ort full``  - onnxruntime on the whole frame letterboxed to ``full_imgsz`` (no twin, no ROI);
* ``ort full band`` - the full search as the loop runs it without a hint (start-up, after a
                  loss): the default ROI, the band around the twin's projected centerline; its box
                  at ``search_scale`` proposes and native-scale windows confirm (issue 11: p99
                  <= 30 ms);
* ``ort full band 1 pass`` - the same search as one pass at native scale (``search_scale = 1``,
                  the behaviour before issue 11's change), for comparison on the same machine;
* ``... no robot`` - both on the same frames with the robot painted out (background from 60 px
                  beside it): the search finds nothing and retries on the exposure-flattened
                  patch, the most a full search costs;
* ``lost, no robot`` - what a frame costs after a loss when the robot is not there: the crop
                  around the stale hint (and its flattened retry), then the full search;
* ``ul full``   - Ultralytics ``model.predict`` on the whole frame (imgsz ``full_imgsz``, torch),
                  the reference the crop path must beat by >= 2x;
* ``ul crop``   - Ultralytics predict on the same crop (for completeness).

Goals: ort crop p99 <= 25 ms and >= 2x faster than Ultralytics full-frame predict (issue 5);
ort full band p99 <= 30 ms (issue 11), its accuracy on the held-out sequences printed beside it
(every frame searched whole, no hint; ``bench/detector_full.py`` does more sequences and the
second image model).
Each timing is the whole ``detect`` call (preprocess, network, decode, NMS). Frames are the
held-out simulated sequences (so the robot is really there and NMS does real work).

    .venv/bin/python bench/detector_latency.py [--frames 200] [--threads 2] [--no-ultralytics]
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
from vistad.plugins.detectors.yolo import PACKAGED_MODEL, YoloDetector  # noqa: E402
from vistad.protocols import PluginContext  # noqa: E402
from vistad.sim.dataset import render_sequence  # noqa: E402
from vistad.types import SearchHint  # noqa: E402


def _ctx(band: bool = False) -> PluginContext:
    if not band:
        return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None)
    # the held-out scene's twin (from its vessel) and the camera that renders it
    from vistad.sim.dataset import carm_view, heldout_phantom
    from vistad.sim.xray_variants import twin_from_phantom

    ph = heldout_phantom()
    proj, _ = carm_view(ph, None, 1024)
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin_from_phantom(ph), projection=proj)


def _time(det: YoloDetector, frames, hinted: bool, warm: int = 10) -> np.ndarray:
    for fr in frames[:warm]:
        det.detect(fr.image, SearchHint(fr.pixel[0], fr.pixel[1], 30.0) if hinted else None)
    ts = []
    fell_back = []
    for fr in frames:
        hint = SearchHint(fr.pixel[0] + 3.0, fr.pixel[1] - 2.0, 30.0) if hinted else None
        n0 = det.stats.get("fallbacks", 0)
        t0 = time.perf_counter()
        det.detect(fr.image, hint)
        ts.append(1e3 * (time.perf_counter() - t0))
        fell_back.append(det.stats.get("fallbacks", 0) > n0)
    t = np.asarray(ts)
    if hinted:
        fb = np.asarray(fell_back)
        _FALLBACKS[id(det)] = (int(fb.sum()), t[~fb])
    return t


def _time_stale(det: YoloDetector, frames, empty, warm: int = 10) -> np.ndarray:
    """Each robot-less frame with a stale hint at where the robot was (the loop after a loss)."""
    hints = [SearchHint(fr.pixel[0], fr.pixel[1], 30.0, fresh=False) for fr in frames]
    for e, h in list(zip(empty, hints))[:warm]:
        det.detect(e.image, h)
    ts = []
    for e, h in zip(empty, hints):
        t0 = time.perf_counter()
        det.detect(e.image, h)
        ts.append(1e3 * (time.perf_counter() - t0))
    return np.asarray(ts)


# detector id -> (frames whose crop found nothing and fell back to a full search, crop-only times)
_FALLBACKS: dict[int, tuple[int, np.ndarray]] = {}


def _robot_removed(frames) -> list:
    """The frames with the robot painted out: its box (+6 px) filled from 60 px to its side."""
    from types import SimpleNamespace

    out = []
    for fr in frames:
        img = fr.image.copy()
        if fr.bbox_px is not None:
            u0, v0, u1, v1 = (int(round(x)) for x in fr.bbox_px)
            u0, v0, u1, v1 = max(0, u0 - 6), max(0, v0 - 6), u1 + 7, v1 + 7
            du = 60 if u1 + 60 < img.shape[1] else -60 - (u1 - u0)
            img[v0:v1, u0:u1] = fr.image[v0:v1, u0 + du : u1 + du]
        out.append(SimpleNamespace(image=img, pixel=None))
    return out


def _ultralytics_predict(model_pt: Path, frames, imgsz: int, threads: int, warm: int = 10) -> np.ndarray:
    from vistad.detector.offline import load_ultralytics

    load_ultralytics(threads=threads, verbose=False)
    from ultralytics import YOLO

    m = YOLO(str(model_pt), task="detect")
    for fr in frames[:warm]:
        m.predict(fr.image, imgsz=imgsz, conf=0.25, verbose=False, device="cpu")
    ts = []
    for fr in frames:
        t0 = time.perf_counter()
        r = m.predict(fr.image, imgsz=imgsz, conf=0.25, verbose=False, device="cpu")[0]
        r.boxes.xywh.cpu().numpy()
        ts.append(1e3 * (time.perf_counter() - t0))
    return np.asarray(ts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model", type=Path, default=PACKAGED_MODEL)
    ap.add_argument("--crop-px", type=int, default=YoloDetector.Options.crop_px)
    ap.add_argument("--full-imgsz", type=int, default=640)
    ap.add_argument("--spin", type=int, choices=(0, 1), default=int(YoloDetector.Options.spin),
                    help="onnxruntime threads spin-wait (1) or sleep when idle (0, the plugin default)")
    ap.add_argument("--search-scale", type=float, default=YoloDetector.Options.search_scale)
    ap.add_argument("--confirm", type=int, default=YoloDetector.Options.confirm)
    ap.add_argument("--no-ultralytics", action="store_true")
    a = ap.parse_args()
    per = max(1, a.frames // 7)
    frames = [f for tilt in (0, 15, 30, 45, 60, 75, 90) for f in render_sequence(float(tilt), per)]
    opts = dict(model=str(a.model), threads=a.threads, spin=bool(a.spin), crop_px=a.crop_px, full_imgsz=a.full_imgsz,
                search_scale=a.search_scale, confirm=a.confirm)
    rows: list[tuple[str, np.ndarray]] = []
    crop = YoloDetector(YoloDetector.Options(**opts), _ctx())
    rows.append((f"ort crop {a.crop_px}", _time(crop, frames, hinted=True)))
    rows.append((f"ort full ->{a.full_imgsz}", _time(crop, frames, hinted=False)))
    band = YoloDetector(YoloDetector.Options(**opts), _ctx(band=True))
    box = band._roi_box(1024, 1024)  # noqa: SLF001 - printed for the record
    rows.append(("ort full band", _time(band, frames, hinted=False)))
    one = YoloDetector(YoloDetector.Options(**{**opts, "search_scale": 1.0}), _ctx(band=True))
    rows.append(("ort full band 1 pass", _time(one, frames, hinted=False)))
    empty = _robot_removed(frames)
    rows.append(("ort full band no robot", _time(band, empty, hinted=False)))
    rows.append(("ort full band 1 pass no robot", _time(one, empty, hinted=False)))
    rows.append(("ort lost, no robot", _time_stale(band, frames, empty)))
    rows.append(("ort lost, no robot, 1 pass", _time_stale(one, frames, empty)))
    pt = a.model.with_suffix(".pt")
    if not a.no_ultralytics and pt.is_file():
        try:
            rows.append((f"ul predict full ->{a.full_imgsz}", _ultralytics_predict(pt, frames, a.full_imgsz, a.threads)))
            ul = YoloDetector(YoloDetector.Options(backend="ultralytics", model=str(pt), threads=a.threads, crop_px=a.crop_px,
                                                   full_imgsz=a.full_imgsz), _ctx())
            rows.append((f"ul crop {a.crop_px}", _time(ul, frames, hinted=True)))
        except ImportError as e:
            print(f"(ultralytics not available: {e})")
    print(f"yolo detector latency: {len(frames)} frames 1024x1024, batch 1, {a.threads} threads, spin {a.spin}, "
          f"crop {a.crop_px}, search_scale {a.search_scale}, confirm {a.confirm}, model {a.model.name}")
    print(f"{'path':<30}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'mean ms':>9}")
    for name, t in rows:
        print(f"{name:<30}{np.median(t):9.2f}{np.percentile(t, 90):9.2f}{np.percentile(t, 99):9.2f}{t.mean():9.2f}")
    if id(crop) in _FALLBACKS:
        n_fb, only = _FALLBACKS[id(crop)]
        if n_fb:
            print(f"  ort crop: {n_fb} of {len(frames)} frames found nothing in the crop and fell back to the full search;"
                  f" crop-only p50 {np.median(only):.2f} / p99 {np.percentile(only, 99):.2f} ms")
    base = dict(rows)
    ref = next((v for k, v in base.items() if k.startswith("ul predict full")), None)
    c = rows[0][1]
    ok_p99 = np.percentile(c, 99) <= 25.0
    line = f"goal: crop p99 {np.percentile(c, 99):.1f} ms <= 25 ms: {'yes' if ok_p99 else 'NO'}"
    if ref is not None:
        sp = np.median(ref) / np.median(c)
        line += f"; crop vs ultralytics full predict: {sp:.1f}x faster (p50){' (>= 2x: yes)' if sp >= 2 else ' (>= 2x: NO)'}"
    print(line)
    fb = dict(rows)["ort full band"]
    from vistad.sim.dataset import HELDOUT_SEED_BASE, ORIENTATIONS_DEG, evaluate_detector
    from vistad.detector.evaluate import EvalStats

    acc = EvalStats()
    for st in evaluate_detector(band.detect, ORIENTATIONS_DEG, 30, seed=HELDOUT_SEED_BASE + 11).values():
        acc.add(st)
    print(f"goal: full band search (box {box[2] - box[0]}x{box[3] - box[1]} px, plan {band._full_plan(box)}) "  # noqa: SLF001
          f"p99 {np.percentile(fb, 99):.1f} ms <= 30 ms: "
          f"{'yes' if np.percentile(fb, 99) <= 30 else 'NO'}; held-out seed BASE+11 tracked with the band ROI: "
          f"detection {100 * acc.detection_rate:.1f} %, false {100 * acc.false_rate:.2f} %, error {acc.mean_error_px:.2f} px")
    for name, d in (("full band", band), ("full band 1 pass", one)):
        acc = EvalStats()
        for st in evaluate_detector(d.detect, ORIENTATIONS_DEG, 30, seed=HELDOUT_SEED_BASE + 11, track=False).values():
            acc.add(st)
        print(f"  {name}, every frame searched whole (seed BASE+11, {acc.frames} frames): detection {100 * acc.detection_rate:.2f} %, "
              f"false {100 * acc.false_rate:.2f} %, error {acc.mean_error_px:.3f} px (p95 {np.percentile(acc.errors_px, 95):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
