"""Where the vessel's projection crosses itself (the ``loop`` phantom under the C-arm), the
prediction decides which pass a detection belongs to."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.sim.carm import default_carm_for
from vistad.sim.phantoms import get_phantom
from vistad.sim.trajectory import forward_back
from vistad.types import Detection

from .helpers import det_at, kalman, twin_from_phantom

S_A, S_B = 34.25, 89.5  # the two passes through the crossing (s, mm); 12 mm apart in depth


@pytest.fixture(scope="module")
def loop():
    ph = get_phantom("loop")
    twin = twin_from_phantom(ph)
    proj = default_carm_for(ph, (1024, 1024))
    uv_a, uv_b = proj.project(twin.point_at(np.array([S_A, S_B])))
    assert np.hypot(*(uv_a - uv_b)) < 1.0  # really the same pixels
    return twin, proj


@pytest.mark.parametrize("fps, noise_px, burst", [(15.0, 0.3, None), (15.0, 0.3, (2.0, 3.0)), (3.0, 2.0, (2.0, 3.0))])
def test_tracked_through_the_crossing_without_pass_jumps(loop, fps, noise_px, burst):
    twin, proj = loop
    traj = forward_back(twin.length_mm, speed_mm_s=8.0, s_start_mm=15.0, s_end_mm=110.0, seed=1)
    loc = kalman(twin, proj)
    rng = np.random.default_rng(7)
    errs, near_crossing = [], 0
    for k in range(int(traj.duration_s * fps)):
        t = k / fps
        s = float(traj.s_at(t))
        lost = burst is not None and burst[0] <= t < burst[1]  # the burst ends ~3 mm before pass A's crossing
        st = loc.update(k, t, [] if lost else [det_at(proj, twin.point_at(s), conf=0.8, noise_px=noise_px, rng=rng)])
        if st is None:
            continue
        errs.append(abs(st.s_mm - s))
        near_crossing += min(abs(s - S_A), abs(s - S_B)) < 2.0
    assert near_crossing >= 4  # the run went through both passes of the crossing, both ways
    limit = 1.0 if fps == 15.0 else 6.0
    assert max(errs) < limit  # the other pass is 55 mm away along s
    assert loc.stats["reinits"] == 0


@pytest.mark.parametrize("s_track, want", [(20.0, S_A), (105.0, S_B)])
def test_reinitialization_at_the_crossing_prefers_the_predicted_pass(loop, s_track, want):
    twin, proj = loop
    loc = kalman(twin, proj, reinit_after=4)
    rng = np.random.default_rng(8)
    for k in range(20):
        loc.update(k, k / 15.0, [det_at(proj, twin.point_at(s_track), noise_px=0.3, rng=rng)])
    st = None
    for k in range(20, 26):  # the robot shows up at the crossing pixel, far from the prediction
        st = loc.update(k, k / 15.0, [det_at(proj, twin.point_at(want), noise_px=0.3, rng=rng)])
    assert loc.stats["reinits"] == 1
    assert st.s_mm == pytest.approx(want, abs=0.5)


def test_ambiguous_start_at_the_crossing(loop):
    twin, proj = loop
    # started exactly on the crossing: the inlet pass is taken, flagged ambiguous
    loc = kalman(twin, proj)
    st = loc.update(0, 0.0, [det_at(proj, twin.point_at(S_B))])
    assert st.ambiguous and st.s_mm == pytest.approx(S_A, abs=0.5)
    assert loc.stats["ambiguous_inits"] == 1
    # the robot was on the far pass: the first detection that fits one pass only moves it there
    for k, s in enumerate(np.linspace(S_B + 0.5, S_B + 8.0, 16), start=1):
        st = loc.update(k, k / 15.0, [det_at(proj, twin.point_at(s))])
    assert not st.ambiguous and st.s_mm == pytest.approx(S_B + 8.0, abs=0.5)
    # and a robot that really was on the inlet pass stays there
    loc = kalman(twin, proj)
    loc.update(0, 0.0, [det_at(proj, twin.point_at(S_A))])
    for k, s in enumerate(np.linspace(S_A + 0.5, S_A + 8.0, 16), start=1):
        st = loc.update(k, k / 15.0, [det_at(proj, twin.point_at(s))])
    assert not st.ambiguous and st.s_mm == pytest.approx(S_A + 8.0, abs=0.5)
    assert isinstance(st.detection, Detection)
