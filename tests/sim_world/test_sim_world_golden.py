"""The world's trajectory under a bench-like drive (a magnet report every 10 ms along a moving
path, the rotor on, reversed, off) matches the one recorded before the speed work
(golden_world_helix.json, written by the code of commit 5e500b8): optimizations of sim/world.py
and sim/field.py must keep results identical (same seed -> same trajectory)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from vistad.sim.world import World, WorldOptions

GOLDEN = Path(__file__).with_name("golden_world_helix.json")


def scenario() -> list[list[float]]:
    w = World(WorldOptions(phantom="helix", seed=5))
    out = []
    w.set_rotor(0.0, 5.0, 1)
    for k in range(1200):  # 12 s at the FRI's 100 Hz
        t = k * 0.01
        c = w.phantom.point_at(min(2.0 + 0.8 * t, w.length_mm))
        w.set_magnet(t, (float(c[0]), float(c[1]), float(c[2]) + 90.0), (0.0, math.cos(0.05 * t), math.sin(0.05 * t)))
        if k == 500:
            w.set_rotor(t, 5.0, -1)
        if k == 900:
            w.set_rotor(t, 0.0, 1)
        if k % 25 == 0:
            st = w.robot_state(t + 0.005)
            out.append([st.t, st.s_mm, st.v_mm_s, st.theta_deg, st.B_min_mT, st.F_parallel_mN, st.stalls])
    return out


def test_trajectory_matches_the_recorded_one():
    got, want = scenario(), json.loads(GOLDEN.read_text())
    assert len(got) == len(want) == 48
    assert want[-1][1] > 10.0  # the robot really moved: the comparison means something
    for g, w in zip(got, want):
        # bit-identical on the machine that recorded it; 1e-9 leaves room for another libm
        assert g == pytest.approx(w, rel=1e-9, abs=1e-12)
