"""Twins, contexts and synthetic NavState streams for the actuation tests."""

from __future__ import annotations

import numpy as np

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.protocols import PluginContext
from vistad.sim.phantoms import get_phantom
from vistad.twin.magnet import spin_axis_for
from vistad.twin.model import ActuatorMilestone, Twin, milestone_tangents
from vistad.types import Fault, MagnetCommand, NavState, as_vec3

STANDOFF = np.array([0.0, 0.0, 90.0])


def make_twin(phantom: str = "helix", spacing_mm: float = 5.0, actuators: bool = True) -> Twin:
    """A twin straight from an analytic phantom: milestones every ``spacing_mm`` of arc length,
    magnet 90 mm along +z of each milestone, spinning so the field there rotates about t_i."""
    c = get_phantom(phantom).sample(0.5)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    ms = np.arange(0.0, s[-1] + 1e-9, spacing_mm)
    m = np.stack([np.interp(ms, s, c[:, k]) for k in range(3)], axis=1)
    t = milestone_tangents(m)
    acts = tuple(ActuatorMilestone(mi + STANDOFF, spin_axis_for(-STANDOFF, ti), ti, 1) for mi, ti in zip(m, t)) if actuators else ()
    return Twin(centerline_mm=c, milestones_mm=m, milestone_s_mm=ms, tangents=t, spacing_mm=spacing_mm, actuator_milestones=acts)


def make_ctx(twin: Twin | None) -> tuple[PluginContext, list[Fault]]:
    faults: list[Fault] = []
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=faults.append, twin=twin), faults


class Feed:
    """Synthetic navigation states on a twin; each call advances seq by 1 and t by 1/fps."""

    def __init__(self, twin: Twin, fps: float = 30.0) -> None:
        self.twin = twin
        self.fps = fps
        self.seq = 0
        self.t = 0.0

    def at(self, s_mm: float, milestone: int | None = -1, **kw) -> NavState:
        self.seq += 1
        self.t += 1.0 / self.fps
        i = self.twin.milestone_of_s(s_mm) if milestone == -1 else milestone
        return NavState(self.seq, self.t, i, float(s_mm), as_vec3(self.twin.point_at(s_mm)),
                        as_vec3(self.twin.tangent_at(s_mm)), confidence=0.9, **kw)

    def s_of(self, milestone: int) -> float:
        return float(self.twin.milestone_s_mm[milestone])


def run_closed_loop(act, feed: Feed, speed_mm_s: float = 8.2, t_max_s: float = 200.0, s0_mm: float = 0.0,
                    stuck=lambda t, s: False) -> tuple[list[MagnetCommand], float]:
    """Start ``act`` with the robot at ``s0_mm`` and move the robot along sense at ``speed_mm_s``
    while the last command rotates (unless ``stuck(t, s)``). Returns (commands, final s)."""
    s = s0_mm
    st = feed.at(s)
    cmds = [c for c in [act.request("start", st, st.t)] if c is not None]
    L = feed.twin.length_mm
    while not act.done and feed.t < t_max_s:
        last = act.last_command
        if last is not None and last.rotating and not stuck(feed.t, s):
            s = min(L, max(0.0, s + int(last.sense) * speed_mm_s / feed.fps))
        st = feed.at(s)
        c = act.on_state(st, st.t)
        if c is not None:
            cmds.append(c)
    return cmds, s
