"""Regressions from the rev17e safety review (/work/notes/rev17e.md) of the unconfirmed-latch
withdrawal (twin/projected.py LatchWitness, StaticBlobs.mark_not_robot): sequences in which a
REAL wrong turn lost its off-route flag, so that the off-route policy would command the robot
forward in the wrong vessel. Detector noise 0.5 px (0.1 mm), the level of the rest of tests/tree
(route objects: a faint clip is noisier than the robot), several seeds, both localizers.

Geometry of test_tree_localizers.py: route along +x, junction at s = 50, the branch not taken
(edge 7) at 30 deg; 0.2 mm/px, 15 frames/s, robot at 8 mm/s."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.tree.test_tree_localizer_review17c import branch_pt
from tests.tree.test_tree_localizers import along, make, route_twin
from vistad.errors import ConfigError
from vistad.options import build_options
from vistad.plugins.localizers.kalman import KalmanLocalizer
from vistad.plugins.localizers.milestone import MilestoneLocalizer
from vistad.types import Detection

FPS = 15.0
KINDS = ["milestone", "kalman"]


def _mkdet(proj, rng, sigma_px):
    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, sigma_px)), float(v + rng.normal(0, sigma_px)), conf)
    return det


def _captured_wrong_turn(loc, det, clip_x):
    """A route clip at ``clip_x`` captures the state as the robot passes it; the robot really
    turns into edge 7 and is seen once, 4 mm in (unreachable from the captured state)."""
    k = 0
    for x in along(30.0, clip_x - 0.5):
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    for x in along(clip_x - 0.5, 50.0)[1:]:
        loc.update(k, k / FPS, [det((clip_x, 0, 0), 0.95), det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det((clip_x, 0, 0), 0.95), det(branch_pt(4.0), 0.9)]); k += 1
    assert st.off_route, "precondition: flagged"
    return k


def _seed204(loc, det):
    """The tree_v seed-204 situation: the robot tracked to s = 42, then one frame with a 0.29 blob
    3.7 mm into the branch while the robot is on the route at 42.5 (a latch, first evidence
    unreachable)."""
    k = 0
    for x in along(20.0, 42.0):
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det(branch_pt(3.7), 0.29), det((42.5, 0, 0), 0.9)]); k += 1
    assert st.off_route
    return k + 0


# -- item 1: a static clip's jitter at the captured pre-latch spot (was: a cumulative min/max span) --
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("clip_x", [42.0, 46.5])
@pytest.mark.parametrize("seed", range(3))
def test_jittering_clip_at_the_captured_spot_never_withdraws_a_real_wrong_turn(kind, clip_x, seed):
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(100 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, clip_x)
    for i in range(300):   # 20 s, the robot unseen in the branch, the clip seen every frame
        st = loc.update(k, k / FPS, [det((clip_x, 0, 0), 0.95)]); k += 1
        assert st.off_route, f"real wrong turn un-flagged at frame {i} (s = {st.s_mm:.2f}): {dict(loc.stats)}"
    assert loc.stats["off_route_withdrawn"] == 0


# -- item 3: latch -> withdraw -> relatch while the robot goes deeper --
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(2))
def test_no_latch_withdraw_relatch_oscillation_while_the_robot_goes_deeper(kind, seed):
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(10 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, 46.5)
    jdet = _mkdet(proj, np.random.default_rng(20 + seed), 1.0)
    b = 4.0
    for i in range(300):
        cands = [jdet((46.5, 0, 0), 0.95)]
        if i % 40 == 39:   # the robot, deeper each time, glimpsed once in the branch
            b += 2.0
            cands.append(det(branch_pt(b), 0.6))
        st = loc.update(k, k / FPS, cands); k += 1
        assert st.off_route, f"un-flagged at frame {i}: {dict(loc.stats)}"
    assert loc.stats["off_route_withdrawn"] == 0


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(3))
def test_at_most_one_withdrawal_per_branch(kind, seed):
    """The seed-204 withdrawal (right: the robot seen on the route backing off), then a second
    unreachable-first latch in the same branch (another faint blob, 1.3 mm from the first): it
    stays latched while the robot is seen on the route (the HOLD side: the policy's normal
    course), where before it was withdrawn again (each withdrawal a forward retry)."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(204 + seed), 0.5)
    k = _seed204(loc, det)
    for x in along(42.5, 38.0)[1:]:   # the reverse: withdrawn
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and loc.stats["off_route_withdrawn"] == 1
    for x in along(38.0, 42.5)[1:]:   # the retry, forward
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det(branch_pt(5.0), 0.29), det((42.5, 0, 0), 0.9)]); k += 1
    assert st.off_route and loc.stats["off_route_entries"] == 2
    for x in along(42.5, 34.0)[1:]:   # the robot seen on the route, backing off
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
        assert st.off_route, f"a second latch in the same branch was withdrawn: {dict(loc.stats)}"
    assert loc.stats["off_route_withdrawn"] == 1


# -- item 2: mark_not_robot must not blind the wrong-turn test for good --
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(3))
def test_a_withdrawn_spot_seen_every_frame_latches_again_and_holds(kind, seed):
    """After a withdrawal, a blob at the withdrawn latch's spot seen in EVERY frame (a robot
    stuck in that branch, under the rotating field) is excused for at most parked_min_frames
    frames, then latches again, and that latch holds (no second withdrawal, no retraction as
    parked); before, it was ignored for good (a parked track for the whole run)."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(40 + seed), 0.5)
    k = _seed204(loc, det)
    for x in along(42.5, 38.0)[1:]:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and loc.stats["off_route_withdrawn"] == 1
    n_min = loc.options.parked_min_frames
    flags = []
    for i in range(150):   # 10 s, the blob at b = 3.7 in every frame, nothing on the route
        st = loc.update(k, k / FPS, [det(branch_pt(3.7), 0.6)]); k += 1
        flags.append(st.off_route)
    # flagged within n_min frames of the junction entering the tested window (~0.2 s here), then for good
    assert all(flags[n_min + 4:]), f"first flagged at {flags.index(True) if True in flags else None}; {dict(loc.stats)}"
    assert loc.stats["off_route_withdrawn"] == 1 and loc.stats["off_route_retracted"] == 0


# -- item 4: route-blob jitter / breathing / a split detection cleared a real wrong turn (back-on-route path) --
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(3))
def test_breathing_route_clip_never_clears_a_real_wrong_turn(kind, seed):
    """The clip that captured the state moves +-1 mm along the vessel at 0.25 Hz (respiration),
    0.5 px noise; the robot in the branch, unseen after its one sighting."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(14 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, 46.5)
    k0 = k
    for i in range(150):
        x = 46.5 + 1.0 * math.sin(2 * math.pi * 0.25 * (k - k0) / FPS)
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.95)]); k += 1
        assert st.off_route, f"real wrong turn un-flagged at frame {i}: {dict(loc.stats)}"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sigma_px", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(2))
def test_static_route_clip_near_the_junction_never_clears_a_real_wrong_turn(kind, sigma_px, seed):
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(60 + seed), sigma_px)
    k = _captured_wrong_turn(loc, det, 46.5)
    for i in range(150):
        st = loc.update(k, k / FPS, [det((46.5, 0, 0), 0.95)]); k += 1
        assert st.off_route, f"real wrong turn un-flagged at frame {i}: {dict(loc.stats)}"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(2))
def test_two_static_route_blobs_never_clear_a_real_wrong_turn(kind, seed):
    """Two route blobs 0.8 mm apart (or one detection that splits), seen alternately."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(9 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, 46.5)
    for i in range(150):
        p = (46.5, 0, 0) if i % 2 == 0 else (47.3, 0, 0)
        st = loc.update(k, k / FPS, [det(p, 0.95)]); k += 1
        assert st.off_route, f"real wrong turn un-flagged at frame {i}: {dict(loc.stats)}"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(2))
def test_a_real_back_out_past_a_route_clip_still_clears(kind, seed):
    """The safe side must not become a stale HOLD: the robot really backs out of the branch and
    down the route past the clip that captured the state; the latch clears once it is
    off_route_travel_mm beyond the clip, and the state follows it."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(70 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, 46.5)
    for b in along(4.0, 0.0)[1:]:
        loc.update(k, k / FPS, [det((46.5, 0, 0), 0.95), det(branch_pt(b), 0.9)]); k += 1
    for x in along(50.0, 38.0)[1:]:
        st = loc.update(k, k / FPS, [det((46.5, 0, 0), 0.95), det((x, 0, 0), 0.9)]); k += 1
    # cleared (the milestone state may then be captured again by the brighter clip: a known
    # limit of that localizer, docs/trees.md), without a withdrawal
    assert not st.off_route and loc.stats["off_route_withdrawn"] == 0, (st.s_mm, dict(loc.stats))


# -- item 7: the motion threshold is its own option, with a lower bound --
@pytest.mark.parametrize("cls", [MilestoneLocalizer, KalmanLocalizer])
def test_off_route_travel_below_its_bound_is_a_config_error(cls):
    with pytest.raises(ConfigError, match=r"off_route_travel_mm = 0.2: must be >= 1.0"):
        build_options(cls.Options, {"off_route_travel_mm": 0.2}, where=f"localizer.{cls.name}", file="x.toml")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(2))
def test_a_chain_hopping_between_two_static_route_blobs_is_not_travel(kind, seed):
    """The clip that captured the state (42) and a second static route object 2.5 mm ahead,
    seen alternately: the witness chain may hop between them (each within reach), 2.5 mm each
    hop, but never one way: not the robot moving."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(80 + seed), 0.5)
    k = _captured_wrong_turn(loc, det, 42.0)
    for i in range(150):
        p = (42.0, 0, 0) if i % 2 == 0 else (44.5, 0, 0)
        st = loc.update(k, k / FPS, [det(p, 0.95)]); k += 1
        assert st.off_route, f"real wrong turn un-flagged at frame {i}: {dict(loc.stats)}"
    assert loc.stats["off_route_withdrawn"] == 0


def test_one_way_travel():
    from vistad.twin.projected import _one_way_travel_mm

    def h(*s_mm, dt=1 / FPS):   # (t_s, s_mm, frame_dt_s): a sighting in every frame
        return [(i * dt, x, dt) for i, x in enumerate(s_mm)]

    # a hop of 2.5 mm in one frame counts 20 mm/s * 1/15 s = 1.33 mm (the reach's margin is not travel)
    assert _one_way_travel_mm(h(42.0, 44.5, 42.0, 44.5, 42.0), 0.5, 20.0, 0.5) == pytest.approx(1.3333, abs=1e-3)
    # the bench's reverse (tree_v seed 204): 2 mm forward, then back through the pre-latch spot
    bench = [(11.333, 31.16), (11.4, 31.57), (11.467, 31.89), (11.533, 32.05), (11.6, 32.06), (12.0, 29.72), (12.067, 29.52), (12.133, 29.49)]
    bench = [(t, x, t - bench[i - 1][0] if i else 1 / FPS) for i, (t, x) in enumerate(bench)]   # no frame skipped between sightings
    assert _one_way_travel_mm(bench, 0.5, 20.0, 0.5) == pytest.approx(2.57)
    assert _one_way_travel_mm(h(30.0, 30.1, 29.95, 30.05, 29.9), 0.5, 20.0, 0.5) < 0.3   # noise
    assert _one_way_travel_mm(h(30.0), 0.5, 20.0, 0.5) == 0.0


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(3))
def test_a_false_latch_at_a_reversing_robot_s_turnaround_holds_until_the_robot_backs_on(kind, seed):
    """tree_v bench seed 200 (w 0.3, tau 0.2): a false latch (one faint blob 3.7 mm into the
    branch while the robot is on the route), then the reverse: the robot coasts on ~0.6 mm,
    lingers at its turnaround (a route track that parks), backs up 2.2 mm and stops (the HOLD
    that followed on the bench). Candidates within off_route_travel_mm of a parked route track
    are kept from the witness (rev17g: without that, a breathing or split clip, or a neighbour
    1-2 mm away, withdrew real wrong turns), so this latch HOLDS (the safe side) while the robot
    sits there; once it backs on (an operator's resume re-issues the reverse) it is withdrawn."""
    loc, proj = make(kind, route_twin())
    det = _mkdet(proj, np.random.default_rng(200 + seed), 0.5)
    k = _seed204(loc, det)                       # latched at 42.5
    # the bench's route s after the latch (+9.3 mm): coasting on, the turnaround, 2.2 mm back, still
    path = [43.05, 43.37, 43.56, 43.72, 43.66] + [43.66] * 4 + [43.66 - 0.44 * (i + 1) for i in range(5)] + [41.46] * 45
    st = None
    for x in path:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert st.off_route and loc.stats["off_route_withdrawn"] == 0, f"withdrawn within 2.2 mm of a parked route track: {dict(loc.stats)}"
    for x in along(41.46, 37.0)[1:]:             # the reverse re-issued: the robot backs on at 8 mm/s
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and loc.stats["off_route_withdrawn"] == 1, f"the false latch held through a 4.5 mm back-up: {dict(loc.stats)}"
