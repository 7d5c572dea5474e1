"""The robot-controller emulator's fast paths give what the plain computations give: the flange
quaternion (scipy's from_matrix) and the connection quality (a recount of the whole window)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.io.fri.messages import ConnectionQuality
from vistad.sim.robot import EmulatorConfig, RobotEmulator, _quat_wxyz


def test_flange_quaternion_matches_scipy_including_half_turns():
    mats = list(Rotation.random(3000, random_state=4).as_matrix())
    mats += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    mats += [Rotation.from_rotvec(math.pi * np.array(a) / np.linalg.norm(a)).as_matrix() for a in ([1, 1, 0], [0, 1, -1], [1, 2, 3])]
    for R in mats:
        q = np.array(_quat_wxyz(*R.ravel().tolist()))
        ref = Rotation.from_matrix(R).as_quat(canonical=True, scalar_first=True)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-14 and q[0] >= 0.0
        # canonical sign: equal to scipy's (w = 0: the first non-zero component positive)
        assert np.abs(q - ref).max() < 1e-14, (R, q, ref)


class _Clock:
    """Never read by the window code; the emulator only needs one to exist."""

    def now(self) -> float:
        return 0.0


def _recount(emu: RobotEmulator) -> ConnectionQuality:
    """The quality from a recount of the whole window (what the emulator did every tick before)."""
    cfg, w, P = emu.config, emu._window, emu.period_s
    misses = sum(1 for ok, _ in w if not ok)
    lats = [lat for ok, lat in w if ok]
    mean_lat = (sum(lats) / len(lats)) if lats else math.inf
    frac = misses / len(w)
    if misses == 0 and mean_lat <= cfg.excellent_latency_frac * P:
        return ConnectionQuality.EXCELLENT
    if frac <= cfg.good_miss_frac and mean_lat <= cfg.good_latency_frac * P:
        return ConnectionQuality.GOOD
    if frac <= cfg.fair_miss_frac:
        return ConnectionQuality.FAIR
    return ConnectionQuality.POOR


@pytest.mark.parametrize("seed", range(4))
def test_quality_window_tallies_give_the_recount_verdict(seed):
    rng = np.random.default_rng(seed)
    emu = RobotEmulator(EmulatorConfig(period_ms=10, quality_window=50, good_miss_frac=0.05, fair_miss_frac=0.15), _Clock())
    P = emu.period_s
    # latencies around the thresholds (0.25 P and 0.5 P, exactly on them too), bursts of misses
    lat_choices = [0.0, 0.25 * P, 0.5 * P, 0.2 * P, 0.3 * P, 0.49 * P, 0.51 * P, 1e-6]
    seen = set()
    for i in range(4000):
        burst = (i // 300) % 3 == 1
        if rng.random() < (0.12 if burst else 0.01):
            emu._push_window(False, math.nan)
        else:
            emu._push_window(True, float(rng.choice(lat_choices)) if rng.random() < 0.7 else float(rng.uniform(0, P)))
        emu._update_quality()
        if len(emu._window) >= 50:
            assert emu.quality == _recount(emu), i
            seen.add(emu.quality)
        assert emu._w_misses == sum(1 for ok, _ in emu._window if not ok)
        assert emu._w_ok == sum(1 for ok, _ in emu._window if ok)
    assert len(seen) >= 3   # the run visited several verdicts


def test_joint_integration_in_floats_matches_the_array_arithmetic():
    """The tick's lag and measurement noise on tuples of floats (noise drawn 64 ticks at a time)
    give exactly the numbers of the array code they replaced: ``q += alpha * (sp - q)`` and
    ``q_meas = q + rng.normal(0, s, 7)`` with one generator call per tick."""
    cfg = EmulatorConfig(seed=7, noise_std_rad=3e-5, lag_tau_s=0.02)
    emu = RobotEmulator(cfg, _Clock())
    rng = np.random.default_rng(cfg.seed)
    q = np.radians(np.asarray(cfg.q0_deg, dtype=float))
    sp = q.copy()
    for k in range(300):   # > 64 ticks: across several blocks of draws
        if k % 40 == 0:
            sp = sp + np.radians(np.linspace(-0.3, 0.4, 7)) * (1 + k / 100)
            emu._setpoint = tuple(sp.tolist())
        emu._integrate(emu.period_s)
        q += (1.0 - math.exp(-emu.period_s / cfg.lag_tau_s)) * (sp - q)
        meas = q + rng.normal(0.0, cfg.noise_std_rad, 7)
        assert emu._q_true == tuple(q.tolist()) and emu._q_meas == tuple(meas.tolist()), k
    assert isinstance(emu.measured_joints, np.ndarray) and emu.measured_joints.shape == (7,)
