"""The planner's arm-path check with a free twist (issue #16, item 7): the IK turns about the
magnet's own axis, as the fri output does, so a magnet mounted across the flange (the flow and
sinusoid cells) lands on a far pose instead of swinging off it with the twist."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vistad.cell.options import DEFAULT_START_Q_DEG
from vistad.config import load_config
from vistad.io.transforms import pose_from_config
from vistad.twin.model import Twin
from vistad.twin.plan import Plan, _Tracker

REPO = Path(__file__).resolve().parents[2]


def test_the_free_twist_tracker_reaches_every_flow_pose_with_the_magnet_across_the_flange():
    cfg = load_config(REPO / "etc/examples/flow.toml")
    fri = next(s for s in cfg.outputs if s.name == "fri").options
    M_bt = np.asarray(pose_from_config(fri.base_from_twin, "x").matrix)
    M_fm = np.asarray(pose_from_config(fri.flange_to_magnet, "x").matrix)
    assert np.linalg.norm(M_fm[:2, 3]) < 1e-9 and abs(M_fm[2, 3]) > 50.0 and abs(M_fm[2, 2]) < 1e-9   # off the free axis
    twin = Twin.load(REPO / "etc/phantoms/flow/twin.json")
    plan = Plan.load(REPO / "etc/phantoms/flow/plan.json", twin=twin)
    tr = _Tracker(M_bt, M_fm, np.radians(DEFAULT_START_Q_DEG), np.radians(10.0), free_twist=True)
    for j, p in enumerate(plan.poses):
        q = tr.move(p.position_mm, p.spin_axis, commit=True)
        assert q is not None, f"pose {j} not reached (the magnet swings with the twist about the flange axis)"
