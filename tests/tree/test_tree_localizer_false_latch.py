"""The false latch of the tree_v bench, seed 204 (`--alignment-weight 0.3 --temperature 0.2`,
leaf 2): a transient low-confidence blob (0.29, ONE frame) 3.7 mm into a branch whose junction is
8 mm ahead of the robot latched a wrong turn; the robot stayed on the route (seen there,
continuous with its pre-latch track), the blob was never seen again, so it never became parked
and the latch was never withdrawn: 2035 off-route frames until the time limit.

The fix (twin/projected.py LatchWitness) withdraws a latch whose first evidence was unreachable
and that is never confirmed, once the robot is seen on the route, continuous with its pre-latch
state and moving, for ``parked_min_frames`` frames. What it must NOT do: withdraw a real wrong
turn (robot unseen in the branch; a distractor parked on the route; nothing seen on the route).
Geometry of test_tree_localizers.py: route along +x, junction at s = 50, the branch not taken
(edge 7) at 30 deg; 15 frames/s, robot at 8 mm/s, 0.3 px detection noise."""

from __future__ import annotations

import numpy as np
import pytest

from tests.tree.test_tree_localizer_review17c import _det, branch_pt
from tests.tree.test_tree_localizers import along, make, route_twin

FPS = 15.0


def _approach(loc, det, x1=42.0):
    """The robot tracked along the route from s = 20 to ``x1`` (8 mm before the junction)."""
    k = 0
    for x in along(20.0, x1):
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
        assert not st.off_route
    return k


def _transient(loc, det, k, robot_x=42.5):
    """One frame: a 0.29 blob 3.7 mm into the branch, the robot on the route in the same frame."""
    st = loc.update(k, k / FPS, [det(branch_pt(3.7), 0.29), det((robot_x, 0, 0), 0.9)])
    assert st.off_route and st.off_route_edge == 7, "precondition: a new branch blob is a wrong turn (the safe side)"
    return k + 1


# -- (a) the seed-204 situation: latched, then withdrawn after parked_min_frames --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
@pytest.mark.parametrize("direction", ["back", "on"])
def test_one_frame_branch_blob_far_ahead_is_withdrawn_while_robot_seen_on_route(kind, direction):
    """`back`: the reverse policy backs the robot down the route (the bench); `on`: the robot
    keeps creeping toward the junction. Either way it is seen on the route, continuous with its
    pre-latch track, and the blob is never seen again."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(204))
    k = _transient(loc, det, _approach(loc, det))
    path = along(42.5, 34.0) if direction == "back" else along(42.5, 47.0, speed=4.0)
    n_min = loc.options.parked_min_frames
    flags = []
    for x in path[1:]:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
        flags.append((round(float(x), 2), st.off_route, round(st.s_mm, 2)))
    # withdrawn once the robot has moved off_route_travel_mm (net, rev17e item 1) from its
    # pre-latch spot, within ~1 s at 4-8 mm/s (before: after exactly parked_min_frames frames)
    i_free = next((i for i, (_, f, _) in enumerate(flags) if not f), None)
    assert i_free is not None and n_min - 1 <= i_free <= 15, f"withdrawn at frame {i_free}: {flags}"
    assert abs(flags[i_free][0] - 42.5) >= loc.options.off_route_travel_mm - 0.3, flags
    assert not any(f for _, f, _ in flags[i_free:]), f"the stale latch held with the robot on the route: {flags}"
    assert loc.stats["off_route_withdrawn"] == 1 and loc.stats["off_route_entries"] == 1
    # the state follows the robot again (re-anchored where it is seen, not held at the junction)
    assert all(abs(s - x) < 1.5 for x, f, s in flags[i_free:]), flags
    assert st.detection is not None


# -- (b) a real wrong turn, the robot unseen after entering the branch --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_real_wrong_turn_robot_unseen_in_branch_stays_latched(kind):
    """The usual state of a real wrong turn: the detector's band does not reach far into a
    branch, so after a few frames the robot is not seen at all. Absence is no evidence."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(31))
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    for b in along(0.0, 3.0)[1:]:
        st = loc.update(k, k / FPS, [det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route
    flags = [loc.update(k + i, (k + i) / FPS, []).off_route for i in range(75)]   # 5 s unseen
    assert all(flags)
    assert loc.stats["off_route_withdrawn"] == 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_real_wrong_turn_seen_once_from_a_captured_state_stays_latched(kind):
    """A real wrong turn whose ONE branch sighting was unreachable (a brighter blob parked on the
    route 3.5 mm before the junction captured the state), then the robot is unseen: nothing
    moves on the route, so nothing witnesses the robot there."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(32))
    blob = (46.5, 0.0, 0.0)
    k = 0
    for x in along(30.0, 44.0):
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    for x in along(44.0, 50.0)[1:]:
        loc.update(k, k / FPS, [det(blob, 0.95), det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det(blob, 0.95), det(branch_pt(4.0), 0.9)]); k += 1
    assert st.off_route, "precondition: flagged"
    flags = []
    for _ in range(75):
        st = loc.update(k, k / FPS, [det(blob, 0.95)]); k += 1
        flags.append(st.off_route)
    assert all(flags), flags
    assert loc.stats["off_route_withdrawn"] == 0


# -- (c) a real wrong turn plus a static route distractor --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
@pytest.mark.parametrize("blob_x", [46.5, 42.0])
def test_real_wrong_turn_with_static_route_distractor_stays_latched(kind, blob_x):
    """The robot goes into the branch (seen 2-4 mm in, then unseen deeper); a distractor sits on
    the route (3.5 or 8 mm before the junction) in every frame. It is continuous with the
    pre-latch state but never moves: no withdrawal."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(33))
    blob = (blob_x, 0.0, 0.0)
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / FPS, [det(blob, 0.95), det((x, 0, 0), 0.9)]); k += 1
    for b in along(0.0, 4.0)[1:]:
        st = loc.update(k, k / FPS, [det(blob, 0.95), det(branch_pt(b), 0.9)]); k += 1
    assert st.off_route, "precondition: flagged"
    flags = []
    for _ in range(75):
        st = loc.update(k, k / FPS, [det(blob, 0.95)]); k += 1
        flags.append(st.off_route)
    assert all(flags), flags
    assert loc.stats["off_route_withdrawn"] == 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_one_frame_branch_blob_then_static_route_distractor_only_stays_latched(kind):
    """The seed-204 latch, but what is seen on the route afterwards is a blob that does not move
    (the robot is not seen): no positive evidence of the robot, the latch holds."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(34))
    k = _transient(loc, det, _approach(loc, det))
    flags = []
    for _ in range(45):
        st = loc.update(k, k / FPS, [det((42.5, 0, 0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert all(flags), flags
    assert loc.stats["off_route_withdrawn"] == 0


# -- (d) the one-frame branch blob while the robot is NOT seen on the route --
@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_one_frame_branch_blob_robot_not_seen_stays_latched(kind):
    """HOLD side: without the robot seen on the route there is nothing to withdraw the latch on."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(35))
    k = _approach(loc, det)
    st = loc.update(k, k / FPS, [det(branch_pt(3.7), 0.29)]); k += 1
    assert st.off_route
    flags = [loc.update(k + i, (k + i) / FPS, []).off_route for i in range(75)]
    assert all(flags)
    assert loc.stats["off_route_withdrawn"] == 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_latch_confirmed_in_the_branch_is_never_withdrawn(kind):
    """The first branch sighting was unreachable, but the next frame shows a blob in that branch
    continuous with it (moving deeper: it may be the robot): confirmed, so route sightings no
    longer withdraw it (HOLD side) however long they last."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(36))
    k = _transient(loc, det, _approach(loc, det))
    st = loc.update(k, k / FPS, [det(branch_pt(4.3), 0.5), det((42.0, 0, 0), 0.9)]); k += 1
    assert st.off_route
    flags = []
    for x in along(42.0, 34.0)[1:]:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert all(flags), flags
    assert loc.stats["off_route_withdrawn"] == 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_after_a_withdrawal_a_real_wrong_turn_is_flagged(kind):
    """The seed-204 latch is withdrawn while the robot goes on toward the junction; it then turns
    into the branch for real: flagged as usual (a second entry), the withdrawal spent."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(37))
    k = _transient(loc, det, _approach(loc, det))
    flags = []
    for x in along(42.5, 50.0)[1:]:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert not any(flags[loc.options.parked_min_frames:]), flags
    into = []
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / FPS, [det(branch_pt(b), 0.9)]); k += 1
        into.append((round(float(b), 2), st.off_route))
    assert all(f for b, f in into if b >= 3.0), into
    assert loc.stats["off_route_withdrawn"] == 1 and loc.stats["off_route_entries"] == 2


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_withdrawn_blob_that_comes_back_is_a_parked_distractor(kind):
    """Seen on the bench after the fix (tree_v seed 204): the same faint blob came back each time
    the retry brought the robot near the junction, latched again and spent a retry each time.
    The withdrawal proved it is not the robot (the robot was seen on the route meanwhile), so it
    is parked from then on; the robot's own wrong turn into that branch is still flagged."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(38))
    k = _transient(loc, det, _approach(loc, det))
    for x in along(42.5, 38.0)[1:]:   # the reverse, the latch withdrawn
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and loc.stats["off_route_withdrawn"] == 1
    flags = []
    for i, x in enumerate(along(38.0, 50.0)[1:]):   # the retry: forward again; the blob is back twice, in place
        cands = [det((x, 0, 0), 0.9)] + ([det(branch_pt(3.7), 0.29)] if i in (3, 9) else [])
        st = loc.update(k, k / FPS, cands); k += 1
        flags.append((round(float(x), 2), st.off_route))
    assert not any(f for _, f in flags), flags
    assert loc.stats["off_route_entries"] == 1 and loc.stats["off_route_parked"] >= 1
    assert loc.stats["off_route_not_robot"] >= 1 and loc.stats["off_route_not_robot_marks"] == 1   # visible as such (rev17e item 6)
    into = []
    for b in along(0.0, 8.0)[1:]:
        st = loc.update(k, k / FPS, [det(branch_pt(b), 0.9)]); k += 1
        into.append((round(float(b), 2), st.off_route))
    assert all(f for b, f in into if b >= 2.5), into


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_one_frame_blob_on_the_robots_old_track_is_withdrawn(kind):
    """Seen on the bench (tree_v seed 208, w 0.3, tau 0.2): a real wrong turn ~4 mm in, backed
    out, retried; then the faint blob parked in that branch shows for one frame while the robot
    is 8 mm before the junction. It joins the track the robot's own wrong turn left there (so
    its track is the robot's, not "born unreachable"), but THIS sighting is unreachable: the
    latch is withdrawn once the robot is seen on the route, moving, and the blob is a proven
    distractor from then on (before: a stale latch, 2040 off-route frames)."""
    loc, proj = make(kind, route_twin())
    det = _det(proj, np.random.default_rng(208))
    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    for b in list(along(0.0, 4.0)[1:]) + list(along(4.0, 0.0)[1:]):   # the real wrong turn, backed out
        st = loc.update(k, k / FPS, [det(branch_pt(b), 0.9)]); k += 1
    for x in along(50.0, 40.0)[1:]:
        st = loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    assert not st.off_route and loc.stats["off_route_entries"] == 1
    for x in along(40.0, 42.0)[1:]:   # the retry, forward
        loc.update(k, k / FPS, [det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det(branch_pt(3.9), 0.29), det((42.3, 0, 0), 0.9)]); k += 1
    assert st.off_route
    flags = []
    for i, x in enumerate(along(42.3, 36.0)[1:]):   # the reverse; the blob comes back once more
        cands = [det((x, 0, 0), 0.9)] + ([det(branch_pt(3.9), 0.29)] if i == 8 else [])
        st = loc.update(k, k / FPS, cands); k += 1
        flags.append((round(float(x), 2), st.off_route))
    n_min = loc.options.parked_min_frames
    assert not any(f for _, f in flags[n_min:]), flags
    assert loc.stats["off_route_withdrawn"] == 1 and loc.stats["off_route_entries"] == 2
