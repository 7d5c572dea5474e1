"""Cost of the simulated world per fluoroscopy frame, and the helical-phantom prediction.

    .venv/bin/python bench/world_step.py              # cost table (goal: well under 1 ms/frame)
    .venv/bin/python bench/world_step.py --predict    # + the helical phantom under a VISTA-like loop

Cost: ``World.advance_to`` over one 66 ms frame interval (15 pps) with the robot driven at 5 Hz,
in three cases: the magnet still (no input between frames), the arm publishing a moving magnet
pose every 4 ms FRI cycle (each input integrates up to its own time; its cost is counted in a
separate column), and the magnet re-placed on the robot once per frame. Times are the calling
thread's CPU time (``time.thread_time``): on a shared box, wall time mostly measures neighbours.

Prediction (docs/sim-calibration.md): the helical phantom, 243 mm forward and back at 5 Hz,
with milestones 7.77 mm apart (the paper's 95 % rule), the field axis held on each milestone's
tangent, the magnet 90 mm beside its milestone (jumping there at once: no arm dynamics), the
milestone advanced at the midpoint, and a stall margin of 25 mm after 1.5 s with < 0.5 mm of
progress. Ground truth s is used in place of imaging. Not a closed-loop run of vistad.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import structlog

from vistad.sim.world import World, WorldOptions
from vistad.twin.magnet import spin_axis_for

FRAME_S = 1.0 / 15.0
UP = np.array([0.0, 0.0, 1.0])


def radial_pose(p: np.ndarray, t: np.ndarray, lead_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    n = UP - (UP @ t) * t
    n /= np.linalg.norm(n)
    m = p + lead_mm * t + 90.0 * n
    return m, spin_axis_for(p - m, t)


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def bench_cost(frames: int) -> list[tuple[str, list[float], list[float]]]:
    rows = []
    for case in ("magnet still", "arm moving, FRI 4 ms", "magnet follows per frame"):
        w = World(WorldOptions(phantom="helix", start_s_mm=10.0))
        st = w.robot_state(0.0)
        m, spin = radial_pose(np.array(st.position_mm), np.array(st.tangent))
        w.set_magnet(0.0, m, spin)
        w.set_rotor(0.0, 5.0, 1, True)
        per_frame: list[float] = []
        per_input: list[float] = []
        for k in range(1, frames + 1):
            t_frame = k * FRAME_S
            if case == "arm moving, FRI 4 ms":
                t_in = (k - 1) * FRAME_S
                while t_in + 0.004 < t_frame:
                    t_in += 0.004
                    drift = np.array([8.0 * t_in, 0.0, 0.0])  # 8 mm/s, so the pose changes each cycle
                    c0 = time.thread_time()
                    w.set_magnet(t_in, m + drift, spin)
                    per_input.append(time.thread_time() - c0)
            c0 = time.thread_time()
            w.advance_to(t_frame)
            per_frame.append(time.thread_time() - c0)
            if case == "magnet follows per frame":
                st = w.robot_state(t_frame)
                m2, spin2 = radial_pose(np.array(st.position_mm), np.array(st.tangent))
                w.set_magnet(t_frame, m2, spin2)
            if w.robot_state(t_frame).s_mm >= w.length_mm - 1.0:
                w.set_rotor(t_frame, 5.0, -1, True)
            elif w.robot_state(t_frame).s_mm <= 1.0:
                w.set_rotor(t_frame, 5.0, 1, True)
        rows.append((case, per_frame, per_input))
    return rows


def predict_helix(seed: int, stalls: bool, noise: bool) -> dict[str, float]:
    o = WorldOptions(
        phantom="helix", seed=seed, start_s_mm=0.0,
        stall_rate_per_min=WorldOptions.stall_rate_per_min if stalls else 0.0,
        noise_mm_s=WorldOptions.noise_mm_s if noise else 0.0,
    )
    w = World(o)
    ph = w.phantom
    L = w.length_mm
    spacing = 7.77
    n_ms = math.ceil(L / spacing) + 1
    s_ms = np.linspace(0.0, L, n_ms)
    pts = ph.point_at(s_ms)
    tans = np.vstack([pts[1] - pts[0], np.diff(pts, axis=0)])
    tans /= np.linalg.norm(tans, axis=1, keepdims=True)

    dt = 0.05
    t = 0.0
    sense = 1
    i = 0
    lead = 0.0
    last_progress_t, last_progress_s = 0.0, 0.0
    margins = 0

    def place(i: int, lead: float) -> None:
        m, spin = radial_pose(pts[i], tans[i], lead_mm=lead * sense)
        w.set_magnet(t, m, spin)

    place(i, 0.0)
    w.set_rotor(0.0, 5.0, 1, True)
    while t < 400.0:
        t += dt
        s = w.advance_to(t)
        # milestone by midpoint hysteresis
        j = i
        while sense > 0 and j + 1 < n_ms and s > 0.5 * (s_ms[j] + s_ms[j + 1]):
            j += 1
        while sense < 0 and j - 1 >= 0 and s < 0.5 * (s_ms[j] + s_ms[j - 1]):
            j -= 1
        changed = j != i
        i = j
        if abs(s - last_progress_s) >= 0.5:
            last_progress_t, last_progress_s = t, s
            if lead and changed:
                lead = 0.0
        elif t - last_progress_t > 1.5 and not lead:
            lead = 25.0
            margins += 1
            changed = True
        if changed:
            place(i, lead)
        if sense > 0 and s >= L - 0.5:
            sense = -1
            w.set_rotor(t, 5.0, -1, True)
            last_progress_t = t
        elif sense < 0 and s <= 0.5:
            break
    return {"time_s": t, "margins": margins, "stalls": w.bot.stalls, "stalled_s": w.bot.stalled_time_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--predict", action="store_true", help="also run the helical-phantom prediction")
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(30))

    print(f"World.advance_to per 66 ms frame, {args.frames} frames, helix phantom, 5 Hz drive")
    print("(thread CPU microseconds: the build box is shared, so wall time mostly measures the neighbours)")
    print(f"{'case':28s} {'mean':>8s} {'p50':>8s} {'p99':>8s} {'max':>8s} | {'input mean':>10s} {'input p99':>9s}")
    for case, pf, pi in bench_cost(args.frames):
        us = [x * 1e6 for x in pf]
        ui = [x * 1e6 for x in pi]
        inp = f"{statistics.fmean(ui):10.1f} {percentile(ui, 0.99):9.1f}" if ui else f"{'-':>10s} {'-':>9s}"
        print(
            f"{case:28s} {statistics.fmean(us):8.1f} {percentile(us, 0.5):8.1f} {percentile(us, 0.99):8.1f} "
            f"{max(us):8.1f} | {inp}"
        )
    if args.predict:
        print("\nHelical phantom, 243 mm forward and back, 5 Hz, VISTA-like held axes (7.77 mm milestones)")
        print(f"{'variant':30s} {'time_s':>8s} {'margins':>8s} {'stalls':>7s} {'stalled_s':>9s}")
        ideal = 2 * 243.0 / 8.195
        print(f"{'axis always on tangent (calc)':30s} {ideal:8.1f} {'-':>8s} {'-':>7s} {'-':>9s}")

        def row(name: str, r: dict[str, float]) -> None:
            print(f"{name:30s} {r['time_s']:8.1f} {r['margins']:8d} {r['stalls']:7d} {r['stalled_s']:9.1f}")

        row("held axes, no noise/stalls", predict_helix(0, stalls=False, noise=False))
        runs = [predict_helix(seed, stalls=True, noise=True) for seed in range(5)]
        for seed, r in enumerate(runs):
            row(f"defaults, seed {seed}", r)
        print(f"{'defaults, mean of 5':30s} {statistics.fmean(r['time_s'] for r in runs):8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
