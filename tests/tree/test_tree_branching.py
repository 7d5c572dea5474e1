"""Branch choice physics of the simulated bench at a junction (vistad/sim/branching.py) and the
world on a tree phantom: the robot takes the branch the field's rotation axis points into."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.sim.branching import BranchedPath, choice_probabilities
from vistad.sim.phantoms import get_tree_phantom
from vistad.sim.world import World, WorldOptions

from .conftest import curve_distance_mm


def test_probabilities_follow_the_field():
    heading = (1.0, 0.0, 0.0)
    a, b = (np.cos(0.6), np.sin(0.6), 0.0), (np.cos(0.5), -np.sin(0.5), 0.0)
    assert choice_probabilities(a, heading, [a, b])[0] > 0.95
    assert choice_probabilities(b, heading, [a, b])[1] > 0.95
    # no re-aiming (the field along the parent) or no field: a coin flip, wrong turns happen
    p = choice_probabilities(heading, heading, [a, b])
    assert 0.2 < p[0] < 0.8
    assert np.allclose(choice_probabilities(None, heading, [a, b]), p)


def test_path_switches_at_the_junction_with_s_continuous():
    tree = get_tree_phantom("tree")
    path = BranchedPath(tree, seed=0)
    s_j, name = path.junctions_ahead()[0]
    assert name == "J1" and s_j == pytest.approx(45.0, abs=1e-6)
    before = path.phantom.point_at(s_j - 1.0)
    t_a = tree.branch("A").phantom().tangent_at(0.0)
    path.cross(s_j - 0.01, s_j + 0.01, t_a, path.phantom.tangent_at(s_j - 0.5))
    assert path.leaf == "E_A" and path.choices[0]["branch"] == "A"
    np.testing.assert_allclose(path.phantom.point_at(s_j - 1.0), before, atol=1e-6)
    # backward through the junction: nothing to choose
    assert not path.cross(s_j + 0.01, s_j - 0.01, None, (1.0, 0.0, 0.0)) and len(path.choices) == 1


def _drive(target: str | None, seed: int) -> World:
    tree = get_tree_phantom("tree")
    j1 = tree.nodes_mm["J1"]
    aim = tree.branch(target).phantom().tangent_at(0.0) if target else tree.branch("T").phantom().tangent_at(45.0)
    w = World(WorldOptions(phantom="tree", start_s_mm=40.0, seed=seed, stall_rate_per_min=0.0))
    # axial placement: magnet on the aimed line behind the junction, spinning about it, so the
    # field at the robot rotates about (about) that line
    w.set_magnet(0.0, tuple(j1 - 90.0 * aim), tuple(aim))
    w.set_rotor(0.0, 5.0, 1, True)
    w.advance_to(6.0)
    return w


@pytest.mark.parametrize("branch", ["A", "B"])
def test_world_takes_the_aimed_branch(branch):
    tree = get_tree_phantom("tree")
    w = _drive(branch, seed=1)
    assert [c["branch"] for c in w.branching.choices[:1]] == [branch]
    st = w.robot_state(6.0)
    assert st.s_mm > 50.0  # past the junction, into the branch
    assert curve_distance_mm(tree.branch(branch).phantom(), np.array([st.position_mm]))[0] < 0.05


def test_without_re_aiming_wrong_turns_happen():
    taken = {_drive(None, seed=k).branching.choices[0]["branch"] for k in range(8)}
    assert taken == {"A", "B"}
