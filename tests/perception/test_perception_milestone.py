"""The ``milestone`` localizer: midpoint hysteresis, topology limits, crossings, staleness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from structlog.testing import capture_logs

from vistad.errors import InputError
from vistad.plugins.localizers.milestone import (
    MilestoneLocalizer,
    milestone_with_hysteresis,
)
from vistad.sim.phantoms import get_phantom
from vistad.types import Detection

from .twins import drop_z_projection, loop_twin, make_ctx, straight_twin

FPS = 15.0


def localizer(twin, proj=None, **opts) -> MilestoneLocalizer:
    return MilestoneLocalizer(MilestoneLocalizer.Options(**opts), make_ctx(twin, proj or drop_z_projection()))


def det_at(proj, point_mm, conf=0.9, noise_px=0.0, rng=None) -> Detection:
    u, v = proj.project(np.asarray(point_mm, float))
    if noise_px:
        u, v = u + rng.normal(0, noise_px), v + rng.normal(0, noise_px)
    return Detection(float(u), float(v), conf)


def test_hysteresis_rule():
    ms = np.arange(0.0, 20.0, 2.0)  # midpoints at 1, 3, 5, ...
    assert milestone_with_hysteresis(ms, None, 2.9, 0.25) == 1
    assert milestone_with_hysteresis(ms, None, 3.1, 0.25) == 2
    assert milestone_with_hysteresis(ms, 1, 3.2, 0.25) == 1   # inside the band: hold
    assert milestone_with_hysteresis(ms, 1, 3.3, 0.25) == 2
    assert milestone_with_hysteresis(ms, 2, 2.8, 0.25) == 2
    assert milestone_with_hysteresis(ms, 2, 2.7, 0.25) == 1
    assert milestone_with_hysteresis(ms, 1, 9.4, 0.25) == 5   # big moves in one call
    assert milestone_with_hysteresis(ms, 8, 0.0, 0.25) == 0
    assert milestone_with_hysteresis(ms, 9, 40.0, 0.25) == 9


@pytest.mark.parametrize("hysteresis_mm, expect_exact", [(0.25, True), (0.0, False)])
def test_exactly_one_change_per_midpoint_crossing(hysteresis_mm, expect_exact):
    twin, proj = straight_twin(), drop_z_projection()
    loc = localizer(twin, proj, hysteresis_mm=hysteresis_mm)
    rng = np.random.default_rng(5)
    # creep from s = 5.2 to 14.8 (midpoints at 7, 9, 11, 13) with +-0.2 mm jitter along the vessel
    s_true = np.linspace(5.2, 14.8, 400)
    with capture_logs() as logs:
        for k, s in enumerate(s_true):
            s_meas = s + rng.uniform(-0.2, 0.2)
            st = loc.update(k, k / FPS, [det_at(proj, twin.point_at(s_meas))])
            assert st is not None
    changes = [e for e in logs if e["event"] == "milestone_changed"]
    if expect_exact:
        assert len(changes) == 4
        assert [e["milestone"] for e in changes] == [4, 5, 6, 7]
        assert loc.stats["milestone_changes"] == 4
    else:
        assert len(changes) > 4  # without the band, jitter at a midpoint chatters


def test_far_jump_rejected_then_accepted_after_long_gap():
    twin, proj = straight_twin(), drop_z_projection()
    loc = localizer(twin, proj, max_speed_mm_s=20.0)
    st = loc.update(0, 0.0, [det_at(proj, twin.point_at(20.0))])
    assert st.milestone == 10
    # 10 mm in 0.1 s is 100 mm/s: outside the reachable part of the vessel
    st = loc.update(1, 0.1, [det_at(proj, twin.point_at(30.0))])
    assert st.milestone == 10 and st.s_mm == pytest.approx(20.0, abs=0.05)
    assert st.detection is None and st.confidence == 0.0 and st.stale_age_s == pytest.approx(0.1)
    assert loc.stats["rejected"] == 1
    # after a 1 s gap the reach (20 mm/s) covers it
    st = loc.update(2, 1.0, [det_at(proj, twin.point_at(30.0))])
    assert st.milestone == 15 and st.s_mm == pytest.approx(30.0, abs=0.05)


def test_index_moves_at_most_k_per_frame():
    twin, proj = straight_twin(), drop_z_projection()
    vmax, spacing = 20.0, 2.0
    loc = localizer(twin, proj, max_speed_mm_s=vmax)
    rng = np.random.default_rng(2)
    prev, t_prev = None, 0.0
    s_true = 0.0
    # a robot moving at 45 mm/s (faster than believable) for 1.4 s, then stopping; 5 % dropped frames
    for k in range(60):
        t = k / FPS
        s_true = 2.0 + 45.0 * min(t, 1.4)
        if k and rng.random() < 0.05:
            continue
        st = loc.update(k, t, [det_at(proj, twin.point_at(s_true))])
        if st.detection is not None:
            if prev is not None:
                kmax = math.floor(vmax * (t - t_prev) / spacing) + 1
                assert abs(st.milestone - prev) <= kmax
            # s and the index stay consistent even when the index is clamped
            assert abs(st.milestone - twin.milestone_of_s(st.s_mm)) <= 1
            prev, t_prev = st.milestone, t
        if k == 21:
            assert st.s_mm < s_true - 10.0  # lagging: the limit really bit
    assert loc.stats["clamped"] + loc.stats["rejected"] > 0
    # once the robot stops the state catches up
    assert st.s_mm == pytest.approx(s_true, abs=0.05)
    assert st.milestone == twin.milestone_of_s(s_true)


def _loop_run(loc, twin, proj, s_path, rng, noise_px=0.3):
    states = []
    for k, s in enumerate(s_path):
        states.append(loc.update(k, k / FPS, [det_at(proj, twin.point_at(s), noise_px=noise_px, rng=rng)]))
    return states


def test_crossing_projection_tracked_without_jumping_passes():
    twin, proj = loop_twin(), drop_z_projection()
    phantom = get_phantom("loop")
    # sanity: the two passes do cross in the image (s ~ 34.5 and ~ 89.4 mm project within 1 px)
    a, b = proj.project(twin.point_at(34.47)), proj.project(twin.point_at(89.45))
    assert np.hypot(*(a - b)) < 1.0
    assert phantom.length_mm == pytest.approx(twin.length_mm, abs=0.05)

    step = 8.0 / FPS
    fwd = np.arange(2.0, 118.0, step)
    s_path = np.concatenate([fwd, np.full(20, fwd[-1]), fwd[::-1]])  # forward, stop, back
    loc = localizer(twin, proj)
    rng = np.random.default_rng(11)
    states = _loop_run(loc, twin, proj, s_path, rng)
    truth, ok = None, 0
    for st, s in zip(states, s_path):
        truth = milestone_with_hysteresis(twin.milestone_s_mm, truth, s, loc.options.hysteresis_mm)
        assert abs(st.s_mm - s) < 0.6, (s, st.s_mm)
        assert abs(st.milestone - truth) <= 1
        ok += st.milestone == truth
    assert ok / len(states) >= 0.95
    assert loc.stats["rejected"] == 0

    # the same detections with an unconstrained nearest-point search do jump passes
    naive_jumps = 0
    for s in s_path:
        u, v = proj.project(twin.point_at(s)) + rng.normal(0, 0.3, 2)
        d = np.hypot(loc.centerline_px[:, 0] - u, loc.centerline_px[:, 1] - v)
        naive_jumps += abs(loc._s[int(np.argmin(d))] - s) > 10.0
    assert naive_jumps > 0


def test_far_distractor_is_ignored():
    twin, proj = loop_twin(), drop_z_projection()
    loc = localizer(twin, proj)
    distractor = det_at(proj, twin.point_at(100.0) + np.array([0.3, 0.3, 0.0]), conf=0.99)  # on the vessel, far along s
    rng = np.random.default_rng(4)
    s_path = np.arange(5.0, 40.0, 0.5)
    loc.update(0, 0.0, [det_at(proj, twin.point_at(s_path[0]))])  # the robot starts it
    for k, s in enumerate(s_path[1:], start=1):
        st = loc.update(k, k / FPS, [distractor, det_at(proj, twin.point_at(s), conf=0.6, noise_px=0.3, rng=rng)])
        assert abs(st.s_mm - s) < 0.6
        assert st.detection is not None and st.detection.confidence == 0.6
    assert loc.stats["rejected"] == len(s_path) - 1


def test_no_detection_keeps_a_stale_state():
    twin, proj = straight_twin(), drop_z_projection()
    loc = localizer(twin, proj, max_speed_mm_s=20.0, hint_margin_mm=3.0, fresh_age_s=0.5)
    assert loc.hint(0.0) is None
    assert loc.update(0, 0.0, []) is None
    st0 = loc.update(1, 1.0, [det_at(proj, twin.point_at(31.0))])
    h = loc.hint(1.2)
    assert h.fresh and h.radius_px == pytest.approx((20.0 * 0.2 + 3.0) / 0.2)
    assert (h.u_px, h.v_px) == pytest.approx(tuple(proj.project(twin.point_at(31.0))), abs=1e-6)
    for k, t in enumerate(np.arange(1.1, 3.0, 1 / FPS), start=2):
        st = loc.update(k, float(t), [])
        assert st.milestone == st0.milestone and st.s_mm == st0.s_mm
        assert st.confidence == 0.0 and st.detection is None
        assert st.stale_age_s == pytest.approx(t - 1.0)
        assert st.uncertain == (t - 1.0 > 0.5)
    assert not loc.hint(2.0).fresh
    assert loc.stats["no_candidates"] >= 28


def test_state_fields_and_speeds():
    twin, proj = straight_twin(), drop_z_projection()
    loc = localizer(twin, proj)
    v1, v2 = 5.0, -4.0
    t_turn = 12.0
    for k in range(int((t_turn + 2.0) * FPS)):
        t = k / FPS
        s = 10.0 + v1 * min(t, t_turn) + v2 * max(0.0, t - t_turn)
        st = loc.update(k, t, [det_at(proj, twin.point_at(s))])
        if k == int(t_turn * FPS) - 1:
            assert st.speed_mm_s == pytest.approx(v1, abs=0.2)
            assert st.speed_1s_mm_s == pytest.approx(v1, abs=0.1)
            assert st.speed_10s_mm_s == pytest.approx(v1, abs=0.05)
    assert st.speed_mm_s == pytest.approx(v2, abs=0.2)
    assert st.speed_1s_mm_s == pytest.approx(v2, abs=0.1)
    # 10 s window ending at t: 8 s (approx.) forward at 5 then the last ~2 s back at -4
    t_end = st.t
    s_end, s_start = st.s_mm, 10.0 + v1 * (t_end - 10.0)
    assert st.speed_10s_mm_s == pytest.approx((s_end - s_start) / 10.0, abs=0.05)
    assert st.milestone == twin.milestone_of_s(st.s_mm)
    assert st.tangent == pytest.approx(tuple(twin.tangents[st.milestone]))
    assert st.position_mm == pytest.approx(tuple(twin.point_at(st.s_mm)))
    assert not st.ambiguous and st.stale_age_s == 0.0


def test_ambiguous_start_prefers_the_inlet_pass():
    twin, proj = loop_twin(), drop_z_projection()
    s_a = 34.47  # the inlet pass over the crossing pixel (the other is at s ~ 89.45)
    at_crossing = det_at(proj, twin.point_at(s_a))
    loc = localizer(twin, proj, start_near_inlet=True)
    with capture_logs() as logs:
        st = loc.update(0, 0.0, [at_crossing])
    assert st.ambiguous and st.s_mm == pytest.approx(s_a, abs=0.5)
    assert any(e["event"] == "localizer_ambiguous_init" for e in logs)
    assert loc.stats["ambiguous_inits"] == 1
    # moving on along the inlet pass resolves it without a jump
    for k, s in enumerate(np.arange(s_a + 0.5, s_a + 8.0, 0.5), start=1):
        st = loc.update(k, k / FPS, [det_at(proj, twin.point_at(s))])
        assert abs(st.s_mm - s) < 0.5
    assert not st.ambiguous


def test_ambiguous_start_guess_corrected_when_robot_was_on_the_other_pass():
    twin, proj = loop_twin(), drop_z_projection()
    s_a, s_b = 34.47, 89.45
    loc = localizer(twin, proj, start_near_inlet=True)
    loc.update(0, 0.0, [det_at(proj, twin.point_at(s_b))])
    assert loc.milestone == twin.milestone_of_s(s_a)
    with capture_logs() as logs:
        for k, s in enumerate(np.arange(s_b + 0.5, s_b + 10.0, 0.5), start=1):
            st = loc.update(k, k / FPS, [det_at(proj, twin.point_at(s))])
    assert any(e["event"] == "localizer_ambiguity_resolved" and e["moved"] for e in logs)
    assert abs(st.s_mm - (s_b + 9.5)) < 0.5 and not st.ambiguous


def test_ambiguous_start_waits_without_inlet_prior():
    twin, proj = loop_twin(), drop_z_projection()
    loc = localizer(twin, proj, start_near_inlet=False)
    with capture_logs() as logs:
        assert loc.update(0, 0.0, [det_at(proj, twin.point_at(34.47))]) is None
    assert any(e["event"] == "localizer_init_deferred" for e in logs)
    st = loc.update(1, 0.1, [det_at(proj, twin.point_at(95.0))])
    assert st is not None and not st.ambiguous and st.s_mm == pytest.approx(95.0, abs=0.3)


def test_initialization_needs_confidence_and_proximity():
    twin, proj = straight_twin(), drop_z_projection()
    loc = localizer(twin, proj, init_min_confidence=0.5, max_offset_mm=2.0)
    assert loc.update(0, 0.0, [det_at(proj, twin.point_at(20.0), conf=0.4)]) is None
    assert loc.update(1, 0.1, [det_at(proj, twin.point_at(20.0) + np.array([0, 3.0, 0]), conf=0.9)]) is None  # 3 mm off the vessel
    assert loc.update(2, 0.2, [Detection(float("nan"), 1.0, 0.9)]) is None
    st = loc.update(3, 0.3, [det_at(proj, twin.point_at(20.0) + np.array([0, 1.0, 0]), conf=0.9)])
    assert st.milestone == 10
    loc.reset()
    assert loc.milestone is None and loc.hint(1.0) is None
    assert loc.update(4, 0.4, [det_at(proj, twin.point_at(40.0))]).milestone == 20


def test_needs_twin_and_registration():
    with pytest.raises(InputError, match="twin"):
        MilestoneLocalizer(MilestoneLocalizer.Options(), make_ctx())
