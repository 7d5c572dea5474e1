"""Render-time benchmark of the simulated C-arm (goal: <= 10 ms per 1024 x 1024 frame, one core).

    python bench/render.py [--frames 300] [--phantom helix] [--size 1024]

Prints p50/p99/max per configuration. Single-threaded OpenCV so the number is per core.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from vistad.sim.carm import CArmRenderer, RenderOptions, default_carm_for, default_fiducials_mm
from vistad.sim.phantoms import get_phantom


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--phantom", default="helix")
    ap.add_argument("--size", type=int, default=1024)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    ph = get_phantom(a.phantom)
    P = default_carm_for(ph, (a.size, a.size))
    fid = tuple(map(tuple, default_fiducials_mm(ph)))
    configs = {
        "plain": RenderOptions(),
        "fiducials+distractors": RenderOptions(fiducials_mm=fid, wire=True, blob_distractor=True),
        "all (+flicker, slow gradient)": RenderOptions(fiducials_mm=fid, wire=True, blob_distractor=True, flicker=0.03, slow_gradient=0.1),
        "noise off": RenderOptions(noise=False),
    }
    print(f"phantom {a.phantom}, {a.size}x{a.size}, {a.frames} frames, cv2 threads 1")
    print(f"{'config':32s} {'init ms':>8s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    for name, opt in configs.items():
        t0 = time.perf_counter()
        r = CArmRenderer(P, ph, opt)
        init = (time.perf_counter() - t0) * 1e3
        rng = np.random.default_rng(0)
        s = np.linspace(0, ph.length_mm, a.frames)
        r.render(float(s[0]), 0.0, rng)  # warm-up (thread-local buffer)
        times = []
        for k in range(a.frames):
            t0 = time.perf_counter()
            r.render(float(s[k]), k / 15.0, rng)
            times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        print(f"{name:32s} {init:8.1f} {np.percentile(ms, 50):8.2f} {np.percentile(ms, 99):8.2f} {ms.max():8.2f}")


if __name__ == "__main__":
    main()
