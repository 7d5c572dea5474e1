"""The closed loop on the branched bench (etc/examples/tree.toml) in virtual time: the full
daemon (sim C-arm, blob detector, milestone localizer on the route twin, margin actuation, FRI
over loopback, the physics world choosing branches at junctions). bench/tree.py runs the whole
matrix (every leaf x 10 seeds); these are its CI-sized cases.

* Without aiming before the junction (``junction_aim_mm = 0``) the robot takes wrong turns on
  this seed (the physics, not the test, decides): each one is flagged, the reverse policy backs
  the robot out and retries, and the robot reaches its leaf; no command comes from an off-route
  state except the reverse manoeuvre.
* With aiming (the default) the robot takes the route's branches and reaches its leaf.
"""

from __future__ import annotations

import pytest

from tests.tree.closed_loop import run_one


def _check(r: dict) -> None:
    assert r["reached"], r
    assert r["commands_from_off_route"] == 0, r
    assert r["flagged"] >= r["wrong_turns"], r          # every wrong turn flagged
    assert r["reverses"] == r["flagged"] and r["recovered"] == r["reverses"], r   # and recovered
    assert r["reverse_commands"] == r["reverses"], r


def test_wrong_turns_are_flagged_reversed_and_retried_until_the_leaf():
    r = run_one(3, seed=1, aim_mm=0.0, retries=3, max_run_s=120.0)
    assert r["wrong_turns"] >= 1, r   # this seed takes B at least once with the axis left on the trunk
    _check(r)
    assert r["off_route_frames"] > 0 and r["choices"][-1] == "A"


@pytest.mark.slow
def test_aimed_at_the_taken_branch_the_robot_reaches_a_leaf_behind_two_junctions():
    r = run_one(5, seed=0, aim_mm=5.0, retries=3, max_run_s=200.0)
    _check(r)
    assert r["choices"] == ["B", "D"], r
