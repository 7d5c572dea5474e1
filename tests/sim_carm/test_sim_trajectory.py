"""Scripted trajectories and frame drops: coverage, speed, stops, determinism, loss rates."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.sim.trajectory import FrameDropper, forward_back, make_trajectory


def test_forward_back_covers_the_vessel_and_returns():
    tr = forward_back(243.0, speed_mm_s=8.0, pause_s=1.0, lead_in_s=0.5)
    assert tr.s_mm.min() == 0.0 and tr.s_mm.max() == pytest.approx(243.0)
    assert tr.s_at(0.0) == 0.0 and tr.s_at(tr.duration_s) == pytest.approx(0.0, abs=1e-9)
    assert tr.duration_s == pytest.approx(0.5 + 2 * 243.0 / 8.0 + 1.0, abs=0.05)
    t_end = 0.5 + 243.0 / 8.0
    assert tr.s_at(t_end + 0.5) == pytest.approx(243.0)                # the pause at the end
    assert tr.speed_at(5.0) == pytest.approx(8.0, rel=1e-3)
    assert tr.speed_at(t_end + 5.0) == pytest.approx(-8.0, rel=1e-3)
    assert np.all(np.diff(tr.t_s) > 0)


def test_stops_hold_the_robot_both_ways():
    tr = forward_back(100.0, speed_mm_s=10.0, stops=[(40.0, 2.0)], pause_s=0.0, lead_in_s=0.0)
    t = np.arange(0.0, tr.duration_s, 0.01)
    at_stop = np.abs(tr.s_at(t) - 40.0) < 1e-9
    assert at_stop.sum() * 0.01 == pytest.approx(4.0, abs=0.05)       # 2 s forward + 2 s back
    assert tr.duration_s == pytest.approx(20.0 + 4.0, abs=0.05)


def test_speed_noise_and_random_stops_are_deterministic_by_seed():
    a = forward_back(120.0, speed_noise=0.2, n_random_stops=2, seed=5)
    b = forward_back(120.0, speed_noise=0.2, n_random_stops=2, seed=5)
    c = forward_back(120.0, speed_noise=0.2, n_random_stops=2, seed=6)
    assert np.array_equal(a.s_mm, b.s_mm) and np.array_equal(a.t_s, b.t_s)
    assert a.duration_s != c.duration_s
    v = np.abs(np.diff(a.s_mm) / np.diff(a.t_s))
    moving = v[v > 0.1]
    assert 0.05 < np.std(moving) / np.mean(moving) < 0.4              # the speed wanders
    assert a.s_mm.max() == pytest.approx(120.0)


def test_bad_arguments():
    with pytest.raises(ValueError):
        forward_back(0.0)
    with pytest.raises(ValueError):
        forward_back(50.0, s_start_mm=30.0, s_end_mm=20.0)
    with pytest.raises(InputError, match="unknown trajectory"):
        make_trajectory("zigzag", 50.0)


def test_frame_dropper_rate_and_bursts():
    iid = FrameDropper(0.05, seed=1)
    d = np.array([iid.dropped() for _ in range(20000)])
    assert d.mean() == pytest.approx(0.05, abs=0.006)
    bursty = FrameDropper(0.05, burst=True, seed=1)
    b = np.array([bursty.dropped() for _ in range(20000)])
    # Gilbert-Elliott: stationary bad share 0.02/(0.02+0.3) = 6.25 %, mean burst 1/0.3 = 3.3 frames
    assert b.mean() == pytest.approx(0.05 + 0.95 * 0.0625, abs=0.015)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], b.astype(int), [0]]))))[::2]
    assert runs.mean() > 1.5 * np.diff(np.flatnonzero(np.diff(np.concatenate([[0], d.astype(int), [0]]))))[::2].mean()
    again = FrameDropper(0.05, burst=True, seed=1)
    assert np.array_equal(b, [again.dropped() for _ in range(20000)])
    with pytest.raises(ValueError):
        FrameDropper(1.5)
