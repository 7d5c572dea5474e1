"""Shared helpers for the simulated-world tests: a perfect magnet follower."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.sim.world import World
from vistad.twin.magnet import spin_axis_for

UP = np.array([0.0, 0.0, 1.0])


def magnet_pose(
    world: World, t: float, *, lead_mm: float = 0.0, distance_mm: float = 90.0, axis: str = "tangent",
    tilt_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Magnet ``distance_mm`` above the robot (radial placement), ``lead_mm`` ahead along the
    tangent. ``axis="tangent"``: spin axis from spin_axis_for so the field turns about the
    tangent tilted by ``tilt_deg``; ``axis="vessel"``: spin axis along -tangent (Omega parallel
    to the vessel, the sense that turns the field about +t when the magnet is beside the robot)."""
    st = world.robot_state(t)
    p = np.array(st.position_mm)
    tan = np.array(st.tangent)
    n = UP - (UP @ tan) * tan
    n /= np.linalg.norm(n)
    m = p + lead_mm * tan + distance_mm * n
    if axis == "tangent":
        side = np.cross(n, tan)
        want = math.cos(math.radians(tilt_deg)) * tan + math.sin(math.radians(tilt_deg)) * side
        spin = spin_axis_for(p - m, want)
    elif axis == "vessel":
        spin = -tan
    else:
        raise ValueError(axis)
    return m, spin


def follow(world: World, t0: float, t1: float, dt: float = 0.01, **pose) -> float:
    """Keep the magnet on the robot (every ``dt``) from ``t0`` to ``t1``; returns s(t1)."""
    n = round((t1 - t0) / dt)
    for i in range(n):
        t = t0 + i * dt
        m, spin = magnet_pose(world, t, **pose)
        world.set_magnet(t, m, spin)
    return world.advance_to(t1)


@pytest.fixture
def quiet():
    """Options overrides for a deterministic, noise- and stall-free robot."""
    return {"noise_mm_s": 0.0, "stall_rate_per_min": 0.0}
