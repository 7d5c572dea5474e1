"""Per-call cost of the arm kinematics on this machine: fk, jacobian, ik_step, full ik, and the
Cartesian interpolator step. The FRI output's planner runs interpolator.step + ik_step once per
knot (plan_step_ms, 10 ms by default), off the reply path; their sum should stay well under 1 ms.

    .venv/bin/python bench/ik.py [--n 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.spatial.transform import Rotation

from vistad.io import kinematics as kin
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose

Q_HOME = np.radians([0.0, 40.0, 0.0, -80.0, 0.0, 60.0, 0.0])


def _timed(fn, args_list) -> np.ndarray:
    out = np.empty(len(args_list))
    for i, args in enumerate(args_list):
        t0 = time.perf_counter()
        fn(*args)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="calls per row")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    lo, hi = kin.JOINT_LIMITS_RAD[:, 0], kin.JOINT_LIMITS_RAD[:, 1]
    margin = math.radians(5.0)
    qs = rng.uniform(lo + margin, hi - margin, (args.n, 7))

    rows: list[tuple[str, np.ndarray, str]] = []
    rows.append(("fk", _timed(kin.fk, [(q,) for q in qs]), ""))
    rows.append(("jacobian", _timed(kin.jacobian, [(q,) for q in qs]), ""))

    # ik_step as the FRI loop uses it: an interpolated 200 mm / 45 deg move, 5 ms cycles.
    dt = 0.005
    ip = PoseInterpolator()
    T0 = Pose.from_matrix(kin.fk(Q_HOME))
    ip.reset(T0)
    far_end = Pose(T0.position_mm + [120.0, 100.0, -120.0], Rotation.from_euler("x", 45, degrees=True) * T0.rotation)
    ip.set_target(far_end)
    targets, t_interp = [], []
    for _ in range(args.n):
        if ip.at_target:  # back and forth, so every timed cycle is a moving one
            ip.set_target(T0 if ip.target.isclose(far_end) else far_end)
        t = time.perf_counter()
        targets.append(ip.step(dt).matrix)
        t_interp.append(time.perf_counter() - t)
    q = Q_HOME.copy()
    t_step, n_ok = [], 0
    for T in targets:
        t = time.perf_counter()
        q, _, _, ok = kin.ik_step(T, q, Q_HOME, dt)
        t_step.append(time.perf_counter() - t)
        n_ok += ok
    rows.append(("interpolator.step", np.array(t_interp) * 1e6, "5 ms cycles"))
    rows.append(("ik_step (tracking)", np.array(t_step) * 1e6, f"ok {n_ok}/{args.n}"))
    # ik_step when the target is 30 mm off (three full iterations every call).
    far = []
    for q0 in qs[:500]:
        T = kin.fk(q0)
        T[:3, 3] += rng.normal(size=3) * 30.0
        far.append((T, q0, None, dt))
    rows.append(("ik_step (3 iterations)", _timed(kin.ik_step, far), "target 30 mm off"))

    # Full ik from a seed perturbed by up to 0.2 rad per joint.
    calls, iters, oks = [], [], 0
    for q0 in qs[:1000]:
        calls.append((kin.fk(q0), q0 + rng.uniform(-0.2, 0.2, 7)))
    t_ik = []
    for T, seed in calls:
        t = time.perf_counter()
        r = kin.ik(T, seed)
        t_ik.append(time.perf_counter() - t)
        iters.append(r.iterations)
        oks += r.ok
    note = f"ok {oks}/{len(calls)}, iterations p50 {np.median(iters):.0f} max {max(iters)}"
    rows.append(("ik (seed +-0.2 rad)", np.array(t_ik) * 1e6, note))

    print(f"{'call':<24} {'p50 us':>9} {'p99 us':>9} {'max us':>9}  note")
    for name, us, note in rows:
        print(f"{name:<24} {np.percentile(us, 50):9.1f} {np.percentile(us, 99):9.1f} {us.max():9.1f}  {note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
