"""Branch choice physics of the simulated bench at a junction (vistad/sim/branching.py) and the
world on a tree phantom: the robot takes the branch the field's rotation axis points into."""

from __future__ import annotations

from pathlib import Path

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


def test_branch_physics_comes_from_the_sim_config():
    """[sim] branch_alignment_weight / branch_temperature reach the world's branch choice (a
    variant of the physics is a config, not a code edit); the defaults are branching.py's."""
    from vistad.sim import branching

    w = World(WorldOptions(phantom="tree", branch_alignment_weight=0.25, branch_temperature=0.4))
    assert (w.branching.alignment_weight, w.branching.temperature) == (0.25, 0.4)
    w = World(WorldOptions(phantom="tree_v"))
    assert (w.branching.alignment_weight, w.branching.temperature) == (branching.ALIGNMENT_WEIGHT, branching.TEMPERATURE)
    # a softer, less field-driven choice makes wrong turns likely even with the axis on the taken branch
    heading = (1.0, 0.0, 0.0)
    a, b = (np.cos(0.6), np.sin(0.6), 0.0), (np.cos(0.5), -np.sin(0.5), 0.0)
    assert choice_probabilities(a, heading, [a, b])[1] < 0.01
    assert 0.2 < choice_probabilities(a, heading, [a, b], alignment_weight=0.3, temperature=0.2)[1] < 0.45


@pytest.mark.parametrize("key, value, words", [
    ("branch_temperature", "0", "[sim] branch_temperature = 0.0: must be >= 0.001"),
    ("branch_temperature", "nan", "[sim] branch_temperature = nan: expected a finite number"),
    ("branch_alignment_weight", "1.5", "[sim] branch_alignment_weight = 1.5: must be <= 1"),
    ("branch_alignment_weight", '"x"', "[sim] branch_alignment_weight = 'x': expected a number"),
])
def test_bad_branch_physics_is_one_error_line(tmp_path, capsys, key, value, words):
    from vistad.cli import main

    cfg = tmp_path / "tree.toml"
    src = (Path(__file__).resolve().parents[2] / "etc/examples/tree.toml").read_text()
    cfg.write_text(src.replace("../phantoms/tree/", str(Path(__file__).resolve().parents[2] / "etc/phantoms/tree") + "/")
                   .replace('phantom = "tree"\n', f'phantom = "tree"\n{key} = {value}\n'))
    assert main(["check-config", "-c", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vistad: error: {cfg}") and words in err[0], err


def test_held_out_tree_bench_files_match_the_phantom():
    """etc/phantoms/tree_v (python -m vistad.sim.bench_files etc/phantoms --phantom tree_v) is the
    twin of the held-out tree: its junctions and ends where the phantom has them."""
    from vistad.twin.model import Twin

    root = Path(__file__).resolve().parents[2]
    tw = Twin.load(root / "etc/phantoms/tree_v/twin.json")
    tree = get_tree_phantom("tree_v")
    nodes = tree.nodes_mm
    got = {n.kind: [] for n in tw.graph.nodes}
    for n in tw.graph.nodes:
        got[n.kind].append(np.asarray(n.position_mm, dtype=float))
    for kind, names in (("junction", tree.junctions), ("end", tree.ends)):
        assert len(got[kind]) == len(names)
        for name in names:
            assert min(float(np.linalg.norm(p - nodes[name])) for p in got[kind]) < 1.5, (kind, name)
