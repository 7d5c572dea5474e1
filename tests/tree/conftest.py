"""Shared fixtures for the vessel-tree tests: the tree phantom's mesh and its twin, built once
through the CLI as a user would (``vistad twin build tree.stl -o twin.json``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vistad.sim.phantoms import get_tree_phantom


def curve_distance_mm(curve_phantom, points_mm: np.ndarray) -> np.ndarray:
    """Distance from each point to a phantom's analytic curve (dense 5 um sampling)."""
    s = np.linspace(0.0, curve_phantom.length_mm, int(curve_phantom.length_mm / 0.005) + 1)
    d, _ = cKDTree(curve_phantom.point_at(s)).query(points_mm)
    return d


@pytest.fixture(scope="session")
def tree():
    return get_tree_phantom("tree")


@pytest.fixture(scope="session")
def tree_stl(tree, tmp_path_factory):
    path = tmp_path_factory.mktemp("tree") / "tree.stl"
    tree.mesh().export(path)
    return path


@pytest.fixture(scope="session")
def tree_twin_path(tree_stl, tmp_path_factory):
    from vistad.cli import main

    out = tmp_path_factory.mktemp("tree_twin") / "twin.json"
    assert main(["twin", "build", str(tree_stl), "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def tree_twin(tree_twin_path):
    from vistad.twin.model import Twin

    return Twin.load(tree_twin_path)
