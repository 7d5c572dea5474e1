"""Accuracy and latency of the ``milestone`` and ``kalman`` localizers on simulated fluoroscopy.

Renders scripted forward / stop / back runs of a phantom with the simulated C-arm
(:class:`vistad.sim.carm.CArmRenderer`, the true camera as the registration, a twin straight
from the analytic centreline), detects the robot with the ``blob`` detector (each localizer
with its own search hints) and feeds every frame to each localizer, in three scenarios:

* ``clean``: 15 frames/s, every frame delivered;
* ``drop``: 15 frames/s, 20 % of the frames lost at random plus one 1 s burst with no
  detection (lost frames reach the localizer with no candidates, so a state exists at every
  frame time and the error counts there too);
* ``3hz``: 3 frames/s and 2 px Gaussian noise added to each detection's centroid.

The error columns come from the replay tool's own :func:`vistad.replay.summarize` over the
per-frame states (3-D error = |c(s_est) - true position|; milestone agreement against the
midpoint rule on the true s; ``max_off`` its largest index difference). ``jumps`` counts pass
jumps: onsets of runs of frames on the wrong pass, i.e. whose s is more than ``--jump-mm``
(10 mm) from the true s while c(s) projects within 3 mm (object scale) of the true robot pixel
-- the image agrees, the vessel position does not. ``far`` counts frames with |s error| >
``--jump-mm`` for any reason (e.g. coasting through a gap). ``unc``: fraction of frames flagged
uncertain.

Latency: ``localizer.update`` alone (time.perf_counter) over every frame of the runs above, and
in a dedicated loop (synthetic detections on the helix, 20 % loss, an occasional distractor,
``--latency-reps`` repetitions of 3000 updates; the median repetition's percentiles), which is
less disturbed by other work on a shared machine.

    .venv/bin/python bench/localizer_compare.py                 # sinusoid + loop, 1024 px
    .venv/bin/python bench/localizer_compare.py --size 512 --phantoms helix
    .venv/bin/python bench/localizer_compare.py --synthetic     # true pixel + 0.3 px noise, no renderer
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import structlog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.detectors.blob import BlobDetector
from vistad.plugins.localizers.kalman import KalmanLocalizer
from vistad.plugins.localizers.milestone import MilestoneLocalizer
from vistad.protocols import PluginContext
from vistad.replay import summarize
from vistad.sim.carm import CArmRenderer, RenderOptions, default_carm_for
from vistad.sim.phantoms import Phantom, get_phantom
from vistad.sim.trajectory import FrameDropper, Trajectory, forward_back
from vistad.twin.model import Twin, milestone_tangents
from vistad.types import Detection

# forward / stop / back segments per phantom (s range in mm, where the robot stops for 1 s)
ROUTES = {"loop": (20.0, 105.0, 60.0), "sinusoid": (10.0, 100.0, 50.0), "helix": (20.0, 140.0, 80.0),
          "flow": (10.0, 120.0, 60.0), "arc": (5.0, 75.0, 40.0), "straight": (5.0, 90.0, 45.0), "s_bend": (5.0, 52.0, 28.0)}
SCENARIOS = ("clean", "drop", "3hz")


def twin_from_phantom(phantom: Phantom, spacing_mm: float = 5.0) -> Twin:
    """A twin straight from the analytic centreline (stands in for `vistad twin build`)."""
    n = int(np.ceil(phantom.length_mm / spacing_mm)) + 1
    ms = np.linspace(0.0, phantom.length_mm, n)
    m = phantom.point_at(ms)
    return Twin(centerline_mm=phantom.sample(0.5), milestones_mm=m, milestone_s_mm=ms, tangents=milestone_tangents(m),
                spacing_mm=float(ms[1] - ms[0]), lumen_radius_mm=phantom.lumen_radius_mm)


@dataclass
class Frame:
    t: float
    image: np.ndarray | None
    truth: dict
    lost: bool


def make_frames(phantom: Phantom, proj, traj: Trajectory, scenario: str, seed: int, synthetic: bool) -> list[Frame]:
    fps = 3.0 if scenario == "3hz" else 15.0
    n = int(traj.duration_s * fps) + 1
    rng = np.random.default_rng(seed)
    dropper = FrameDropper(drop_rate=0.2 if scenario == "drop" else 0.0, seed=seed)
    burst = (0.45 * traj.duration_s, 0.45 * traj.duration_s + 1.0)  # mid-run, while moving
    renderer = None if synthetic else CArmRenderer(proj, phantom, RenderOptions(seed=seed))
    out = []
    for k in range(n):
        t = k / fps
        s = float(traj.s_at(t))
        lost = dropper.dropped() or (scenario == "drop" and burst[0] <= t < burst[1])
        if renderer is not None:
            img, truth = renderer.render(s, t, rng)
        else:
            c = phantom.point_at(s)
            uv = proj.project(c)
            img, truth = None, {"s_mm": s, "position_mm": [float(x) for x in c], "pixel": [float(uv[0]), float(uv[1])], "visible": True}
        out.append(Frame(t, img, truth, lost))
    return out


def run(loc_cls, opts, twin, proj, frames: list[Frame], scenario: str, seed: int, synthetic: bool, jump_mm: float):
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin, projection=proj)
    loc = loc_cls(opts, ctx)
    det = None if synthetic else BlobDetector(BlobDetector.Options(), ctx)
    rng = np.random.default_rng(seed + 99)
    lines, lat, s_err, unc = [], [], [], 0
    other_pass = []
    mmpp = proj.mm_per_px(np.mean(twin.milestones_mm, axis=0))
    noise_px = 2.0 if scenario == "3hz" else (0.3 if synthetic else 0.0)
    for k, f in enumerate(frames):
        if f.lost:
            cands: list[Detection] = []
        elif det is not None:
            cands = det.detect(f.image, loc.hint(f.t))
        else:
            cands = [Detection(f.truth["pixel"][0], f.truth["pixel"][1], 0.9)]
        if noise_px and cands:
            cands = [Detection(c.u_px + rng.normal(0, noise_px), c.v_px + rng.normal(0, noise_px), c.confidence) for c in cands]
        a = time.perf_counter()
        st = loc.update(k, f.t, cands)
        lat.append((time.perf_counter() - a) * 1e3)
        line = {"frame": k, "t": f.t, "detection": cands[0].to_json() if cands else None, "milestone": None, "position_mm": None}
        if st is not None:
            line.update(milestone=st.milestone, position_mm=list(st.position_mm), s_mm=st.s_mm)
            s_err.append(abs(st.s_mm - f.truth["s_mm"]))
            unc += bool(st.uncertain)
            est_px = proj.project(np.asarray(st.position_mm))
            image_agrees = math.hypot(est_px[0] - f.truth["pixel"][0], est_px[1] - f.truth["pixel"][1]) * mmpp < 3.0
            other_pass.append(s_err[-1] > jump_mm and image_agrees)
        lines.append(line)
    summ = summarize(lines, [f.truth for f in frames], twin, proj)
    wrong = np.asarray(other_pass, dtype=bool)
    jumps = int(np.count_nonzero(wrong[1:] & ~wrong[:-1]) + (wrong[0] if len(wrong) else 0))
    far = int(np.count_nonzero(np.asarray(s_err) > jump_mm))
    return summ, jumps, far, unc / max(1, len(frames)), lat


def latency_loop(reps: int, n: int = 3000, seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """(p50, p99, max) ms per localizer: the median repetition (by p99) of ``n`` updates."""
    phantom = get_phantom("helix")
    twin = twin_from_phantom(phantom)
    proj = default_carm_for(phantom, (1024, 1024))
    traj = forward_back(phantom.length_mm, speed_mm_s=8.0, s_start_mm=20.0, s_end_mm=220.0, stops=[(120.0, 1.0)], seed=seed)
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        t = k / 15.0
        uv = proj.project(phantom.point_at(float(traj.s_at(t % traj.duration_s))))
        cands = [] if rng.random() < 0.2 else [Detection(float(uv[0] + rng.normal(0, 0.3)), float(uv[1] + rng.normal(0, 0.3)), 0.8)]
        if rng.random() < 0.05:
            cands.append(Detection(float(uv[0] + rng.normal(0, 80)), float(uv[1] + rng.normal(0, 80)), 0.6))
        frames.append((t, cands))
    out = {}
    for cls in (MilestoneLocalizer, KalmanLocalizer):
        runs = []
        for _ in range(reps):
            ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin, projection=proj)
            loc = cls(cls.Options(), ctx)
            lat = np.empty(n)
            for k, (t, cands) in enumerate(frames):
                a = time.perf_counter()
                loc.update(k, t, cands)
                lat[k] = (time.perf_counter() - a) * 1e3
            runs.append((float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max())))
        runs.sort(key=lambda r: r[1])
        out[cls.name] = runs[len(runs) // 2]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--phantoms", default="sinusoid,loop")
    ap.add_argument("--size", type=int, default=1024, help="image width = height (px)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--speed", type=float, default=8.0, help="robot speed (mm/s)")
    ap.add_argument("--synthetic", action="store_true", help="detections = true pixel + noise, no renderer")
    ap.add_argument("--jump-mm", type=float, default=10.0)
    ap.add_argument("--latency-reps", type=int, default=5, help="repetitions of the dedicated latency loop (0 = skip)")
    ap.add_argument("--kalman", action="append", default=[], metavar="KEY=VALUE", help="a kalman option (repeatable), e.g. meas_std_px=2")
    args = ap.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    kalman_opts = {}
    for kv in args.kalman:
        key, _, val = kv.partition("=")
        kind = type(getattr(KalmanLocalizer.Options(), key))
        kalman_opts[key] = (val.lower() in ("1", "true", "yes")) if kind is bool else kind(val)

    print(f"localizer comparison: {args.size} px, {args.speed} mm/s, seed {args.seed}, "
          f"{'synthetic detections' if args.synthetic else 'rendered + blob detector'}")
    hdr = f"{'phantom':9} {'scenario':8} {'localizer':9} {'mean_mm':>8} {'p95_mm':>7} {'max_mm':>7} {'agree':>6} {'max_off':>7} {'jumps':>5} {'far':>4} {'unc':>5}"
    print(hdr)
    print("-" * len(hdr))
    lat_all: dict[str, list[float]] = {"milestone": [], "kalman": []}
    for name in args.phantoms.split(","):
        phantom = get_phantom(name.strip())
        s0, s1, stop = ROUTES.get(phantom.name, (0.1 * phantom.length_mm, 0.8 * phantom.length_mm, 0.45 * phantom.length_mm))
        traj = forward_back(phantom.length_mm, speed_mm_s=args.speed, s_start_mm=s0, s_end_mm=s1, stops=[(stop, 1.0)], seed=args.seed)
        twin = twin_from_phantom(phantom)
        proj = default_carm_for(phantom, (args.size, args.size))
        for scen in SCENARIOS:
            frames = make_frames(phantom, proj, traj, scen, args.seed, args.synthetic)
            for cls in (MilestoneLocalizer, KalmanLocalizer):
                opts = cls.Options(**kalman_opts) if cls is KalmanLocalizer else cls.Options()
                summ, jumps, far, unc, lat = run(cls, opts, twin, proj, frames, scen, args.seed, args.synthetic, args.jump_mm)
                lat_all[cls.name] += lat
                e = summ["error_3d_mm"] or {"mean": math.nan, "p95": math.nan, "max": math.nan}
                print(f"{phantom.name:9} {scen:8} {cls.name:9} {e['mean']:8.3f} {e['p95']:7.3f} {e['max']:7.2f} "
                      f"{summ['milestone_agreement']:6.3f} {summ['milestone_max_off']:7d} {jumps:5d} {far:4d} {unc:5.2f}")
    print()
    print(f"update latency (goal p99 <= 0.2 ms)  {'p50_ms':>7} {'p99_ms':>7} {'max_ms':>7}")
    for k, v in lat_all.items():
        x = np.asarray(v)
        print(f"  {k:9} runs above ({len(x):5d} frames) {np.percentile(x, 50):7.4f} {np.percentile(x, 99):7.4f} {x.max():7.3f}")
    if args.latency_reps > 0:
        for k, (p50, p99, mx) in latency_loop(args.latency_reps).items():
            print(f"  {k:9} dedicated loop (median of {args.latency_reps}) {p50:7.4f} {p99:7.4f} {mx:7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
