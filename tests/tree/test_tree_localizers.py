"""The wrong-turn test of both localizers on synthetic detections (fast, no rendering).

A straight route along +x (0..100 mm) with one junction at s = 50 mm where a branch not taken
(edge 7) leaves at 30 deg in the image plane; the C-arm looks along z at 0.2 mm/px. Detections
carry 0.5 px of noise (a well-behaved detector is ~0.3 px)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.perception.twins import drop_z_projection, make_ctx, straight_twin
from vistad.plugins.localizers.kalman import KalmanLocalizer
from vistad.plugins.localizers.milestone import MilestoneLocalizer
from vistad.types import Detection

ANGLE = math.radians(30.0)
PX_PER_MM = 5.0


def route_twin():
    import dataclasses

    tw = straight_twin(100.0, 5.0)
    b = np.arange(0.0, 30.0 + 1e-9, 0.25)
    branch = np.stack([50.0 + b * math.cos(ANGLE), b * math.sin(ANGLE), np.zeros_like(b)], axis=1)
    route = {"edges": [0, 1], "junctions": [{"s_mm": 50.0, "position_mm": [50.0, 0.0, 0.0], "node": 1, "taken_edge": 1,
                                             "other_edges": [{"edge": 7, "centerline_mm": branch.tolist()}]}]}
    return dataclasses.replace(tw, route=route)


def make(kind, twin):
    proj = drop_z_projection(PX_PER_MM, offset_px=(40.0, 200.0), size=(640, 400))
    ctx = make_ctx(twin, proj)
    cls = MilestoneLocalizer if kind == "milestone" else KalmanLocalizer
    return cls(cls.Options(), ctx), proj


def walk(loc, proj, points_mm, rng, fps=15.0):
    out = []
    for k, p in enumerate(points_mm):
        u, v = proj.project(np.asarray(p, dtype=float))
        det = Detection(float(u + rng.normal(0, 0.5)), float(v + rng.normal(0, 0.5)), 0.9)
        out.append(loc.update(k, k / fps, [det]))
    return out


def along(s0, s1, speed=8.0, fps=15.0):
    n = max(2, int(abs(s1 - s0) / (speed / fps)) + 1)
    return np.linspace(s0, s1, n)


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_along_the_route_never_off(kind):
    loc, proj = make(kind, route_twin())
    assert loc.branches
    s = np.concatenate([along(2.0, 98.0), along(98.0, 2.0)])
    states = walk(loc, proj, [(x, 0.0, 0.0) for x in s], np.random.default_rng(1))
    assert all(st is not None and not st.off_route for st in states)
    assert loc.stats["off_route_frames"] == 0


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_into_the_branch_and_back(kind):
    loc, proj = make(kind, route_twin())
    trunk = along(2.0, 50.0)
    b_in = along(0.0, 25.0)[1:]
    pts = [(x, 0.0, 0.0) for x in trunk]
    pts += [(50.0 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0.0) for b in b_in]
    pts += [(50.0 + b * math.cos(ANGLE), b * math.sin(ANGLE), 0.0) for b in b_in[::-1]]
    pts += [(x, 0.0, 0.0) for x in trunk[::-1]]
    states = walk(loc, proj, pts, np.random.default_rng(2))
    n0, n1 = len(trunk), len(trunk) + len(b_in)
    assert not any(st.off_route for st in states[:n0])
    deep_in = [st for st, b in zip(states[n0:n1], b_in) if b > 5.0]
    deep_out = [st for st, b in zip(states[n1:n1 + len(b_in)], b_in[::-1]) if b > 5.0]
    assert deep_in and all(st.off_route for st in deep_in + deep_out)
    st = deep_in[-1]
    assert (st.off_route_junction, st.off_route_edge) == (0, 7) and 15.0 < st.off_route_mm < 26.0
    # the state waits at the junction, not somewhere down the route
    assert abs(st.s_mm - 50.0) < 1.0
    assert st.to_json()["off_route"] is True and st.to_json()["off_route_edge"] == 7
    # back on the trunk: on route again
    back = states[n1 + len(b_in) + 10:]
    assert back and not any(x.off_route for x in back)
    assert loc.stats["off_route_entries"] == 1


@pytest.mark.parametrize("kind", ["milestone", "kalman"])
def test_without_a_route_there_is_no_test(kind):
    loc, proj = make(kind, straight_twin(100.0, 5.0))
    assert not loc.branches
    states = walk(loc, proj, [(x, 0.0, 0.0) for x in along(2.0, 60.0)], np.random.default_rng(3))
    assert all(st.to_json()["off_route"] is False for st in states)
