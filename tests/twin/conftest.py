"""Shared fixtures for the twin tests: golden phantom meshes and centerlines, built once."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vistad.sim.phantoms import Phantom, get_phantom, tube_mesh

GOLDEN = ("straight", "arc", "helix", "s_bend_smooth")


def _s_bend_smooth(u: np.ndarray, r: float = 6.0) -> np.ndarray:
    """The S-bend as described: 20 mm straight, 90 deg left and 90 deg right bends of radius 6 mm,
    20 mm straight, tangent-continuous. (vistad.sim.phantoms' ``s_bend`` leaves its last straight
    along +y, a 90 deg kink after the second bend; this one continues along +x.)"""
    seg = np.array([20.0, r * np.pi / 2, r * np.pi / 2, 20.0])
    e = np.cumsum(seg)
    s = np.asarray(u) * seg.sum()
    out = np.zeros((len(s), 3))
    a1 = np.clip((s - e[0]) / r, 0.0, np.pi / 2)
    a2 = np.clip((s - e[1]) / r, 0.0, np.pi / 2)
    out[:, 0] = np.where(s <= e[0], s, np.where(s <= e[1], 20 + r * np.sin(a1),
                         np.where(s <= e[2], 20 + 2 * r - r * np.cos(a2), 20 + 2 * r + (s - e[2]))))
    out[:, 1] = np.where(s <= e[0], 0.0, np.where(s <= e[1], r * (1 - np.cos(a1)),
                         np.where(s <= e[2], r + r * np.sin(a2), 2 * r)))
    return out


S_BEND_SMOOTH = Phantom("s_bend_smooth", _s_bend_smooth, description="tangent-continuous S-bend, two 6 mm bends")


def phantom(name: str) -> Phantom:
    return S_BEND_SMOOTH if name == "s_bend_smooth" else get_phantom(name)


def curve_distance_mm(phantom, points_mm: np.ndarray) -> np.ndarray:
    """Distance from each point to the phantom's analytic curve (dense 5 um sampling)."""
    s = np.linspace(0.0, phantom.length_mm, int(phantom.length_mm / 0.005) + 1)
    d, _ = cKDTree(phantom.point_at(s)).query(points_mm)
    return d


@pytest.fixture(scope="session")
def golden_centerlines():
    """Phantom name -> (phantom, Centerline) at the default pitch, computed lazily once."""
    from vistad.twin.centerline import centerline_from_mesh

    cache: dict[str, tuple] = {}

    def get(name: str):
        if name not in cache:
            ph = phantom(name)
            cache[name] = (ph, centerline_from_mesh(ph.mesh(), source=name))
        return cache[name]

    return get


@pytest.fixture(scope="session")
def helix_stl(tmp_path_factory):
    path = tmp_path_factory.mktemp("helix") / "helix.stl"
    get_phantom("helix").mesh().export(path)
    return path


@pytest.fixture(scope="session")
def arc_stl(tmp_path_factory):
    path = tmp_path_factory.mktemp("arc") / "arc.stl"
    get_phantom("arc").mesh().export(path)
    return path


def y_mesh():
    """A Y: a 60 mm straight tube along x and a 42 mm arm leaving it at 45 deg from (25, 0, 0).

    The two closed tubes overlap (concatenated, not booleaned); voxelization unites them.
    Ends: E0 = (0, 0, 0), E1 = (60, 0, 0), E2 = (55, 30, 0).
    """
    import trimesh

    a = np.linspace([0.0, 0.0, 0.0], [60.0, 0.0, 0.0], 121)
    b = np.linspace([25.0, 0.0, 0.0], [55.0, 30.0, 0.0], 85)
    return trimesh.util.concatenate([tube_mesh(a, 1.05), tube_mesh(b, 1.05)])
