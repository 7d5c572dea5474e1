"""The comparison baseline the paper warns against: re-aim the magnet on every frame.

Every fresh, initialized navigation state yields a new command: the magnet at the robot's
current position plus milestone i's magnet offset (actuator milestone minus milestone, twin
frame), spinning so that the field at the robot rotates about the LOCAL tangent at s (not the
held t_i). Goals, legs, pause/resume/reverse/stop and the done rule are the shared ones.

This is a real, usable strategy, kept to measure what event-driven actuation buys: small axis
changes can need large arm motions, and on the paper's bench continuous re-aiming tripped the
arm controller's safety limits. The arm-movement count uses the same deadband as the other
strategies (a change of more than 0.1 mm or 0.1 deg is a movement), so on a forward pass it
moves about ``fps * spacing_mm / speed_mm_s`` times as often as ``rotation`` (about 18x at
30 fps, 5 mm milestones and 8.2 mm/s). Use ``rotation`` or ``margin`` for navigation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vistad.hookspecs import hookimpl
from vistad.plugins.actuation.base import ActuationOptions, EventActuation, Target, aimed_target
from vistad.types import MagnetCommand, NavState, Sense


class ContinuousActuation(EventActuation):
    """Baseline: a new magnet target at the exact robot position on every fresh state."""

    name = "continuous"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options(ActuationOptions):
        """The ``[actuation.continuous]`` table: the shared actuation options."""

    @classmethod
    def commanded_poses(cls, options: "ContinuousActuation.Options", twin: Any, config: Any) -> list:
        """The re-aimed poses at each milestone and at the midpoints to its neighbours (the
        robot anywhere in the cell gets milestone i's offset), both senses."""
        from vistad.plugins.actuation.base import EventActuation
        from vistad.protocols import CommandedPose

        base = EventActuation.commanded_poses(options, twin, config)
        fwd = [p for p in base if p.leg == "forward"]
        ms = np.asarray(twin.milestones_mm, dtype=float)
        s = np.asarray(twin.milestone_s_mm, dtype=float)
        out = []
        for leg, order in (("forward", range(len(fwd))), ("return", range(len(fwd) - 1, -1, -1))):
            for i in order:
                p = fwd[i]
                off = np.asarray(p.magnet_mm, dtype=float) - ms[i]
                for j in (i - 1, i, i + 1) if leg == "forward" else (i + 1, i, i - 1):
                    if not 0 <= j < len(fwd):
                        continue
                    robot = ms[i] if j == i else 0.5 * (ms[i] + ms[j])
                    t = aimed_target(robot, robot + off, np.asarray(twin.tangents[i], dtype=float), like_spin_axis=p.spin_axis)
                    out.append(CommandedPose(f"m{i} {leg[:3]} @{'mid' if j != i else 'ms'}{'' if j == i else j}", i,
                                             float(s[i] if j == i else 0.5 * (s[i] + s[j])), leg, "milestone",
                                             t.position_mm, t.spin_axis, robot))
        return out

    def __init__(self, options: "ContinuousActuation.Options", ctx) -> None:
        super().__init__(options, ctx)
        # Magnet position relative to its milestone, per milestone (twin frame, mm).
        self._offsets = [t.position_mm - np.asarray(m, dtype=float) for t, m in zip(self._targets, self.twin.milestones_mm)]

    def _pose(self, milestone: int, state: NavState, sense: Sense) -> Target:
        robot = np.asarray(state.position_mm, dtype=float)
        tangent = np.asarray(state.tangent, dtype=float)
        tangent = tangent / np.linalg.norm(tangent)
        return aimed_target(robot, robot + self._offsets[milestone], tangent,
                            like_spin_axis=self._targets[milestone].spin_axis)

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if self._milestone is None:
            return self._begin(state, now, "start")
        if state.milestone != self._milestone:
            return self._milestone_event(state, now, "milestone")
        return self._drive(state, now, "reaim")


@hookimpl
def vistad_register_actuations():
    return [ContinuousActuation]
