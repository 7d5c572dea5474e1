"""A bright blob on the route (a distractor, a second robot) must neither hide a wrong turn nor
clear a latched one (rev17 item 5, ported from the reviewer's scratch repro)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from tests.tree.test_tree_localizers import ANGLE, make, route_twin, along
from vistad.types import Detection


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_distractor_on_route_does_not_clear_off_route(kind):
    loc, proj = make(kind, route_twin())
    rng = np.random.default_rng(2)
    k = 0
    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, 0.3)), float(v + rng.normal(0, 0.3)), conf)
    st = None
    for x in along(30.0, 50.0):
        st = loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    for b in along(0.0, 8.0):
        st = loc.update(k, k / 15.0, [det((50 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0), 0.9)]); k += 1
    assert st.off_route, "precondition: flagged 8 mm into the branch"
    robot = (50 + 8 * math.cos(ANGLE), 8 * math.sin(ANGLE), 0)
    flags = []
    for _ in range(5):   # the robot stays 8 mm in; a brighter distractor on the route 3.5 mm before the junction
        st = loc.update(k, k / 15.0, [det((46.5, 0, 0), 0.95), det(robot, 0.9)]); k += 1
        flags.append((st.off_route, round(st.s_mm, 2)))
    assert all(f for f, _ in flags), f"off_route cleared while the robot is 8 mm into the wrong branch: {flags}"


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
@pytest.mark.parametrize("before_mm", [2.0, 3.5])
def test_distractor_on_route_does_not_hide_the_wrong_turn(kind, before_mm):
    """The same from the entry: with a brighter on-route blob near the junction in every frame,
    a robot driven 8 mm into the wrong branch is never flagged (milestone tests candidates in
    confidence order and stops at the first that fits the route). At 3.5 mm before the junction
    the blob captures the milestone state, and every branch detection looks 'unreachable' from
    it (rev17c item 1: fc1f870 skipped them all as parked); every frame from 4 mm in is flagged."""
    loc, proj = make(kind, route_twin())
    rng = np.random.default_rng(4)
    k = 0
    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, 0.3)), float(v + rng.normal(0, 0.3)), conf)
    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    flags = []
    for b in along(0.0, 8.0):
        st = loc.update(k, k / 15.0, [det((50.0 - before_mm, 0, 0), 0.95), det((50 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0), 0.9)]); k += 1
        flags.append((round(float(b), 2), st.off_route))
    assert all(f for b, f in flags if b >= 4.0), f"a robot 4-8 mm into the wrong branch not flagged: {flags}"


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_only_a_distractor_on_route_does_not_clear_off_route(kind):
    """Latched 8 mm into the branch, the robot's own blob is then missed (0.4 s) while a bright
    blob sits on the route 3.5 mm before the junction: that is no evidence the robot came back
    (it would have had to cover 11.5 mm through the junction), so the state stays off route;
    the robot really backing out clears it."""
    loc, proj = make(kind, route_twin())
    rng = np.random.default_rng(5)
    k = 0

    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, 0.3)), float(v + rng.normal(0, 0.3)), conf)

    for x in along(30.0, 50.0):
        loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
    st = None
    for b in along(0.0, 8.0):
        st = loc.update(k, k / 15.0, [det((50 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0), 0.9)]); k += 1
    assert st.off_route
    for _ in range(6):
        st = loc.update(k, k / 15.0, [det((46.5, 0, 0), 0.95)]); k += 1
        assert st.off_route and abs(st.s_mm - 50.0) < 1.0, (st.off_route, st.s_mm)
    assert loc.stats["off_route_unconfirmed"] >= 6
    # the robot seen again, backing out of the branch and down the route: cleared once on the route
    for b in along(8.0, 0.0):
        st = loc.update(k, k / 15.0, [det((50 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0), 0.9)]); k += 1
    flags = []
    for x in along(50.0, 40.0):
        st = loc.update(k, k / 15.0, [det((x, 0, 0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert not any(flags[3:]) and st.s_mm < 43.0, (flags, st.s_mm)


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_a_blob_parked_in_the_branch_is_not_a_wrong_turn(kind):
    """Seen on the bench (tree_v, variant physics): every candidate is tested against the
    branches, so a blob parked 5 mm into the branch not taken flagged a wrong turn as soon as
    the robot neared the junction on the route, and the reverse policy spent its retries on it.
    The robot cannot be there (it is millimetres away on the route), so it stays on route; the
    robot really entering the branch is still flagged, with the blob still there."""
    loc, proj = make(kind, route_twin())
    rng = np.random.default_rng(6)
    k = 0

    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, 0.3)), float(v + rng.normal(0, 0.3)), conf)

    parked = (50 + 5.0 * math.cos(ANGLE), 5.0 * math.sin(ANGLE), 0)
    flags = []
    for x in along(30.0, 49.0):   # up to 1 mm before the junction, the parked blob brighter
        st = loc.update(k, k / 15.0, [det(parked, 0.97), det((x, 0, 0), 0.9)]); k += 1
        flags.append(st.off_route)
    assert not any(flags), f"a parked blob flagged as a wrong turn: {flags}"
    assert loc.stats["off_route_unreachable"] > 0
    flags = []
    for b in along(0.0, 8.0):
        st = loc.update(k, k / 15.0, [det(parked, 0.97), det((50 + b * math.cos(ANGLE), b * math.sin(ANGLE) + 0.0, 0), 0.9)]); k += 1
        flags.append((round(b, 2), st.off_route))
    assert all(f for b, f in flags if b >= 4.0), f"the robot's own wrong turn missed: {flags}"
