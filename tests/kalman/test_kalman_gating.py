"""Gating: outliers rejected and counted, nearest-in-Mahalanobis wins, re-initialization after a
run of rejections, and the learned detection noise."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import structlog
from structlog.testing import capture_logs

from .helpers import det_at, drop_z, kalman, straight_twin

FPS = 15.0


def _track(loc, twin, proj, s_of_t, n, rng, k0=0, noise_px=0.3):
    st = None
    for k in range(k0, k0 + n):
        t = k / FPS
        st = loc.update(k, t, [det_at(proj, twin.point_at(s_of_t(t)), conf=0.7, noise_px=noise_px, rng=rng)])
    return st


@pytest.mark.parametrize("where", ["beside", "ahead"])
def test_distractor_with_the_robot_is_rejected(where):
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(1)
    loc = kalman(twin, proj)
    s_of_t = lambda t: 50.0 + 8.0 * t
    _track(loc, twin, proj, s_of_t, 30, rng)
    errs = []
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG))  # rejections log at debug
    with capture_logs() as logs:
        for k in range(30, 36):  # a more confident distractor for 6 frames
            t = k / FPS
            s = s_of_t(t)
            off = np.array([s, 3.0, 0.0]) if where == "beside" else twin.point_at(s + 10.0)
            cands = [det_at(proj, off, conf=0.95), det_at(proj, twin.point_at(s), conf=0.6, noise_px=0.3, rng=rng)]
            st = loc.update(k, t, cands)
            assert st.detection is cands[1]
            errs.append(abs(st.s_mm - s))
    assert max(errs) < 0.3
    assert loc.stats["rejected"] == 6 and loc.stats["reinits"] == 0
    assert sum(e["event"] == "kalman_gate_rejected" for e in logs) == 6


def test_distractor_alone_is_rejected_and_the_filter_coasts():
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(2)
    loc = kalman(twin, proj)
    s_of_t = lambda t: 50.0 + 8.0 * t
    _track(loc, twin, proj, s_of_t, 30, rng)
    for k in range(30, 34):  # robot not detected; a robot-like object on the vessel 12 mm ahead
        t = k / FPS
        st = loc.update(k, t, [det_at(proj, twin.point_at(s_of_t(t) + 12.0), conf=0.95)])
        assert st.detection is None and abs(st.s_mm - s_of_t(t)) < 0.5
    st = _track(loc, twin, proj, s_of_t, 10, rng, k0=34)
    assert st.detection is not None and abs(st.s_mm - s_of_t(st.t)) < 0.3
    assert loc.stats["rejected"] == 4 and loc.stats["reinits"] == 0


def test_smallest_mahalanobis_distance_wins_not_confidence():
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(3)
    loc = kalman(twin, proj, adaptive_noise=False)
    _track(loc, twin, proj, lambda t: 40.0, 30, rng, noise_px=0.0)
    t = 30 / FPS
    s_pred, sd = loc.predict(t)
    near = det_at(proj, twin.point_at(s_pred + 0.2 * sd), conf=0.4)
    fair = det_at(proj, twin.point_at(s_pred + 1.2 * sd), conf=0.95)
    far = det_at(proj, twin.point_at(s_pred + 30 * sd), conf=1.0)
    st = loc.update(30, t, [far, fair, near])
    assert st.detection is near
    assert loc.stats["rejected"] == 1  # only the far one; 'fair' passed the gate but lost


@pytest.mark.parametrize("v_after", [0.0, -8.0])
def test_abrupt_stop_or_reversal_is_followed_not_rejected(v_after):
    """Precise detections (0.2 px at 0.2 mm/px) and an instant 8 mm/s -> 0 or -8 mm/s change: the
    constant-velocity gate alone would reject the robot for several frames."""
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(9)
    loc = kalman(twin, proj)
    s_of_t = lambda t: 50.0 + 8.0 * min(t, 2.0) + v_after * max(0.0, t - 2.0)
    errs = []
    for k in range(60):
        t = k / FPS
        st = loc.update(k, t, [det_at(proj, twin.point_at(s_of_t(t)), conf=0.8, noise_px=0.2, rng=rng)])
        errs.append(abs(st.s_mm - s_of_t(t)))
        assert st.detection is not None
    assert loc.stats["reinits"] == 0 and loc.stats["maneuvers"] >= 1
    assert max(errs) < 0.5 and np.mean(errs[40:]) < 0.1
    assert st.speed_mm_s == pytest.approx(v_after, abs=1.0)


def test_a_run_of_rejections_reinitializes_from_a_global_search():
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(4)
    loc = kalman(twin, proj, reinit_after=5)
    _track(loc, twin, proj, lambda t: 50.0, 30, rng)
    states = []
    with capture_logs() as logs:
        for k in range(30, 40):  # the robot is really at 90 mm now (e.g. moved while not imaged)
            states.append(loc.update(k, k / FPS, [det_at(proj, twin.point_at(90.0), conf=0.8, noise_px=0.3, rng=rng)]))
    assert [st.detection is None for st in states[:4]] == [True] * 4
    assert all(abs(st.s_mm - 50.0) < 0.5 for st in states[:4])
    assert states[4].detection is not None and abs(states[4].s_mm - 90.0) < 0.3
    assert all(abs(st.s_mm - 90.0) < 0.3 and st.detection is not None for st in states[5:])
    assert loc.stats["reinits"] == 1
    assert [e["event"] for e in logs].count("localizer_reinitialized") == 1


def test_off_vessel_candidates_never_reinitialize():
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(5)
    loc = kalman(twin, proj, reinit_after=3)
    _track(loc, twin, proj, lambda t: 50.0, 20, rng)
    for k in range(20, 40):  # a fiducial-like object 5 mm off the vessel, every frame
        st = loc.update(k, k / FPS, [det_at(proj, [70.0, 5.0, 0.0], conf=0.9)])
        assert st.detection is None
    assert loc.stats["reinits"] == 0 and loc.stats["rejected"] == 20
    assert loc.estimate().s_mm == pytest.approx(50.0, abs=0.3)


def test_detection_noise_is_learned_from_cross_track_residuals():
    twin, proj = straight_twin(), drop_z()
    s_of_t = lambda t: 60.0 + 6.0 * np.sin(t)
    for adaptive, want in ((True, 2.0), (False, 0.5)):
        rng = np.random.default_rng(6)
        loc = kalman(twin, proj, adaptive_noise=adaptive)
        errs, missed = [], 0
        for k in range(150):
            t = k / FPS
            cands = [det_at(proj, twin.point_at(s_of_t(t)), conf=1.0, noise_px=2.0, rng=rng)]
            if k % 10 == 5:  # an off-vessel distractor now and then must not inflate the estimate
                cands.append(det_at(proj, [s_of_t(t), 4.0, 0.0], conf=1.0))
            st = loc.update(k, t, cands)
            errs.append(abs(st.s_mm - s_of_t(t)))
            missed += k >= 30 and st.detection is not cands[0]
        assert loc.noise_px == pytest.approx(want, rel=0.3)
        if adaptive:
            # once R matches the data the gate keeps (nearly) all true detections
            assert missed <= 3
            assert np.mean(errs[30:]) < 0.25
