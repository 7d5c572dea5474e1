"""Regressions from the rev17g safety review of the latch witness (twin/projected.py
LatchWitness): a REAL wrong turn (the robot into edge 7, seen once 4 mm in, then unseen: the
detector band stops ~3 mm into a branch) while only route objects are seen, for 20 s. None of
these route objects may withdraw the latch.

Found on 37f65c1 (the witness took candidates near a parked route track): a clip's noise
outlier, its neighbour 1-2 mm away or a breathing clip's next 0.5 mm cell, reached after a few
skipped frames, counted 2-2.4 mm as ONE step (the per-step cap grew with the gap) and withdrew
real wrong turns (86 of these 156 cases). The witness again skips candidates within
off_route_travel_mm of a parked route track, and each step counts at most what the robot can
move in one frame period (4 of these failed with the first fix alone).

Geometry of test_tree_localizers.py: route along +x, junction at s = 50, the branch not taken
(edge 7) at 30 deg; 0.2 mm/px, 15 frames/s, robot at 8 mm/s. Limit (docs/trees.md): a route
object really moving more than 2 mm one way within 1 s (e.g. +-1.25 mm breathing at 0.3 Hz is
2.0 mm), or static blobs lit in sequence ~1 mm apart, is motion to the witness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.tree.test_tree_localizer_review17c import branch_pt
from tests.tree.test_tree_localizers import along, make, route_twin
from vistad.types import Detection

FPS = 15.0
KINDS = ["milestone", "kalman"]
T_LATCH = 38   # the latch's frame: along(30, 50) has 38 frames


def _run(kind, objs, seed, sigma_px, n_after=300):
    """``objs(i, rng)`` -> the route objects [(s_mm, confidence)] seen at frame i. The robot drives
    30 -> 50 on the route among them (the clip captures the state), is seen once 4 mm into edge
    7, then never again. Returns the frame after the latch at which the flag was lost (None:
    held)."""
    loc, proj = make(kind, route_twin())
    rng = np.random.default_rng(seed)

    def det(p, conf):
        u, v = proj.project(np.asarray(p, dtype=float))
        return Detection(float(u + rng.normal(0, sigma_px)), float(v + rng.normal(0, sigma_px)), conf)

    k = 0
    for x in along(30.0, 50.0):
        loc.update(k, k / FPS, [det((s, 0, 0), c) for s, c in objs(k, rng)] + [det((x, 0, 0), 0.9)]); k += 1
    st = loc.update(k, k / FPS, [det((s, 0, 0), c) for s, c in objs(k, rng)] + [det(branch_pt(4.0), 0.9)]); k += 1
    assert st.off_route, "precondition: the wrong turn is flagged"
    for i in range(n_after):
        st = loc.update(k, k / FPS, [det((s, 0, 0), c) for s, c in objs(k, rng)]); k += 1
        if loc.stats["off_route_withdrawn"] or not st.off_route:
            return i, dict(loc.stats)
    return None, dict(loc.stats)


def _check(kind, objs, seed, sigma):
    lost, stats = _run(kind, objs, seed, sigma)
    assert lost is None, f"real wrong turn un-flagged {lost} frames after the latch (withdrawn = {stats['off_route_withdrawn']})"


def breathing(c, amp, hz, phase=0.0):
    return lambda i, rng: [(c + amp * math.sin(2 * math.pi * hz * i / FPS + phase), 0.95)]


def clip_plus(c, d, every=1):
    """A clip at c every frame and a static route object at c + d, after the latch seen every
    ``every`` frames."""
    def f(i, rng):
        out = [(c, 0.95)]
        if i <= T_LATCH or (i - T_LATCH - 1) % every == 0:
            out.append((c + d, 0.7))
        return out
    return f


def split(c, half):
    """The clip's detection split in two, +-half, every frame after the latch."""
    return lambda i, rng: [(c - half, 0.95), (c + half, 0.9)] if i > T_LATCH else [(c, 0.95)]


def breathing_plus_static(c, amp, hz, d):
    b = breathing(c, amp, hz)
    return lambda i, rng: b(i, rng) + [(c + d, 0.7)]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("c,d", [(42.0, -1.8), (42.0, -1.5), (41.0, 1.8)])
@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_two_static_route_objects_1_5_to_1_8_mm_apart(kind, c, d, sigma, seed):
    _check(kind, clip_plus(c, d), seed, sigma)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("c", [41.0, 42.0])
@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_a_split_clip(kind, c, sigma, seed):
    _check(kind, split(c, 1.0), seed, sigma)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("amp,hz,ph", [(1.0, 0.3, math.pi), (1.25, 0.25, 1.5 * math.pi), (1.25, 0.3, 0.0),
                                       (1.5, 0.25, 0.5 * math.pi), (1.5, 0.3, 0.0)])
@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_a_breathing_clip(kind, amp, hz, ph, sigma, seed):
    _check(kind, breathing(42.0, amp, hz, ph), seed, sigma)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("d", [1.5, -1.5])
@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_a_breathing_clip_beside_a_static_object(kind, d, sigma, seed):
    _check(kind, breathing_plus_static(42.0, 1.0, 0.25, d), seed, sigma)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_a_clip_beside_an_object_seen_every_third_frame(kind, sigma, seed):
    _check(kind, clip_plus(41.0, 1.8, every=3), seed, sigma)
