"""The continuous re-aiming baseline, and how many more arm movements it costs than rotation."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.plugins.actuation.continuous import ContinuousActuation
from vistad.plugins.actuation.rotation import RotationActuation
from vistad.twin.magnet import field_rotation_axis

from .helpers import STANDOFF, Feed, make_ctx, make_twin, run_closed_loop


@pytest.fixture(scope="module")
def helix():
    return make_twin("helix", 5.0)


def build(cls, twin, **opts):
    ctx, _ = make_ctx(twin)
    return cls(cls.Options(**opts), ctx)


def test_every_fresh_state_reaims_at_the_robot(helix):
    act = build(ContinuousActuation, helix)
    feed = Feed(helix)
    act.request("start", feed.at(0.0), feed.t)
    s = 0.0
    for k in range(60):
        s += 0.3
        st = feed.at(s)
        c = act.on_state(st, st.t)
        assert c is not None and c.rotating and c.arm_move and c.frame_seq == st.seq
        assert c.reason in ("reaim", "milestone") and c.milestone == st.milestone
        np.testing.assert_allclose(c.position_mm, np.asarray(st.position_mm) + STANDOFF, atol=1e-9)
        np.testing.assert_allclose(c.field_axis, st.tangent, atol=1e-12)
        rel = np.asarray(st.position_mm) - np.asarray(c.position_mm)
        np.testing.assert_allclose(c.motor_sign * field_rotation_axis(rel, np.asarray(c.spin_axis)),
                                   np.asarray(st.tangent) / np.linalg.norm(st.tangent), atol=1e-9)
    assert act.arm_movements == 61
    # stale states make no command
    assert act.on_state(feed.at(s, stale_age_s=5.0), feed.t) is None


def test_deadband_holds_the_pose():
    straight = make_twin("straight", 5.0)    # no curvature: only the position changes
    act = build(ContinuousActuation, straight)
    feed = Feed(straight)
    first = act.request("start", feed.at(10.0), feed.t)
    moves = act.arm_movements
    # 0.04 mm steps: inside the 0.1 mm deadband of the HELD pose until they add up to 0.12
    out = [act.on_state(feed.at(10.0 + 0.04 * k), feed.t) for k in range(1, 5)]
    assert [c.arm_move for c in out] == [False, False, True, False]
    assert out[0].position_mm == first.position_mm == out[1].position_mm
    assert act.arm_movements == moves + 1


def test_continuous_moves_the_arm_at_least_10x_more_than_rotation(helix):
    """Forward pass on the helical phantom, continuous fluoroscopy (30 fps), 8.2 mm/s."""
    rot = build(RotationActuation, helix, return_to_start=False)
    cont = build(ContinuousActuation, helix, return_to_start=False)
    rot_cmds, _ = run_closed_loop(rot, Feed(helix, fps=30.0))
    cont_cmds, _ = run_closed_loop(cont, Feed(helix, fps=30.0))
    assert rot.done and cont.done                     # equal success: both reach the end
    assert rot.arm_movements == helix.n_milestones - 1
    assert cont.arm_movements >= 10 * rot.arm_movements
    assert cont.arm_movements == sum(c.arm_move for c in cont_cmds)
    assert len(cont_cmds) > 10 * len(rot_cmds)
