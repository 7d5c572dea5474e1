"""The speed helper shared by the localizers."""

from __future__ import annotations

import pytest

from vistad.plugins.localizers.speed import Speeds, SpeedTracker


def test_constant_speed():
    tr = SpeedTracker()
    for k in range(300):
        tr.add(k / 15.0, 3.0 + 2.5 * k / 15.0)
    sp = tr.speeds()
    assert sp.instant_mm_s == pytest.approx(2.5)
    assert sp.avg_1s_mm_s == pytest.approx(2.5)
    assert sp.avg_10s_mm_s == pytest.approx(2.5)


def test_windows_and_short_history():
    tr = SpeedTracker(instant_window_s=0.2)
    assert tr.speeds() == Speeds()
    tr.add(0.0, 0.0)
    assert tr.speeds() == Speeds()
    tr.add(0.5, 1.0)  # 2 mm/s over the half second that exists
    assert tr.speeds() == Speeds(2.0, 2.0, 2.0)
    # 10 s forward at 1 mm/s then 1 s back at -3 mm/s
    tr.reset()
    t = 0.0
    while t < 10.0 - 1e-9:
        t = round(t + 0.1, 10)
        tr.add(t, t)
    for k in range(1, 11):
        tr.add(10.0 + k * 0.1, 10.0 - 3.0 * k * 0.1)
    sp = tr.speeds()
    assert sp.instant_mm_s == pytest.approx(-3.0)
    assert sp.avg_1s_mm_s == pytest.approx(-3.0)
    # s(11) = 7, s(1) = 1 -> 0.6 mm/s
    assert sp.avg_10s_mm_s == pytest.approx(0.6)


def test_ignores_bad_and_out_of_order_samples_and_stays_bounded():
    tr = SpeedTracker(horizon_s=2.0)
    tr.add(1.0, 0.0)
    tr.add(1.0, 5.0)
    tr.add(0.5, 5.0)
    tr.add(2.0, float("nan"))
    assert len(tr) == 1
    for k in range(1000):
        tr.add(2.0 + k * 0.01, k * 0.01)
    assert len(tr) <= 2.0 / 0.01 + 2
    with pytest.raises(ValueError):
        SpeedTracker(instant_window_s=0.0)
