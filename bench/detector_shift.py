"""Detection under a shift of the image model: both detectors on :mod:`vistad.sim.xray_variants`.

For every variant x phantom x seed a sequence of ``--frames`` frames is rendered by the second
image model (never the bench's renderer) and run through the detector and the milestone localizer
as the loop runs them (the localizer's hint feeds the next frame's search; the scored detection is
the one a ``vistad replay`` line would carry). Plugin defaults except the robot's configured size
(the variant's own, as a user would configure it); no ``roi_px``: the default ROI is the band
around the twin's projected centerline. A detection is correct within 2 mm of the truth (as
``vistad replay --truth`` counts it).

Per variant: visible frames, detection rate, false rate (a detection not at the robot, over all
frames), the longest streak of visible frames without a correct detection, mean error (px) and
the detector's p50/p99 latency (wall, and CPU time: process_time, meaningful on a loaded machine). ``--explain-misses DIR`` writes, for every missed frame, the
detector's own explanation (the stage that rejected the best candidate) and a crop.

Seeds: ``--seeds`` (default 1000-1001, the held-out report seeds; development used 0-1).

    .venv/bin/python bench/detector_shift.py [--detectors blob,yolo] [--frames 400] [--seeds 1000,1001]
        [--phantoms helix,sinusoid] [--variants all] [--explain-misses DIR] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import logging

import numpy as np
import structlog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus  # noqa: E402
from vistad.clock import ManualClock  # noqa: E402
from vistad.protocols import PluginContext  # noqa: E402
from vistad.sim.xray_variants import VARIANTS, make_sequence  # noqa: E402

MATCH_MM = 2.0
FPS = 15.0


def build(detector: str, ctx: PluginContext, robot_length_mm: float, robot_diameter_mm: float, overrides: dict):
    from vistad.plugins.localizers.milestone import MilestoneLocalizer

    if detector == "blob":
        from vistad.plugins.detectors.blob import BlobDetector

        det = BlobDetector(BlobDetector.Options(robot_length_mm=robot_length_mm, robot_diameter_mm=robot_diameter_mm, **overrides), ctx)
    else:
        from vistad.plugins.detectors.yolo import YoloDetector

        det = YoloDetector(YoloDetector.Options(**overrides), ctx)
    return det, MilestoneLocalizer(MilestoneLocalizer.Options(), ctx)


def run_sequence(detectors: list[str], variant: str, phantom: str, seed: int, n_frames: int, image_size: int,
                 explain_dir: Path | None, overrides: dict) -> dict[str, dict]:
    """Every detector (each with its own localizer) in lockstep on one rendered sequence."""
    setup, frames = make_sequence(variant, phantom, seed, n_frames, image_size)
    p = setup.params
    clock = ManualClock(0.0)
    ctx = PluginContext(clock=clock, bus=Bus(), report_fault=lambda f: None, twin=setup.twin, projection=setup.registration)
    runs = {d: build(d, ctx, p.robot_length_mm, p.robot_diameter_mm, overrides.get(d, {})) for d in detectors}
    mmpp = setup.mm_per_px
    sts = {d: {"frames": 0, "visible": 0, "detected": 0, "false": 0, "streak": 0, "longest": 0, "errors": [], "lat": [], "cpu": [],
               "stages": Counter()} for d in detectors}
    for fr in frames:
        t = fr.index / FPS
        clock.advance(max(0.0, t - clock.now()))
        for detector, (det, loc) in runs.items():
            st = sts[detector]
            hint = loc.hint(t)
            t0, c0 = time.perf_counter(), time.process_time()
            cands = det.detect(fr.image, hint)
            st["lat"].append(1e3 * (time.perf_counter() - t0))
            st["cpu"].append(1e3 * (time.process_time() - c0))
            state = loc.update(fr.index, t, cands)
            # what a `vistad replay` line carries
            chosen = cands[0] if cands else None
            if state is not None:
                chosen = state.detection
            st["frames"] += 1
            ok = False
            if fr.pixel is not None:
                st["visible"] += 1
                if chosen is not None:
                    e = math.hypot(chosen.u_px - fr.pixel[0], chosen.v_px - fr.pixel[1])
                    if e * mmpp <= MATCH_MM:
                        ok = True
                        st["detected"] += 1
                        st["errors"].append(e)
                    else:
                        st["false"] += 1
            elif chosen is not None:
                st["false"] += 1
            if fr.pixel is not None and not ok:
                st["streak"] += 1
                st["longest"] = max(st["longest"], st["streak"])
                # every miss is explained (the stage counts go in the table); crops only with --explain-misses
                rep = det.explain(fr.image, hint, fr.pixel)
                stage = rep.stage
                if stage in ("detected", "ranking") and chosen is None:
                    stage = "localizer gate"  # the detector had it; the localizer's gate refused it
                st["stages"][stage] += 1
                if explain_dir is not None:
                    name = f"{detector}_{variant}_{phantom}_s{seed}_f{fr.index:04d}"
                    rep.write(explain_dir, name, fr.image, {"truth_px": list(fr.pixel), "stage_in_loop": stage, "variant": variant,
                                                           "phantom": phantom, "seed": seed, "frame": fr.index,
                                                           "hint": None if hint is None else [hint.u_px, hint.v_px, hint.radius_px, hint.fresh],
                                                           "params": p.to_json()})
            else:
                st["streak"] = 0
    return sts


def run_recording(detector: str, folder: Path, twin_path: Path, reg_path: Path, config: Path | None, explain_dir: Path | None,
                  every: int = 1) -> dict:
    """A `vistad sim render` folder (PNG frames + truth.jsonl) through the detector and localizer,
    with no ROI, as ``vistad replay`` runs it; misses explained when ``explain_dir`` is given."""
    import cv2

    from vistad.config import read_toml
    from vistad.options import build_options
    from vistad.plugins.detectors.blob import BlobDetector
    from vistad.plugins.detectors.yolo import YoloDetector
    from vistad.plugins.localizers.milestone import MilestoneLocalizer
    from vistad.twin.model import Twin
    from vistad.twin.projection import load_registration

    twin, proj = Twin.load(twin_path), load_registration(reg_path)
    clock = ManualClock(0.0)
    ctx = PluginContext(clock=clock, bus=Bus(), report_fault=lambda f: None, twin=twin, projection=proj)
    raw = read_toml(config) if config else {}
    cls = BlobDetector if detector == "blob" else YoloDetector
    det = cls(build_options(cls.Options, (raw.get("detector") or {}).get(detector, {}), where=f"detector.{detector}", file=str(config)), ctx)
    loc = MilestoneLocalizer(MilestoneLocalizer.Options(), ctx)
    truth = [json.loads(l) for l in (folder / "truth.jsonl").read_text().splitlines() if l.strip()]
    truth = [t for t in truth if not t.get("dropped")]
    mmpp = proj.mm_per_px(np.mean(twin.milestones_mm, axis=0))
    st = {"frames": 0, "visible": 0, "detected": 0, "false": 0, "streak": 0, "longest": 0, "errors": [], "lat": [], "cpu": [], "stages": Counter()}
    for k, tr in enumerate(truth):
        img = cv2.imread(str(folder / "frames" / f"{int(tr['frame']):06d}.png"), cv2.IMREAD_GRAYSCALE)
        t = float(tr["t"])
        clock.advance(max(0.0, t - clock.now()))
        hint = loc.hint(t)
        t0, c0 = time.perf_counter(), time.process_time()
        cands = det.detect(img, hint)
        st["lat"].append(1e3 * (time.perf_counter() - t0))
        st["cpu"].append(1e3 * (time.process_time() - c0))
        state = loc.update(k, t, cands)
        chosen = cands[0] if cands else None
        if state is not None:
            chosen = state.detection
        st["frames"] += 1
        px = tr.get("pixel") if tr.get("visible", True) else None
        ok = False
        if px is not None:
            st["visible"] += 1
            if chosen is not None:
                e = math.hypot(chosen.u_px - px[0], chosen.v_px - px[1])
                ok = e * mmpp <= MATCH_MM
                st["detected" if ok else "false"] += 1
                if ok:
                    st["errors"].append(e)
        elif chosen is not None:
            st["false"] += 1
        if px is not None and not ok:
            st["streak"] += 1
            st["longest"] = max(st["longest"], st["streak"])
            rep = det.explain(img, hint, tuple(px))
            stage = "localizer gate" if rep.stage in ("detected", "ranking") and chosen is None else rep.stage
            if chosen is not None:
                stage = f"false ({rep.stage})"
            st["stages"][stage] += 1
            if explain_dir is not None:
                rep.write(explain_dir, f"{detector}_rec_f{int(tr['frame']):05d}", img,
                          {"truth_px": list(px), "stage_in_loop": stage, "frame": int(tr["frame"]),
                           "chosen": None if chosen is None else [chosen.u_px, chosen.v_px, chosen.confidence],
                           "hint": None if hint is None else [hint.u_px, hint.v_px, hint.radius_px, hint.fresh]})
        else:
            st["streak"] = 0
    return st


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detectors", default="blob,yolo")
    ap.add_argument("--variants", default="all", help=f"comma list of: {', '.join(VARIANTS)}")
    ap.add_argument("--phantoms", default="helix,sinusoid")
    ap.add_argument("--seeds", default="1000,1001", help="held-out report seeds (development used 0,1)")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--image-size", type=int, default=1024)
    ap.add_argument("--explain-misses", type=Path, default=None, metavar="DIR", help="write each miss's explanation and crop here")
    ap.add_argument("--option", action="append", default=[], metavar="[DETECTOR.]KEY=VALUE",
                    help="detector option override (JSON value), e.g. blob.background='\"box\"' or yolo.exposure='\"raw\"'")
    ap.add_argument("--json", type=Path, default=None, help="write the table as JSON")
    ap.add_argument("--recording", type=Path, default=None, metavar="DIR",
                    help="instead of the variants: a `vistad sim render --png` folder, replayed with no ROI")
    ap.add_argument("--twin", type=Path, default=Path("etc/phantoms/helix/twin.json"))
    ap.add_argument("--registration", type=Path, default=Path("etc/phantoms/helix/registration.json"))
    ap.add_argument("-c", "--config", type=Path, default=None, help="detector options from this config's [detector.NAME]")
    args = ap.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    if args.recording is not None:
        print(f"recording {args.recording} (no ROI: the twin's centerline band), twin {args.twin}, registration {args.registration}")
        _header("detector")
        for detector in args.detectors.split(","):
            _print(detector, run_recording(detector, args.recording, args.twin, args.registration, args.config, args.explain_misses))
        return 0
    variants = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    detectors = args.detectors.split(",")
    overrides: dict[str, dict] = {d: {} for d in detectors}
    for o in args.option:
        k, v = o.split("=", 1)
        det_name, _, key = k.rpartition(".")
        for d in ([det_name] if det_name else detectors):
            overrides.setdefault(d, {})[key] = json.loads(v)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    empty = lambda: {"visible": 0, "detected": 0, "false": 0, "frames": 0, "longest": 0, "lat": [], "cpu": [], "errors": [], "stages": Counter()}  # noqa: E731
    per: dict[str, dict[str, dict]] = {d: {} for d in detectors}
    print(f"(frames {args.frames} x seeds {seeds} x phantoms {args.phantoms}; image {args.image_size} px; detectors {', '.join(detectors)} in lockstep)")
    for v in variants:
        agg = {d: empty() for d in detectors}
        for ph in args.phantoms.split(","):
            for seed in seeds:
                for d, st in run_sequence(detectors, v, ph, seed, args.frames, args.image_size, args.explain_misses, overrides).items():
                    _add(agg[d], st)
        for d in detectors:
            per[d][v] = agg[d]
            _print(f"{d}:{v}", agg[d])
    for d in detectors:
        print(f"\n## {d}  (frames {args.frames} x seeds {seeds} x phantoms {args.phantoms}; image {args.image_size} px)")
        _header("variant")
        tot = empty()
        for v in variants:
            _add(tot, per[d][v])
            rows.append(_row(d, v, per[d][v]))
            _print(v, per[d][v])
        _print("ALL", tot)
        rows.append(_row(d, "ALL", tot))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, allow_nan=False))
    return 0


def _add(agg: dict, st: dict) -> None:
    for k in ("visible", "detected", "false", "frames"):
        agg[k] += st[k]
    agg["longest"] = max(agg["longest"], st["longest"])
    for k in ("lat", "cpu", "errors"):
        agg[k] += st[k]
    agg["stages"] += st["stages"]


def _header(first: str) -> None:
    print(f"{first:<26} {'visible':>7} {'detected':>9} {'false':>7} {'streak':>6} {'err px':>7} {'p50 ms':>7} {'p99 ms':>7} {'cpu p50':>7} {'cpu p99':>7}  misses by stage")


def _row(detector: str, variant: str, a: dict) -> dict:
    lat = np.asarray(a["lat"]) if a["lat"] else np.zeros(1)
    cpu = np.asarray(a["cpu"]) if a.get("cpu") else np.zeros(1)
    return {"detector": detector, "variant": variant, "frames": a["frames"], "visible": a["visible"],
            "detection_rate": round(a["detected"] / max(1, a["visible"]), 5), "false_rate": round(a["false"] / max(1, a["frames"]), 5),
            "longest_miss_streak": a["longest"], "mean_error_px": round(float(np.mean(a["errors"])) if a["errors"] else 0.0, 3),
            "p50_ms": round(float(np.percentile(lat, 50)), 2), "p99_ms": round(float(np.percentile(lat, 99)), 2),
            "cpu_p50_ms": round(float(np.percentile(cpu, 50)), 2), "cpu_p99_ms": round(float(np.percentile(cpu, 99)), 2),
            "misses_by_stage": dict(a["stages"])}


def _print(name: str, a: dict) -> None:
    r = _row("", name, a)
    stages = ", ".join(f"{k} {n}" for k, n in sorted(a["stages"].items(), key=lambda kv: -kv[1]))
    print(f"{name:<26} {r['visible']:>7} {100 * r['detection_rate']:>8.2f}% {100 * r['false_rate']:>6.2f}% {r['longest_miss_streak']:>6} "
          f"{r['mean_error_px']:>7.2f} {r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['cpu_p50_ms']:>7.2f} {r['cpu_p99_ms']:>7.2f}  {stages}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
