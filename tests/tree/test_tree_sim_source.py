"""The simulated C-arm on a vessel tree (bench mode): the scene frames the whole tree, and the
robot is drawn on the path the world is on, also after the world switched paths at a junction
(a wrong turn is imaged in the branch the robot took)."""

from __future__ import annotations

import asyncio

import numpy as np

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.sources.sim_carm import RobotOnPath, SimCArmSource
from vistad.protocols import PluginContext
from vistad.sim.carm import default_carm_for
from vistad.sim.phantoms import get_tree_phantom

SIZE = (512, 512)   # 0.4 mm/px over the tree's ~110 x 35 mm


class SwitchingWorld:
    """A stand-in for sim.world.World: the robot runs 4 mm/s along the path to E_A, and from
    ``switch_at_s`` (past J1) the world is on the path to E_C instead (it took B)."""

    def __init__(self, tree, switch_at_s: float) -> None:
        self.tree = tree
        self.branching = type("B", (), {"tree": tree})()
        self._paths = {leaf: tree.path_phantom(leaf) for leaf in ("E_A", "E_C")}
        self.phantom = self._paths["E_A"]
        self.switch_at_s = switch_at_s
        self.done = False
        self.t0: float | None = None

    def advance_to(self, t: float) -> float:
        self.t0 = t if self.t0 is None else self.t0
        s = 30.0 + 4.0 * (t - self.t0) * 15.0   # 4 mm per frame at 15 fps
        if s >= self.switch_at_s:
            self.phantom = self._paths["E_C"]
        return s


def test_tree_scene_frames_every_branch():
    tree = get_tree_phantom("tree")
    proj = default_carm_for(tree.scene_phantom(), SIZE)
    for name, p in tree.nodes_mm.items():
        u, v = proj.project(p)
        assert 20 <= u <= SIZE[0] - 20 and 20 <= v <= SIZE[1] - 20, name
    # the scene polyline runs along the tree only (out and back): every point is on a branch
    pts = tree.scene_phantom().sample(0.5)
    dense = np.vstack([b.phantom().sample(0.05) for b in tree.branches])
    from scipy.spatial import cKDTree

    assert float(cKDTree(dense).query(pts)[0].max()) < 0.05


def test_robot_is_drawn_on_the_worlds_current_path_after_a_switch():
    tree = get_tree_phantom("tree")
    world = SwitchingWorld(tree, switch_at_s=50.0)
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, shared={"sim.world": world})
    src = SimCArmSource(SimCArmSource.Options(trajectory="bench", pace="fast", fps=15.0, max_frames=8, image_size=SIZE,
                                              render_thread=False, seed=2), ctx)

    async def collect():
        out = []
        async for f in src.frames():
            out.append(f)
        await src.close()
        return out

    frames = asyncio.new_event_loop().run_until_complete(collect())
    assert isinstance(src.renderer.phantom, RobotOnPath)
    path_a, path_c = tree.path_phantom("E_A"), tree.path_phantom("E_C")
    s_j = tree.branch("T").phantom().length_mm
    switched = 0
    for f in frames:
        s = f.truth["s_mm"]
        want = (path_c if s >= 50.0 else path_a).point_at(s)
        assert np.allclose(f.truth["position_mm"], want, atol=1e-3), (s, f.truth["position_mm"], want)
        if s >= 50.0:
            switched += 1
            # past the fork the two paths are apart: the robot is drawn in B, not in A
            assert np.linalg.norm(path_a.point_at(s) - want) > 2.0 and s > s_j
            u, v = (int(round(x)) for x in f.truth["pixel"])
            assert float(f.image[v - 1:v + 2, u - 1:u + 2].mean()) < float(np.median(f.image)) - 20   # radiopaque, dark
    assert switched >= 3
