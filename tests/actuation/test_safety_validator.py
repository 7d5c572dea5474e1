"""The command safety validator (vistad/safety.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vistad.errors import SafetyError
from vistad.plugins.actuation.margin import MarginActuation
from vistad.safety import CommandValidator, SafetyOptions
from vistad.twin.magnet import spin_axis_for
from vistad.types import MagnetCommand, NavState, Sense, as_vec3

from .helpers import Feed, make_ctx, make_twin, run_closed_loop

ROBOT = np.array([10.0, 20.0, 0.0])
TANGENT = np.array([1.0, 0.0, 0.0])


def state_at(robot=ROBOT, seq=1) -> NavState:
    return NavState(seq, 0.1 * seq, 2, 10.0, as_vec3(robot), as_vec3(TANGENT), confidence=0.9)


def command(robot=ROBOT, offset=(0.0, 0.0, 90.0), seq=1, **kw) -> MagnetCommand:
    magnet = np.asarray(robot) + np.asarray(offset)
    spin = spin_axis_for(np.asarray(robot) - magnet, TANGENT)
    base = dict(seq=seq, t_issued=0.1 * seq, frame_seq=seq, milestone=2, position_mm=as_vec3(magnet),
                spin_axis=as_vec3(spin), field_axis=as_vec3(TANGENT), sense=Sense.FORWARD,
                frequency_hz=5.0, rotating=True)
    base.update(kw)
    return MagnetCommand(**base)


def test_normal_command_passes_and_counts():
    v = CommandValidator(SafetyOptions())
    v.validate(command(), state_at())
    v.validate(command(robot=ROBOT + [5.0, 0, 0], seq=2), state_at(ROBOT + [5.0, 0, 0], 2))
    assert v.stats() == {"accepted": 2, "rejected": 0}


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(position_mm=(float("nan"), 0.0, 90.0)), "position_mm .* not finite"),
        (dict(spin_axis=(0.0, float("inf"), 0.0)), "spin_axis .* not finite"),
        (dict(frequency_hz=float("nan")), "frequency_hz .* not finite"),
        (dict(field_axis=(2.0, 0.0, 0.0)), "field_axis .* not a unit vector"),
        (dict(frequency_hz=35.0), "frequency 35 Hz outside 0..20 Hz"),
        (dict(frequency_hz=-1.0), "frequency -1 Hz outside"),
        (dict(motor_sign=-1), "field at the robot would rotate 180.0 deg away"),
    ],
)
def test_bad_commands_raise(change, match):
    v = CommandValidator(SafetyOptions())
    with pytest.raises(SafetyError, match=match):
        v.validate(dataclasses.replace(command(), **change), state_at())
    assert v.stats()["rejected"] == 1


def test_outside_workspace_box():
    v = CommandValidator(SafetyOptions(workspace_min_mm=(-50.0, -50.0, -50.0), workspace_max_mm=(50.0, 50.0, 80.0)))
    with pytest.raises(SafetyError, match=r"outside the workspace box \[-50.0, -50.0, -50.0\]..\[50.0, 50.0, 80.0\]"):
        v.validate(command(), state_at())      # magnet at z = 90


@pytest.mark.parametrize("offset, d", [((0.0, 0.0, 40.0), 40.0), ((0.0, 0.0, 150.0), 150.0)])
def test_distance_outside_band(offset, d):
    v = CommandValidator(SafetyOptions(min_distance_mm=60.0, max_distance_mm=120.0))
    with pytest.raises(SafetyError, match=f"distance {d:.1f} mm outside 60..120 mm"):
        v.validate(command(offset=offset), state_at())
    v.validate(command(offset=offset), None)   # without a robot position the band cannot be checked


def test_huge_jump_and_large_turn_raise_and_do_not_become_the_reference():
    v = CommandValidator(SafetyOptions())
    v.validate(command(), state_at())
    far = ROBOT + [100.0, 0.0, 0.0]
    with pytest.raises(SafetyError, match=r"jumps 100.0 mm from the previous target \(command 1\); limit 60 mm"):
        v.validate(command(robot=far, seq=2), state_at(far, 2))
    # a flipped spin axis with the motor reversed drives the same field, but is a half turn of the arm
    c = command(seq=3)
    flipped = dataclasses.replace(c, spin_axis=as_vec3(-np.asarray(c.spin_axis)), motor_sign=-1)
    with pytest.raises(SafetyError, match=r"spin axis turns 180.0 deg"):
        v.validate(flipped, state_at(seq=3))
    v.validate(command(robot=ROBOT + [30.0, 0, 0], seq=4), state_at(ROBOT + [30.0, 0, 0], 4))
    assert v.stats() == {"accepted": 2, "rejected": 2}
    v.reset()
    v.validate(command(robot=far, seq=5), state_at(far, 5))


def test_options_are_checked():
    with pytest.raises(ValueError, match="workspace_min_mm"):
        SafetyOptions(workspace_min_mm=(0.0, 0.0, 0.0), workspace_max_mm=(10.0, -1.0, 10.0))
    with pytest.raises(ValueError, match="min_distance_mm"):
        SafetyOptions(min_distance_mm=130.0)


def test_every_margin_command_of_a_stalling_run_passes():
    """Commands from a real closed-loop run (stall shifts included) pass with a twin-sized box."""
    twin = make_twin("helix", 5.0)
    ctx, faults = make_ctx(twin)
    act = MarginActuation(MarginActuation.Options(), ctx)
    feed = Feed(twin)
    states: dict[int, NavState] = {}
    orig_at = feed.at

    def at(s_mm, **kw):
        st = orig_at(s_mm, **kw)
        states[st.seq] = st
        return st

    feed.at = at
    # stuck for 3 s at s = 100 mm on the way out: one shift, then progress
    cmds, _ = run_closed_loop(act, feed, stuck=lambda t, s: 100.0 <= s and 13.0 <= t < 16.0)
    assert act.done and act.stats()["margin_shifts"] >= 1 and faults == []
    v = CommandValidator(SafetyOptions().around_twin(twin))
    for c in cmds:
        v.validate(c, states[c.frame_seq])
    assert v.stats()["accepted"] == len(cmds)
