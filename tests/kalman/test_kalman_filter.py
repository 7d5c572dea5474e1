"""The filter itself: consistency (NEES) on its own model, prediction, late frames, output fields."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from structlog.testing import capture_logs

from vistad.errors import InputError
from vistad.options import build_options
from vistad.plugins.localizers.kalman import KalmanLocalizer
from vistad.sim.carm import default_carm_for
from vistad.sim.phantoms import get_phantom
from vistad.types import Detection

from .helpers import (
    chi2_band,
    cv_truth,
    det_at,
    drop_z,
    kalman,
    make_ctx,
    straight_twin,
    twin_from_phantom,
)

FPS = 15.0


def _nees_runs(twin, proj, runs: int, steps: int, s0: float, seed: int, noise_px: float = 0.5):
    """Monte-Carlo NEES and NIS-free check: truth from the filter's own model, detections =
    true pixel + N(0, noise^2) per axis at confidence 1; no gating, fixed R."""
    q = 25.0
    rng = np.random.default_rng(seed)
    nees = np.zeros((runs, steps))
    for m in range(runs):
        loc = kalman(twin, proj, accel_psd_mm2_s3=q, meas_std_px=noise_px, adaptive_noise=False, gate_chi2=1e9,
                     init_speed_std_mm_s=8.0, window_sigma=8.0)
        truth = cv_truth(rng, steps, 1.0 / FPS, q, s0, 8.0)
        while not (5.0 < truth[:, 0].min() and truth[:, 0].max() < twin.length_mm - 5.0):
            truth = cv_truth(rng, steps, 1.0 / FPS, q, s0, 8.0)  # stay off the ends (the state is clamped there)
        for k, (s, v) in enumerate(truth):
            t = k / FPS
            st = loc.update(k, t, [det_at(proj, twin.point_at(s), conf=1.0, noise_px=noise_px, rng=rng)])
            assert st is not None and st.detection is not None
            e = loc.estimate()
            err = np.array([s - e.s_mm, v - e.v_mm_s])
            nees[m, k] = float(err @ np.linalg.solve(e.covariance, err))
    return nees


@pytest.mark.parametrize("case", ["straight_affine", "helix_perspective"])
def test_nees_within_its_95_percent_band(case):
    if case == "straight_affine":
        twin, proj, s0 = straight_twin(400.0), drop_z(), 200.0
    else:  # a 3-D helix under the C-arm's cone beam: curved, foreshortened, nonlinear
        ph = get_phantom("helix")
        twin, proj, s0 = twin_from_phantom(ph), default_carm_for(ph, (1024, 1024)), 120.0
    runs, steps = 60, 40
    nees = _nees_runs(twin, proj, runs, steps, s0, seed=1 if case == "straight_affine" else 2)
    mean_k = nees.mean(axis=0)                    # average over runs at each step: chi2(2 runs)/runs
    lo, hi = (x / runs for x in chi2_band(2 * runs))
    inside = np.mean((mean_k >= lo) & (mean_k <= hi))
    assert inside >= 0.85, (inside, mean_k.round(2))
    lo_all, hi_all = (x / (runs * steps) for x in chi2_band(2 * runs * steps, 0.99))
    # the grand mean is tighter still (samples are correlated in time, so allow the 99 % band x 1.5)
    assert lo_all / 1.5 <= nees.mean() <= hi_all * 1.5, nees.mean()


def test_an_inconsistent_filter_fails_the_nees_check():
    """The check above can fail: a filter that claims 4x less detection noise than the data has."""
    twin, proj = straight_twin(400.0), drop_z()
    rng = np.random.default_rng(5)
    runs, steps, q = 40, 40, 25.0
    nees = np.zeros((runs, steps))
    for m in range(runs):
        loc = kalman(twin, proj, meas_std_px=0.5, adaptive_noise=False, gate_chi2=1e9, window_sigma=50.0)
        truth = cv_truth(rng, steps, 1.0 / FPS, q, 200.0, 8.0)
        for k, (s, v) in enumerate(truth):
            loc.update(k, k / FPS, [det_at(proj, twin.point_at(s), conf=1.0, noise_px=2.0, rng=rng)])
            e = loc.estimate()
            err = np.array([s - e.s_mm, v - e.v_mm_s])
            nees[m, k] = float(err @ np.linalg.solve(e.covariance, err))
    _, hi = (x / runs for x in chi2_band(2 * runs))
    assert np.mean(nees.mean(axis=0) > hi) > 0.8


def test_prediction_and_covariance_growth_without_detections():
    twin, proj = straight_twin(), drop_z()
    loc = kalman(twin, proj, adaptive_noise=False)
    for k in range(30):  # 8 mm/s from s = 50
        t = k / FPS
        loc.update(k, t, [det_at(proj, twin.point_at(50.0 + 8.0 * t))])
    e = loc.estimate()
    assert e.v_mm_s == pytest.approx(8.0, abs=0.3)
    s1, sd1 = loc.predict(e.t + 0.5)
    s2, sd2 = loc.predict(e.t + 1.0)
    assert s1 == pytest.approx(e.s_mm + 0.5 * e.v_mm_s, abs=1e-9)
    assert s2 == pytest.approx(e.s_mm + 1.0 * e.v_mm_s, abs=1e-9)
    q = loc.options.accel_psd_mm2_s3
    # sigma_s^2 grows as P_ss + 2 dt P_sv + dt^2 P_vv + q dt^3 / 3
    want = e.p_ss + 2 * 1.0 * e.p_sv + e.p_vv + q / 3.0
    assert sd2 == pytest.approx(math.sqrt(want), rel=1e-9)
    assert e.s_std_mm < sd1 < sd2
    # frames without detections: the state is the prediction, flagged once sigma_s > max_std_mm
    states = [loc.update(30 + k, e.t + k / FPS, []) for k in range(1, 16)]
    assert all(st.detection is None and st.confidence == 0.0 for st in states)
    assert [st.s_mm for st in states] == pytest.approx([e.s_mm + e.v_mm_s * k / FPS for k in range(1, 16)], abs=1e-9)
    stds = [st.s_std_mm for st in states]
    assert all(b > a for a, b in itertools.pairwise(stds))
    assert states[-1].stale_age_s == pytest.approx(1.0)
    flagged = [st.uncertain for st in states]
    assert flagged[0] is False and flagged[-1] is True
    assert all(u == (sd > loc.options.max_std_mm) for u, sd in zip(flagged, stds))


def test_state_fields():
    ph = get_phantom("sinusoid")
    twin, proj = twin_from_phantom(ph), default_carm_for(ph, (1024, 1024))
    loc = kalman(twin, proj, prediction_horizon_s=0.4)
    assert loc.update(0, 0.0, []) is None and loc.hint(0.0) is None
    with pytest.raises(RuntimeError):
        loc.predict(1.0)
    st = None
    for k in range(45):
        t = k / FPS
        st = loc.update(k, t, [det_at(proj, twin.point_at(20.0 + 6.0 * t))])
    s_true = 20.0 + 6.0 * 44 / FPS
    assert st.s_mm == pytest.approx(s_true, abs=0.1)
    assert st.milestone == twin.milestone_of_s(st.s_mm)
    assert st.tangent == pytest.approx(tuple(twin.tangents[st.milestone]))
    assert st.position_mm == pytest.approx(tuple(twin.point_at(st.s_mm)), abs=1e-3)
    assert 0.0 < st.s_std_mm < 0.3
    assert st.speed_mm_s == pytest.approx(6.0, abs=0.3)
    assert st.speed_1s_mm_s == pytest.approx(6.0, abs=0.3)
    assert st.t_predicted == pytest.approx(st.t + 0.4)
    assert st.s_predicted_mm == pytest.approx(st.s_mm + 0.4 * st.speed_mm_s, abs=1e-6)
    assert st.confidence == pytest.approx(0.9) and st.stale_age_s == 0.0 and not st.uncertain
    assert isinstance(st.s_mm, float) and all(isinstance(x, float) for x in st.position_mm)
    json = st.to_json()
    assert json["s_std_mm"] is not None and json["uncertain"] is False
    # the hint: at the predicted pixel, radius from the predicted sigma, >= the minimum
    h = loc.hint(st.t + 1 / FPS)
    s_next, _ = loc.predict(st.t + 1 / FPS)
    assert (h.u_px, h.v_px) == pytest.approx(tuple(proj.project(twin.point_at(s_next))), abs=0.05)
    assert h.fresh and h.radius_px >= loc.options.hint_min_radius_mm / proj.mm_per_px(twin.point_at(s_next)) - 1e-9
    far = loc.hint(st.t + 3.0)
    assert not far.fresh and far.radius_px > 3 * h.radius_px


def test_state_stays_on_the_vessel():
    twin, proj = straight_twin(100.0), drop_z()
    loc = kalman(twin, proj)
    st = None
    for k in range(40):  # runs into the outlet at 10 mm/s, detections pinned at the end
        t = k / FPS
        st = loc.update(k, t, [det_at(proj, twin.point_at(min(100.0, 90.0 + 10.0 * t)))])
        assert 0.0 <= st.s_mm <= 100.0
    assert st.s_mm == pytest.approx(100.0, abs=0.2)
    assert loc.predict(st.t + 5.0)[0] <= 100.0
    assert st.s_predicted_mm <= 100.0


def test_late_frame_applied_at_its_acquisition_time():
    twin, proj = straight_twin(), drop_z()
    rng = np.random.default_rng(4)
    t_s = [k / FPS for k in range(40)]
    dets = [det_at(proj, twin.point_at(60.0 + 7.0 * t), noise_px=0.4, rng=rng) for t in t_s]
    in_order = kalman(twin, proj, adaptive_noise=False)
    for k, (t, d) in enumerate(zip(t_s, dets)):
        in_order.update(k, t, [d])
    late = kalman(twin, proj, adaptive_noise=False)
    order = list(range(40))
    order[20], order[21], order[22] = 21, 22, 20   # frame 20 arrives after 21 and 22 (~130 ms late)
    order[30], order[31] = 31, 30
    for k in order:
        st = late.update(k, t_s[k], [dets[k]])
        assert st.t == pytest.approx(max(t_s[j] for j in order[: order.index(k) + 1]))
    a, b = in_order.estimate(), late.estimate()
    assert b.t == a.t
    assert (b.s_mm, b.v_mm_s, b.p_ss, b.p_sv, b.p_vv) == pytest.approx((a.s_mm, a.v_mm_s, a.p_ss, a.p_sv, a.p_vv), rel=1e-9, abs=1e-12)
    assert late.stats["late_applied"] == 2
    # beyond the history a frame cannot be placed any more: dropped, counted
    late.update(99, t_s[39] - 2.0, [dets[5]])
    assert late.stats["too_late"] == 1
    assert late.estimate() == b


def test_one_milestone_change_per_midpoint_crossing():
    twin, proj = straight_twin(100.0, spacing_mm=2.0), drop_z()
    loc = kalman(twin, proj)
    rng = np.random.default_rng(5)
    s_true = np.linspace(5.2, 14.8, 300)  # midpoints at 7, 9, 11, 13; +-0.2 mm jitter
    with capture_logs() as logs:
        for k, s in enumerate(s_true):
            loc.update(k, k / FPS, [det_at(proj, twin.point_at(s + rng.uniform(-0.2, 0.2)))])
    changes = [e["milestone"] for e in logs if e["event"] == "milestone_changed"]
    assert changes == [4, 5, 6, 7]
    assert loc.stats["milestone_changes"] == 4


def test_bad_input_never_moves_the_state():
    twin, proj = straight_twin(), drop_z()
    loc = kalman(twin, proj)
    for k in range(10):
        loc.update(k, k / FPS, [det_at(proj, twin.point_at(30.0))])
    before = loc.estimate()
    st = loc.update(10, 10 / FPS, [Detection(float("nan"), 5.0, 0.9), Detection(200.0, float("inf"), 0.9), Detection(170.0, 256.0, float("nan"))])
    assert st.detection is None and math.isfinite(st.s_mm)
    assert loc.estimate() == before
    st = loc.update(11, float("nan"), [det_at(proj, twin.point_at(30.0))])
    assert st is not None and math.isfinite(st.s_mm) and loc.estimate() == before


def test_needs_twin_and_registration_and_options_validate():
    with pytest.raises(InputError, match="twin and a registration"):
        KalmanLocalizer(KalmanLocalizer.Options(), make_ctx(None, None))  # type: ignore[arg-type]
    opts = build_options(KalmanLocalizer.Options, {"max_std_mm": 2.0, "adaptive_noise": False}, where="localizer.kalman", file="x.toml")
    assert opts.max_std_mm == 2.0 and opts.adaptive_noise is False
