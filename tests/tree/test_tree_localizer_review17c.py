"""rev17c (review of fc1f870): a branch blob counts as parked only by persistence, never by its
distance from the state alone (the state may sit on a distractor); the latch is held only by
branch evidence continuous with the latched track; a latch is not cleared by a blob that sits
still on the route, nor after an uncapped time unseen; kalman's wrong-turn reach covers the
speeds it tracks. Ported from the reviewer's scratch tests (/tmp/rev17c) plus the cases the fix
adds. Geometry of test_tree_localizers.py: route along +x, junction at s = 50, the branch not
taken (edge 7) at 30 deg; 15 frames/s, robot at 8 mm/s, 0.3 px detection noise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.tree import fakes_route
from tests.tree.test_tree_localizers import ANGLE, along, make, route_twin
from vistad.loop.validate import state_problem
from vistad.types import Detection, NavState


def _det(proj, rng):
    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, 0.3)), float(v + rng.normal(0, 0.3)), conf)
    return det


def branch_pt(b):
    return (50 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0.0)


# -- item 1: a distractor on the route captures the state; the robot's wrong turn is still flagged --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_static_distractor_before_junction_does_not_hide_wrong_turn(kind):
    """A brighter blob parked ON THE ROUTE 3.5 mm before the junction captures the milestone
    state as the robot passes it; the robot's branch detections are then 5-11 mm from the state
    (more than the reach), which fc1f870 skipped as 'parked'. They move, so they are the robot."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(11))
    blob = (46.5, 0.0, 0.0)
    k = 0
    for x in along(30.0, 44.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    for x in along(44.0, 50.0)[1:]:
        loc.update(k, k / 15.0, [det(blob, 0.95), det((x, 0, 0), 0.9)]); k += 1
    flags = []
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / 15.0, [det(blob, 0.95), det(branch_pt(b), 0.9)]); k += 1
        flags.append((round(float(b), 2), st.off_route, round(st.s_mm, 2), st.confidence))
    assert all(f for b, f, _, _ in flags if b >= 4.0), f"robot 4-8 mm into the wrong branch not flagged: {flags}; stats {dict(loc.stats)}"


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_captured_state_robot_that_stops_in_the_branch_stays_flagged(kind):
    """The same capture, then the robot stops 4 mm in: its blob stays put for many frames (the
    persistence rule's own pattern), but its track was the wrong turn's evidence, so it is never
    taken for a parked blob; and the distractor on the route does not clear the latch."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(21))
    blob = (46.5, 0.0, 0.0)
    k = 0
    for x in along(30.0, 44.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    for x in along(44.0, 50.0)[1:]:
        loc.update(k, k / 15.0, [det(blob, 0.95), det((x, 0, 0), 0.9)]); k += 1
    for b in along(0.0, 4.0)[1:]:
        loc.update(k, k / 15.0, [det(blob, 0.95), det(branch_pt(b), 0.9)]); k += 1
    flags = []
    for _ in range(30):   # 2 s stopped 4 mm in
        st = loc.update(k, k / 15.0, [det(blob, 0.95), det(branch_pt(4.0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert all(flags), f"a robot stopped 4 mm into the wrong branch taken for a parked blob: {flags}"


# -- item 2: the latch is held only by evidence continuous with the latched track --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_parked_blob_in_latched_branch_does_not_keep_latch_after_robot_is_back(kind):
    """The bench's own distractor (a blob parked 5 mm into the branch) plus one real wrong turn
    into THAT branch: the robot backs out and goes 10 mm down the route; fc1f870 kept the state
    latched (held at s = 50) by the parked blob forever."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(12))
    parked = branch_pt(5.0)
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det(parked, 0.8), det((x, 0, 0), 0.9)]); k += 1
    st = None
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / 15.0, [det(parked, 0.8), det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route, "precondition: the real wrong turn is flagged"
    for b in along(8.0, 0.0)[1:]:
        st = loc.update(k, k / 15.0, [det(parked, 0.8), det(branch_pt(b), 0.9)]); k += 1
    flags = []
    for x in along(50.0, 40.0)[1:]:
        st = loc.update(k, k / 15.0, [det(parked, 0.8), det((x, 0, 0), 0.9)]); k += 1
        flags.append((round(float(x), 2), st.off_route, round(st.s_mm, 2)))
    assert not any(f for x, f, _ in flags if x < 46.0), f"robot back on the route at s < 46 still off route: {flags}"
    assert abs(flags[-1][2] - 40.0) < 1.5, flags[-1]
    assert loc.stats["off_route_parked"] > 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_new_blob_in_the_latched_branch_holds_but_does_not_move_the_latch(kind):
    """Latched 8 mm in; the robot is no longer seen; a new blob appears 2 mm in (not where the
    robot, last seen 8 mm in, can be: discontinuous). The state stays off route (HOLD side), the
    latch keeps its depth, and the new blob gives no fresh detection."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(22))
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / 15.0, [det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route and st.off_route_mm > 7.0
    st = loc.update(k, k / 15.0, [det(branch_pt(2.5), 0.95)]); k += 1
    assert st.off_route and st.off_route_mm > 7.0 and st.detection is None, (st.off_route, st.off_route_mm, st.detection)
    assert loc.stats["off_route_discontinuous"] == 1


# -- item 3: a blob parked near the junction is no wrong turn whatever the frame rate --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
@pytest.mark.parametrize("depth_mm, fps", [(3.0, 15.0), (5.0, 3.0)])
def test_parked_branch_blob_near_junction_is_not_flagged_while_robot_on_route(kind, depth_mm, fps):
    """fc1f870 excused a parked blob only farther than v_max*dt + 3 mm from the state (4.3 mm at
    15 frames/s, 9.7 mm at 3 frames/s pulsed fluoroscopy)."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(15))
    parked = branch_pt(depth_mm)
    flags = []
    for k, x in enumerate(along(30.0, 65.0, fps=fps)):
        st = loc.update(k, k / fps, [det(parked, 0.8), det((x, 0, 0), 0.9)])
        flags.append((round(float(x), 2), st.off_route, round(st.s_mm, 2)))
    assert not any(f for _, f, _ in flags), f"robot on the route flagged off route by a parked blob: {[f for f in flags if f[1]][:5]}"
    assert abs(flags[-1][2] - 65.0) < 1.5, flags[-1]


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_parked_blob_that_moves_is_a_wrong_turn(kind):
    """A blob that sat 5 mm into the branch (parked) and then moves deeper (the robot was there
    after all, or it is pushed) is no longer excused: it is flagged."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(23))
    k = 0
    for x in along(30.0, 49.0):
        st = loc.update(k, k / 15.0, [det(branch_pt(5.0), 0.8), det((x, 0, 0), 0.9)]); k += 1
        assert not st.off_route
    flags = []
    for b in along(5.0, 8.0)[1:]:
        st = loc.update(k, k / 15.0, [det(branch_pt(b), 0.8), det((49.0, 0, 0), 0.9)]); k += 1
        flags.append((round(float(b), 2), st.off_route))
    assert all(f for b, f in flags if b >= 5.6), flags


# -- item 4: unseen in the branch, a static route blob does not clear the latch --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_robot_unseen_in_branch_then_static_route_blob_does_not_clear_latch(kind):
    """Latched 8 mm in, the robot is no longer detected (deeper than the ROI band), a blob sits
    on the route 3.5 mm before the junction: fc1f870 cleared the latch after (8 + 3.5)/20 s."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(13))
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    st = None
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / 15.0, [det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route
    flags = []
    for _ in range(45):   # 3 s, robot unseen at 8 mm in, blob on the route
        st = loc.update(k, k / 15.0, [det((46.5, 0, 0), 0.95)]); k += 1
        flags.append((st.off_route, round(st.s_mm, 2)))
    assert all(f for f, _ in flags), f"latch cleared by a static route blob, robot still in the branch: {flags}"
    assert loc.stats["off_route_static_route"] > 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_robot_shallow_in_branch_unseen_static_route_blob_does_not_clear_latch(kind):
    """Latched only 2.5 mm in, then unseen: the blob 3.5 mm before the junction (6 mm away through
    the junction) becomes 'reachable' after 0.25 s; it has sat still since the latch, so it is
    a static route blob and does not clear it."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(24))
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    st = None
    for b in along(0.0, 2.6)[1:]:
        st = loc.update(k, k / 15.0, [det((46.5, 0, 0), 0.95), det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route
    flags = []
    for _ in range(30):
        st = loc.update(k, k / 15.0, [det((46.5, 0, 0), 0.95)]); k += 1
        flags.append(st.off_route)
    assert all(flags), flags


# -- item 5: kalman's wrong-turn reach covers the speeds the filter tracks --
def test_kalman_fast_robot_after_missed_frames_is_flagged():
    """A robot tracked at 30 mm/s, 5 missed frames, then in the branch: its first branch
    detection is 12 mm from the posterior, more than off_route_max_speed (20) * dt + 3 mm."""
    loc, proj = make("kalman", route_twin())
    det = _det(proj, np.random.default_rng(1))
    fps, v = 15.0, 30.0
    k = 0
    st = None
    for x in np.arange(10.0, 40.0 + 1e-9, v / fps):
        st = loc.update(k, k / fps, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and abs(st.s_mm - 40.0) < 1.5, st.s_mm
    k += 5
    flags = []
    for b in np.arange(2.0, 13.0, v / fps):
        st = loc.update(k, k / fps, [det(branch_pt(b), 0.9)]); k += 1
        flags.append((round(float(b), 1), st.off_route))
    assert all(f for b, f in flags if b >= 4.0), f"fast robot's wrong turn after a gap not flagged: {flags}, {dict(loc.stats)}"


# -- item 6: a numpy integer depth is a depth; a bool is not --
def _state(twin, s_mm=45.0, **kw):
    return dataclasses.replace(NavState(1, 1.0, int(round(s_mm / 5.0)), s_mm, tuple(twin.point_at(s_mm)), (1.0, 0.0, 0.0), 0.9, 0.0), **kw)


def test_integer_numpy_depth_is_a_valid_depth():
    tw = fakes_route.route_twin()
    ok = {"off_route": True, "off_route_junction": np.int64(0), "off_route_edge": np.int64(2)}
    assert state_problem(_state(tw, **ok, off_route_mm=np.int64(3)), tw) is None
    assert state_problem(_state(tw, **ok, off_route_mm=np.int32(0)), tw) is None
    for bad in (True, np.bool_(True), np.int64(-1)):
        why = state_problem(_state(tw, **ok, off_route_mm=bad), tw)
        assert why is not None and "off_route_mm" in why, (bad, why)


# -- the persistence rule itself --
def test_static_blobs_persistence_rule():
    from vistad.twin.projected import StaticBlobs   # here, so the other cases also run against fc1f870 (no StaticBlobs)
    b = StaticBlobs(tol_mm=0.5, min_frames=4)
    # still, first seen unreachable: parked at the 4th frame, not before
    seen = [b.parked(b.observe((0, 7), 5.0 + 0.1 * (-1) ** i, i / 15.0, reachable=False)) for i in range(5)]
    assert seen == [False, False, False, True, True]
    # first seen reachable: never parked however long it stays
    assert not any(b.parked(b.observe((0, 7), 3.0, i / 15.0, reachable=i == 0)) for i in range(10))
    # moving 0.53 mm per frame (8 mm/s at 15 frames/s): a new track every frame or two, never parked
    assert not any(b.parked(b.observe((0, 8), 2.0 + 0.533 * i, i / 15.0, reachable=False)) for i in range(15))
    # the same frame twice counts once; the robot's own track is never parked
    tr = b.observe((1, 7), 4.0, 0.0, reachable=False)
    b.mark_robot(tr)
    for i in range(1, 8):
        b.observe((1, 7), 4.0, i / 15.0, reachable=False)
        b.observe((1, 7), 4.1, i / 15.0, reachable=False)
    assert tr.n == 8 and not b.parked(tr)
    # bounded: a robot leaving a track per frame never grows the table past max_tracks
    b2 = StaticBlobs(tol_mm=0.5, min_frames=4, max_tracks=8)
    for i in range(100):
        b2.observe((0, 7), float(i), i / 15.0, reachable=False)
    assert sum(len(v) for v in b2._tracks.values()) == 8


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_latch_set_by_a_blob_that_turns_out_parked_is_withdrawn(kind):
    """Seen on the tree_v bench (seed 204): a parked blob first detected (ROI) when the robot is
    a few mm before the junction is new, so it is a wrong turn; it then stays put and counts as
    parked, and being continuous with itself it held the latch for the rest of the run (2035
    off-route frames, the robot on the route). Once the latch's own evidence is a parked blob
    the latch is withdrawn and the robot's route detections are used again."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(25))
    k = 0
    for x in along(30.0, 45.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / 15.0, [det(branch_pt(5.0), 0.8), det((45.5, 0, 0), 0.9)]); k += 1
    assert st.off_route, "a new branch blob is a wrong turn (the safe side)"
    flags = []
    for x in along(45.5, 30.0)[1:]:   # the reverse: the robot backs down the route, the blob stays
        st = loc.update(k, k / 15.0, [det(branch_pt(5.0), 0.8), det((x, 0, 0), 0.9)]); k += 1
        flags.append((round(float(x), 2), st.off_route, round(st.s_mm, 2)))
    assert not any(f for x, f, _ in flags if x < 40.0), flags
    assert abs(flags[-1][2] - 30.0) < 1.5, flags[-1]
    assert loc.stats["off_route_retracted"] == 1
