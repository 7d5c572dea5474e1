"""Accuracy of the ``yolo`` full-ROI search (no hint: start-up, after a loss), before/after.

Every frame is searched whole (no hint, no tracking), inside the default ROI: the band around
the twin's projected centerline. Two sets of held-out sequences, neither used for training or
for choosing the search's settings:

* ``heldout`` -- :func:`vistad.sim.dataset.render_sequence` (the held-out vessel curve, the bench
  renderer), every tilt 0-90 deg, ``--frames`` frames each, seeds ``--seeds`` (offsets from
  ``HELDOUT_SEED_BASE``); a top candidate within 6 px of the truth is correct;
* ``variants`` -- the second image model (:mod:`vistad.sim.xray_variants`: other silhouettes,
  0.5-2x scale, faint contrast, structured noise, blur, touching dots, a collimator edge), every
  variant on ``--phantoms``, seed ``--variant-seed``, ``--variant-frames`` frames each; correct
  within 2 mm (as ``bench/detector_shift.py``).

Per configuration: recall (correct top-1 / visible frames), precision (correct top-1 / frames
with a top-1), false (a wrong top-1 or a candidate with no robot, over all frames), mean / p95
localisation error of the correct ones (px), init (a correct top-1 with confidence >= 0.5, what
the localizers need to initialise at start-up), and the detect call's CPU time (``process_time``,
meaningful on a loaded machine). Configurations: ``--config NAME:KEY=VALUE,...`` (repeatable);
default ``before`` (``search_scale=1``: the one native-scale pass) and ``now`` (plugin defaults).

    .venv/bin/python bench/detector_full.py [--seeds 11,12] [--frames 30] [--variant-frames 40]
        [--config before:search_scale=1 --config now:]
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import structlog

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vistad.bus import Bus  # noqa: E402
from vistad.clock import ManualClock  # noqa: E402
from vistad.protocols import PluginContext  # noqa: E402

MATCH_PX = 6.0
MATCH_MM = 2.0
INIT_CONFIDENCE = 0.5  # the localizers' default init_min_confidence: a start-up search must reach it


class Score:
    def __init__(self) -> None:
        self.frames = self.visible = self.correct = self.with_top = self.false = self.init = 0
        self.err: list[float] = []
        self.cpu: list[float] = []

    def add(self, top, truth, tol_px: float) -> None:
        self.frames += 1
        if top is not None:
            self.with_top += 1
        if truth is None:
            self.false += int(top is not None)
            return
        self.visible += 1
        if top is None:
            return
        e = math.hypot(top.u_px - truth[0], top.v_px - truth[1])
        if e <= tol_px:
            self.correct += 1
            self.init += int(top.confidence >= INIT_CONFIDENCE)
            self.err.append(e)
        else:
            self.false += 1

    def row(self) -> str:
        rec = 100 * self.correct / self.visible if self.visible else float("nan")
        prec = 100 * self.correct / self.with_top if self.with_top else float("nan")
        fal = 100 * self.false / self.frames if self.frames else float("nan")
        ini = 100 * self.init / self.visible if self.visible else float("nan")
        err = np.asarray(self.err) if self.err else np.array([float("nan")])
        cpu = np.asarray(self.cpu) if self.cpu else np.array([float("nan")])
        return (f"{self.visible:6d}{rec:9.2f}{prec:9.2f}{fal:8.2f}{ini:8.1f}{err.mean():8.3f}{np.percentile(err, 95):8.2f}"
                f"{np.median(cpu):9.1f}{np.percentile(cpu, 99):9.1f}")


def _options(spec: str):
    from vistad.plugins.detectors.yolo import YoloDetector

    kw = {}
    for item in filter(None, spec.split(",")):
        k, _, v = item.partition("=")
        f = {f.name: f for f in YoloDetector.Options.__dataclass_fields__.values()}[k.strip()]
        if isinstance(f.default, bool):
            kw[k.strip()] = v.strip().lower() in ("1", "true", "yes")
        elif isinstance(f.default, (int, float)):
            kw[k.strip()] = type(f.default)(float(v))
        else:
            kw[k.strip()] = v
    return kw


def _detect_all(det, frames, score: Score, tol_px: float) -> None:
    for fr in frames:
        c0 = time.process_time()
        cands = det.detect(fr.image, None)
        score.cpu.append(1e3 * (time.process_time() - c0))
        score.add(cands[0] if cands else None, fr.pixel, tol_px)


def heldout(configs: dict[str, dict], seeds: list[int], n_frames: int) -> dict[str, Score]:
    from vistad.plugins.detectors.yolo import YoloDetector
    from vistad.sim.dataset import HELDOUT_SEED_BASE, ORIENTATIONS_DEG, carm_view, heldout_phantom, render_sequence
    from vistad.sim.xray_variants import twin_from_phantom

    ph = heldout_phantom()
    proj, _ = carm_view(ph, None, 1024)
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin_from_phantom(ph), projection=proj)
    dets = {name: YoloDetector(YoloDetector.Options(**kw), ctx) for name, kw in configs.items()}
    out = {name: Score() for name in configs}
    for seed in seeds:
        for tilt in ORIENTATIONS_DEG:
            frames = list(render_sequence(float(tilt), n_frames, seed=HELDOUT_SEED_BASE + seed))
            for name, det in dets.items():
                _detect_all(det, frames, out[name], MATCH_PX)
    return out


def variants(configs: dict[str, dict], phantoms: list[str], seed: int, n_frames: int) -> dict[str, dict[str, Score]]:
    from vistad.plugins.detectors.yolo import YoloDetector
    from vistad.sim.xray_variants import VARIANTS, make_sequence

    out: dict[str, dict[str, Score]] = {}
    for variant in VARIANTS:
        per = out[variant] = {name: Score() for name in configs}
        for phantom in phantoms:
            setup, it = make_sequence(variant, phantom, seed, n_frames)
            frames = list(it)
            ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=setup.twin, projection=setup.registration)
            for name, kw in configs.items():
                det = YoloDetector(YoloDetector.Options(**kw), ctx)
                _detect_all(det, frames, per[name], MATCH_MM / setup.mm_per_px)
    return out


HDR = f"{'set':<22}{'config':<10}{'vis':>6}{'recall%':>9}{'prec%':>9}{'false%':>8}{'init%':>8}{'err px':>8}{'p95 px':>8}{'cpu p50':>9}{'cpu p99':>9}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="11,12", help="held-out seeds, offsets from HELDOUT_SEED_BASE (11: the acceptance seed)")
    ap.add_argument("--frames", type=int, default=30, help="frames per tilt")
    ap.add_argument("--phantoms", default="helix,sinusoid")
    ap.add_argument("--variant-seed", type=int, default=1000)
    ap.add_argument("--variant-frames", type=int, default=40)
    ap.add_argument("--config", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--no-variants", action="store_true")
    a = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    specs = a.config or ["before:search_scale=1", "now:"]
    configs = {}
    for s in specs:
        name, _, opts = s.partition(":")
        configs[name] = _options(opts)
    print("yolo full-ROI search on every frame (no hint), band ROI; configs: "
          + "; ".join(f"{k} {v or '(defaults)'}" for k, v in configs.items()))
    print(HDR)
    seeds = [int(x) for x in a.seeds.split(",")]
    for name, sc in heldout(configs, seeds, a.frames).items():
        print(f"{'heldout ' + a.seeds:<22}{name:<10}{sc.row()}", flush=True)
    if not a.no_variants:
        tot = {name: Score() for name in configs}
        for variant, per in variants(configs, a.phantoms.split(","), a.variant_seed, a.variant_frames).items():
            for name, sc in per.items():
                print(f"{variant:<22}{name:<10}{sc.row()}", flush=True)
                t = tot[name]
                for k in ("frames", "visible", "correct", "with_top", "false", "init"):
                    setattr(t, k, getattr(t, k) + getattr(sc, k))
                t.err += sc.err
                t.cpu += sc.cpu
        for name, sc in tot.items():
            print(f"{'variants ALL':<22}{name:<10}{sc.row()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
