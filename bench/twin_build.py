"""Twin build benchmark: golden phantoms -> STL -> build_twin, with accuracy and time.

    .venv/bin/python bench/twin_build.py [NAME ...]

Prints one row per phantom: analytic vs twin length, centerline error (mean / max distance of the
resampled points to the analytic curve, and the two ends), spacing by the 95 % rule, milestone
count vs floor(L/Δ)+1, and the build time (file read to finished twin). Goal: the 243 mm helix
builds in <= 10 s.
"""

from __future__ import annotations

import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import structlog
from scipy.spatial import cKDTree

from vistad.sim.phantoms import Phantom, get_phantom
from vistad.twin.build import build_twin

GOAL_HELIX_S = 10.0


def _s_bend_smooth(u: np.ndarray, r: float = 6.0) -> np.ndarray:
    # the S-bend as described (last straight along +x); the shipped s_bend kinks 90 deg there
    seg = np.array([20.0, r * np.pi / 2, r * np.pi / 2, 20.0])
    e = np.cumsum(seg)
    s = np.asarray(u) * seg.sum()
    a1 = np.clip((s - e[0]) / r, 0.0, np.pi / 2)
    a2 = np.clip((s - e[1]) / r, 0.0, np.pi / 2)
    x = np.where(s <= e[0], s, np.where(s <= e[1], 20 + r * np.sin(a1), np.where(s <= e[2], 20 + 2 * r - r * np.cos(a2), 20 + 2 * r + (s - e[2]))))
    y = np.where(s <= e[0], 0.0, np.where(s <= e[1], r * (1 - np.cos(a1)), np.where(s <= e[2], r + r * np.sin(a2), 2 * r)))
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def _phantom(name: str) -> Phantom:
    return Phantom("s_bend_smooth", _s_bend_smooth) if name == "s_bend_smooth" else get_phantom(name)


def main(names: list[str]) -> int:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    print(f"{'phantom':13} {'L_true':>8} {'L_twin':>8} {'dL%':>6} {'mean':>6} {'max':>6} {'ends':>11} "
          f"{'pitch':>6} {'spacing':>7} {'N':>4} {'N_exp':>5} {'worst':>6} {'build_s':>7}")
    ok = True
    with tempfile.TemporaryDirectory() as d:
        for name in names:
            ph = _phantom(name)
            path = Path(d) / f"{name}.stl"
            ph.mesh().export(path)
            t0 = time.perf_counter()
            tw = build_twin(path)
            dt = time.perf_counter() - t0
            s = np.linspace(0.0, ph.length_mm, int(ph.length_mm / 0.005) + 1)
            err, _ = cKDTree(ph.point_at(s)).query(tw.centerline_mm)
            e0 = np.linalg.norm(tw.centerline_mm[0] - ph.point_at(0.0))
            e1 = np.linalg.norm(tw.centerline_mm[-1] - ph.point_at(ph.length_mm))
            n_exp = math.floor(tw.length_mm / tw.spacing_mm) + 1
            print(f"{name:13} {ph.length_mm:8.2f} {tw.length_mm:8.2f} {100 * (tw.length_mm / ph.length_mm - 1):+6.2f} "
                  f"{err.mean():6.3f} {err.max():6.3f} {e0:5.2f},{e1:5.2f} {tw.provenance['centerline']['pitch_mm']:6.3f} "
                  f"{tw.spacing_mm:7.2f} {tw.n_milestones:4d} {n_exp:5d} {tw.provenance['worst_mismatch_deg']:6.2f} {dt:7.2f}")
            if name == "helix" and dt > GOAL_HELIX_S:
                ok = False
    print(f"goal: helix build <= {GOAL_HELIX_S:.0f} s: {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["straight", "arc", "helix", "s_bend", "s_bend_smooth", "sinusoid", "flow", "loop"]))
