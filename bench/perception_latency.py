"""Per-frame latency of blob + milestone on 1024 x 1024 frames, one core.

Frames come from the simulated C-arm (vistad.sim.carm) rendering the helical phantom with
fiducials, a guidewire, a distractor blob, flicker and noise (falls back to the synthetic frames
of tests/perception/synth.py if the renderer is missing). They are rendered before timing; the
timed path per frame is what the daemon's perception task does:

    hint = localizer.hint(t); candidates = detector.detect(image, hint); localizer.update(...)

once with the localizer's hint (a window around the predicted position) and once without
(the whole ROI every frame). Goal: end-to-end p99 <= 5 ms. Stages are wall time
(perf_counter); ``e2e_cpu`` is the same span in thread CPU time, which leaves out the time the
thread was preempted on a shared machine.

    .venv/bin/python bench/perception_latency.py [--frames 400] [--phantom helix] [--size 1024]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import structlog

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.detectors.blob import BlobDetector
from vistad.plugins.localizers.milestone import MilestoneLocalizer
from vistad.protocols import PluginContext
from vistad.sim.phantoms import get_phantom
from vistad.twin.model import Twin, milestone_tangents

FPS = 15.0


def make_twin(points: np.ndarray, spacing_mm: float) -> Twin:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    spacing_mm = s[-1] / math.ceil(s[-1] / spacing_mm)
    ms = np.arange(0.0, s[-1] + 1e-9, spacing_mm)
    mp = np.stack([np.interp(ms, s, points[:, k]) for k in range(3)], axis=1)
    return Twin(centerline_mm=points, milestones_mm=mp, milestone_s_mm=ms, tangents=milestone_tangents(mp), spacing_mm=spacing_mm)


def frames_from_renderer(phantom_name: str, size: int, n: int):
    from vistad.sim.carm import (
        CArmRenderer,
        RenderOptions,
        default_carm_for,
        default_fiducials_mm,
    )

    phantom = get_phantom(phantom_name)
    proj = default_carm_for(phantom, image_size=(size, size))
    ropt = RenderOptions(seed=1, fiducials_mm=tuple(map(tuple, default_fiducials_mm(phantom))), wire=True,
                         blob_distractor=True, flicker=0.05, slow_gradient=0.1)
    renderer = CArmRenderer(proj, phantom, ropt)
    rng = np.random.default_rng(0)
    s = 2.0 + 8.0 * np.arange(n) / FPS
    s = 2.0 + np.abs((s - 2.0 + phantom.length_mm - 4.0) % (2 * (phantom.length_mm - 4.0)) - (phantom.length_mm - 4.0))
    frames = [renderer.render(float(x), k / FPS, rng)[0] for k, x in enumerate(s)]
    return phantom, proj, frames, ropt.robot_length_mm + ropt.robot_diameter_mm, "simulated C-arm"


def frames_synthetic(phantom_name: str, size: int, n: int):
    from tests.perception.synth import Robot, Scene, render
    from vistad.twin.projection import AffineProjection

    phantom = get_phantom(phantom_name)
    p = phantom.sample(1.0)
    c = 0.5 * (p.min(axis=0) + p.max(axis=0))
    A = np.array([[5.0, 0.0, 0.0, size / 2 - 5.0 * c[0]], [0.0, -5.0, 0.0, size / 2 + 5.0 * c[1]]])
    proj = AffineProjection(A=A, image_size=(size, size))
    frames = []
    for k in range(n):
        s = 2.0 + 8.0 * k / FPS
        u, v = proj.project(phantom.point_at(s))
        du, dv = proj.project(phantom.point_at(s + 0.5)) - proj.project(phantom.point_at(s - 0.5))
        r = Robot(float(u), float(v), math.degrees(math.atan2(dv, du)))
        frames.append(render(Scene(size=(size, size), robots=[r], gradient=(0.05, 0.02), noise_sigma=8.0,
                                   fiducials=[(100.0, 100.0, 10.0)], wires=[(50.0, 900.0, 950.0, 850.0, 2.5)]), seed=k))
    return phantom, proj, frames, 5.0, "synthetic (tests/perception/synth.py)"


def pct(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a) * 1e3, q))


def run(frames, twin, proj, robot_length_mm: float, use_hint: bool) -> dict[str, list[float]]:
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin, projection=proj)
    det = BlobDetector(BlobDetector.Options(robot_length_mm=robot_length_mm, use_hint=use_hint), ctx)
    loc = MilestoneLocalizer(MilestoneLocalizer.Options(), ctx)
    times: dict[str, list[float]] = {"hint": [], "detect": [], "localize": [], "end_to_end": [], "e2e_cpu": []}
    found = 0
    pc = time.perf_counter
    for k, img in enumerate(frames):
        t = k / FPS
        c0 = time.thread_time()
        t0 = pc()
        hint = loc.hint(t)
        t1 = pc()
        cands = det.detect(img, hint)
        t2 = pc()
        state = loc.update(k, t, cands)
        t3 = pc()
        c3 = time.thread_time()
        if k >= 5:  # warm-up frames (first-call allocations) are left out
            times["hint"].append(t1 - t0)
            times["detect"].append(t2 - t1)
            times["localize"].append(t3 - t2)
            times["end_to_end"].append(t3 - t0)
            times["e2e_cpu"].append(c3 - c0)
        found += state is not None and state.detection is not None
    times["_found"] = [found / len(frames)]
    times["_fallbacks"] = [det.stats["fallbacks"]]
    times["_full"] = [det.stats["frames"] - det.stats["window_searches"]]
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--phantom", default="helix")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic frames even if the renderer exists")
    ap.add_argument("--repeat", type=int, default=3, help="runs per mode; the table shows the run with the lowest end-to-end p99 "
                    "(a shared machine's preemptions inflate single runs)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    try:
        if args.synthetic:
            raise ImportError
        phantom, proj, frames, robot_len, origin = frames_from_renderer(args.phantom, args.size, args.frames)
    except ImportError:
        phantom, proj, frames, robot_len, origin = frames_synthetic(args.phantom, args.size, args.frames)
    twin = make_twin(phantom.sample(0.25), 7.77)
    print(f"{len(frames)} frames {args.size}x{args.size} from {origin}, phantom {args.phantom}, "
          f"{twin.n_milestones} milestones, cv2 threads {cv2.getNumThreads()}")
    print(f"{'mode':<10}{'stage':<12}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for mode, use_hint in (("hint", True), ("full", False)):
        runs = [run(frames, twin, proj, robot_len, use_hint) for _ in range(max(1, args.repeat))]
        t = min(runs, key=lambda r: pct(r["end_to_end"], 99))
        for stage in ("hint", "detect", "localize", "end_to_end", "e2e_cpu"):
            print(f"{mode:<10}{stage:<12}{pct(t[stage], 50):9.3f}{pct(t[stage], 99):9.3f}{pct(t[stage], 100):9.3f}")
        print(f"{mode:<10}{'tracked':<12}{100 * t['_found'][0]:8.1f}%   full-ROI searches {int(t['_full'][0])}, "
              f"window fallbacks {int(t['_fallbacks'][0])}; e2e p99 of all runs: "
              + ", ".join(f"{pct(r['end_to_end'], 99):.2f}" for r in runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
