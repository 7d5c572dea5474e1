"""Event logic shared by the actuation strategies (``rotation``, ``margin``, ``continuous``).

An actuation strategy turns navigation states into :class:`~vistad.types.MagnetCommand`
targets. This module owns what every strategy has in common:

* **Phases.** ``idle`` -> ``active`` <-> ``paused`` -> ``done``; ``stopped`` from anywhere.
  Only ``start`` leaves ``idle``, ``done`` and ``stopped`` (a new start plans a fresh trip).
* **Legs.** The trip is a list of goal milestones visited in order: the last milestone, then
  (``return_to_start``) the first. The travel sense of a leg is fixed when it begins: FORWARD
  (toward increasing s) when its goal lies ahead of the robot's milestone, BACKWARD otherwise.
  A leg is reached when the robot's milestone equals its goal or has passed it in the leg's
  sense. When the last leg is reached the strategy is ``done`` and issues one last command that
  stops rotation (same pose, no arm movement).
* **Requests** (operator or supervisor): ``start``, ``pause`` (rotation off, same pose),
  ``resume`` (from paused; while active it re-issues the drive command, e.g. after a HOLD
  that held the outputs), ``reverse`` (head for the far end in the other direction; remaining legs are
  dropped), ``goal`` (a single leg to a given milestone index; refused with a warning when the
  index is invalid), ``stop`` (rotation off, then nothing more until a new start). While paused,
  ``reverse`` and ``goal`` change the plan and return no command: the change takes effect on
  ``resume``. Unknown or out-of-phase requests are refused with a logged warning and return None.
* **Commands.** Monotonic ``seq``, ``t_issued = now``, ``frame_seq`` of the state that caused
  it, a ``reason``. ``arm_move`` is true when the pose (magnet position or spin axis) differs
  from the previous command by more than the deadband (0.1 mm / 0.1 deg by default: the arm's
  repeatability); a command inside the deadband carries the previous pose exactly, so small
  changes cannot creep past the counter. ``arm_movements`` counts commands with ``arm_move``;
  the first command counts (the arm leaves its initial pose).
* **Fresh states only.** A state drives events only when it is initialized, its milestone is a
  valid index, its numbers are finite and ``stale_age_s <= max_state_age_s``. A stale state never
  produces a command; acting on staleness is the supervisor's job.

All positions are twin-frame millimetres; axes are unit vectors in the twin frame. ``field_axis``
is the axis the field AT THE ROBOT rotates about (the vessel tangent, direction of increasing s);
``sense`` gives the travel direction along it; ``motor_sign`` says how the motor must spin about
``spin_axis`` so that the field turns positively about ``field_axis``.

Subclasses supply the pose for a milestone (:meth:`EventActuation._pose`) and may override
:meth:`EventActuation._on_fresh_state` (what a fresh state triggers) and
:meth:`EventActuation._reset_progress` (called whenever driving (re)starts or changes sense).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import structlog

from vistad.errors import ConfigError
from vistad.safety import angle_deg
from vistad.twin.magnet import spin_axis_for
from vistad.twin.actuator import ActuatorOptions, actuator_milestones
from vistad.twin.model import ActuatorMilestone
from vistad.types import MagnetCommand, NavState, Sense, as_vec3, is_finite

if TYPE_CHECKING:
    from vistad.protocols import PluginContext

log = structlog.get_logger(__name__)

REQUESTS: tuple[str, ...] = ("start", "pause", "resume", "reverse", "goal", "stop")
_REQUEST_REASONS = frozenset(REQUESTS)


class Phase(enum.Enum):
    IDLE = "idle"
    ACTIVE = "active"
    PAUSED = "paused"
    DONE = "done"
    STOPPED = "stopped"


@dataclass(frozen=True)
class Target:
    """A magnet pose plus how it spins (twin frame): what a command asks of arm and rotor."""

    position_mm: np.ndarray
    spin_axis: np.ndarray
    field_axis: np.ndarray
    motor_sign: int = 1
    margin_mm: float = 0.0

    @classmethod
    def of_command(cls, cmd: MagnetCommand) -> "Target":
        return cls(np.asarray(cmd.position_mm), np.asarray(cmd.spin_axis), np.asarray(cmd.field_axis),
                   cmd.motor_sign, cmd.margin_mm)

    @classmethod
    def of_milestone(cls, a: ActuatorMilestone) -> "Target":
        return cls(np.asarray(a.position_mm, dtype=float), np.asarray(a.spin_axis, dtype=float),
                   np.asarray(a.field_axis, dtype=float), int(a.motor_sign))


def aimed_target(robot_mm: np.ndarray, magnet_mm: np.ndarray, field_axis: np.ndarray,
                 like_spin_axis: np.ndarray | None = None, margin_mm: float = 0.0) -> Target:
    """The spin that makes the field at ``robot_mm`` rotate about ``field_axis`` with the magnet
    at ``magnet_mm`` (Mahoney-Abbott, :func:`vistad.twin.magnet.spin_axis_for`).

    The motor axis as a line is what the arm must realize; its sign is free (the rotor can spin
    either way). When ``like_spin_axis`` is given the axis is flipped to lie on its side, with
    ``motor_sign = -1``, so that a small change of pose never asks the arm for a half turn.
    """
    spin = spin_axis_for(np.asarray(robot_mm, dtype=float) - magnet_mm, field_axis)
    sign = 1
    if like_spin_axis is not None and float(np.dot(spin, like_spin_axis)) < 0.0:
        spin, sign = -spin, -1
    return Target(np.asarray(magnet_mm, dtype=float), spin, np.asarray(field_axis, dtype=float), sign, margin_mm)


@dataclass(frozen=True)
class ActuationOptions:
    """Options every actuation strategy takes (its ``[actuation.<name>]`` table)."""

    frequency_hz: float = field(default=5.0, metadata={"min": 0.0, "max": 20.0, "help": "magnet spin frequency while navigating (Hz); PHYSICS 1.6 default 5 Hz"})
    return_to_start: bool = field(default=True, metadata={"help": "after reaching the last milestone, navigate back to the first"})
    max_state_age_s: float = field(default=1.0, metadata={"min": 0.0, "help": "states whose stale_age_s exceeds this drive no events"})
    deadband_mm: float = field(default=0.1, metadata={"min": 0.0, "help": "pose changes at or below this are not an arm movement (arm repeatability)"})
    deadband_deg: float = field(default=0.1, metadata={"min": 0.0, "help": "spin-axis changes at or below this are not an arm movement"})
    standoff_mm: float = field(default=90.0, metadata={"min": 1.0, "help": "magnet-to-milestone distance used only when the twin has no actuator milestones"})
    standoff_direction: tuple[float, ...] = field(default=(0.0, 0.0, 1.0), metadata={"help": "twin-frame direction from milestone to magnet, used only when the twin has no actuator milestones"})

    def __post_init__(self) -> None:
        d = self.standoff_direction
        if len(d) != 3 or not is_finite(d) or float(np.linalg.norm(d)) < 1e-9:
            raise ValueError(f"standoff_direction = {list(d)!r}: expected a non-zero [x, y, z] direction")


class EventActuation:
    """Base class: phases, legs, requests and command bookkeeping (see the module docstring)."""

    name: ClassVar[str] = ""
    kind: ClassVar[str] = "actuation"
    Options: ClassVar[type] = ActuationOptions
    declares_poses: ClassVar[bool] = True   # vistad.protocols.DeclaresPoses: commanded_poses below

    @classmethod
    def commanded_poses(cls, options: ActuationOptions, twin: Any, config: Any) -> list:
        """Every magnet pose this strategy can command (twin frame), for the cell check: each
        milestone's actuator pose, both senses (a milestone strategy without stall shifts)."""
        from vistad.cell.check import plan_poses

        return plan_poses(twin, options, 0.0)

    def __init__(self, options: ActuationOptions, ctx: "PluginContext") -> None:
        if ctx.twin is None:
            raise ConfigError(f"actuation '{self.name}' needs a twin: set [navigation] twin = 'TWIN.json' in the config")
        self.options = options
        self.ctx = ctx
        self.twin = ctx.twin
        self.n = ctx.twin.n_milestones
        acts = ctx.twin.actuator_milestones
        if not acts:
            # Documented choice: a twin without magnet poses still navigates, with the magnet
            # at a fixed standoff (90 mm along +z by default), as the paper's bench did.
            acts, _ = actuator_milestones(ctx.twin.milestones_mm, ctx.twin.tangents, ctx.twin.milestone_s_mm,
                                          ActuatorOptions(distance_mm=options.standoff_mm,
                                                          approach=tuple(options.standoff_direction)))
            log.warning("actuator_milestones_built", plugin=self.name, standoff_mm=options.standoff_mm,
                        direction=list(options.standoff_direction), n=len(acts))
        self.actuator_milestones: tuple[ActuatorMilestone, ...] = tuple(acts)
        self._targets = [Target.of_milestone(a) for a in self.actuator_milestones]
        self.arm_movements = 0
        self.done = False
        self.phase = Phase.IDLE
        self._seq = 0
        self._last: MagnetCommand | None = None
        self._milestone: int | None = None       # the milestone the current pose was chosen for
        self._state: NavState | None = None      # the last fresh state seen
        self._legs: list[int] = []
        self._legs_planned = 0                   # legs in the plan of the last start, reverse or goal
        self._leg_sense: Sense | None = None
        self._pending_legs: list[int] | None = None

    # -- what callers see -----------------------------------------------------------------
    @property
    def goal(self) -> int | None:
        """The current leg's goal milestone (None when no leg remains)."""
        return self._legs[0] if self._legs else None

    @property
    def leg(self) -> tuple[int, int] | None:
        """(index from 0, count) of the current leg in the plan of the last start, reverse or
        goal, for the operator's "leg 1 of 2"; None when no leg remains."""
        return (self._legs_planned - len(self._legs), self._legs_planned) if self._legs else None

    @property
    def sense(self) -> Sense | None:
        return self._leg_sense

    @property
    def last_command(self) -> MagnetCommand | None:
        return self._last

    def stats(self) -> dict[str, Any]:
        return {"arm_movements": self.arm_movements, "commands": self._seq, "phase": self.phase.value}

    # -- the Actuation protocol -----------------------------------------------------------
    def on_state(self, state: NavState, now: float) -> MagnetCommand | None:
        if not self._fresh(state):
            return None
        self._state = state
        if self.phase is not Phase.ACTIVE:
            return None
        return self._on_fresh_state(state, now)

    def request(self, what: str, state: NavState | None, now: float, goal: int | None = None) -> MagnetCommand | None:
        if state is not None and self._fresh(state):
            self._state = state
        if what == "goal":
            return self._goal(goal, now)
        handler = {
            "start": self._start, "pause": self._pause, "resume": self._resume,
            "reverse": self._reverse, "stop": self._stop,
        }.get(what)
        if handler is None:
            log.warning("request_refused", plugin=self.name, request=what, why="unknown request", choices=list(REQUESTS))
            return None
        return handler(now)

    # -- hooks for subclasses ---------------------------------------------------------------
    def _pose(self, milestone: int, state: NavState, sense: Sense) -> Target:
        """The magnet pose for driving the robot at ``milestone`` in ``sense``."""
        return self._targets[milestone]

    def _on_fresh_state(self, state: NavState, now: float) -> MagnetCommand | None:
        """A fresh state while active: an event only when the milestone index changes."""
        if self._milestone is None:
            return self._begin(state, now, "start")
        if state.milestone != self._milestone:
            return self._milestone_event(state, now, "milestone")
        return None

    def _reset_progress(self, state: NavState, resumed: bool = False) -> None:
        """Driving (re)started or changed sense at ``state``; subclasses reset progress tracking.
        ``resumed``: a ``resume`` within the same leg (the operator's, or the daemon's own when
        an auto-clearing HOLD went away: the two are the same request), not a new leg."""

    # -- event helpers ----------------------------------------------------------------------
    def _fresh(self, state: NavState | None) -> bool:
        if state is None or not state.initialized:
            return False
        i = state.milestone
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < self.n:
            log.warning("state_ignored", plugin=self.name, frame_seq=state.seq, why=f"milestone {i!r} is not an index 0..{self.n - 1}")
            return False
        if not is_finite(state.s_mm, state.position_mm, state.tangent, state.t):
            log.warning("state_ignored", plugin=self.name, frame_seq=state.seq, why="non-finite numbers")
            return False
        return state.stale_age_s <= self.options.max_state_age_s

    def _begin(self, state: NavState, now: float, reason: str) -> MagnetCommand | None:
        """Drive from ``state``'s milestone (start, resume, reverse, goal)."""
        self._milestone = int(state.milestone)
        return self._drive(state, now, reason, reset=True)

    def _milestone_event(self, state: NavState, now: float, reason: str) -> MagnetCommand | None:
        log.debug("milestone_event", plugin=self.name, frm=self._milestone, to=state.milestone, frame_seq=state.seq)
        self._milestone = int(state.milestone)
        return self._drive(state, now, reason)

    def _drive(self, state: NavState, now: float, reason: str, reset: bool = False) -> MagnetCommand | None:
        """The command for the current milestone: advance the legs, then aim, or finish."""
        i = self._milestone
        assert i is not None
        turned = self._advance_legs(i, state)
        if self.goal is None:
            return self._finish(state, now)
        if turned and reason not in _REQUEST_REASONS:
            reason = "turnaround"   # reached a leg's goal while driving: the next leg begins here
        if reset or turned:
            self._reset_progress(state, resumed=reason == "resume" and not turned)
        sense = self._leg_sense
        assert sense is not None
        return self._issue(self._pose(i, state, sense), state, now, sense, True, reason)

    def _advance_legs(self, i: int, state: NavState) -> bool:
        """Pop every leg reached at milestone ``i``; fix the next leg's sense. True if a leg was
        reached and another follows."""
        reached_any = False
        while self._legs:
            g = self._legs[0]
            passed = self._leg_sense is not None and (i - g) * int(self._leg_sense) > 0
            if i != g and not passed:
                break
            self._legs.pop(0)
            self._leg_sense = None
            reached_any = True
            log.info("leg_reached", plugin=self.name, goal=g, milestone=i, frame_seq=state.seq, legs_left=len(self._legs))
        if self._legs and self._leg_sense is None:
            self._leg_sense = Sense.FORWARD if self._legs[0] > i else Sense.BACKWARD
        return reached_any and bool(self._legs)

    def _finish(self, state: NavState, now: float) -> MagnetCommand | None:
        self.phase = Phase.DONE
        self.done = True
        self._leg_sense = None
        log.info("navigation_done", plugin=self.name, milestone=self._milestone, frame_seq=state.seq,
                 arm_movements=self.arm_movements)
        return self._halt(state, now, "done")

    def _halt(self, state: NavState | None, now: float, reason: str) -> MagnetCommand | None:
        """Rotation off at the current pose (no arm movement), if anything is spinning."""
        last = self._last
        if last is None or not last.rotating:
            return None
        return self._issue(Target.of_command(last), state, now, last.sense, False, reason)

    def _issue(self, target: Target, state: NavState | None, now: float, sense: Sense, rotating: bool,
               reason: str, counted: bool = True) -> MagnetCommand:
        """``counted`` False: a later step of one routed arm movement (its waypoints), which
        ``arm_movements`` counts once."""
        moved = self._differs(target)
        if not moved and self._last is not None:
            # hold the arm exactly where it is; the declared field axis is the new target's (a
            # fixed pose may serve a stretch along which the tangent at the robot turns)
            held = Target.of_command(self._last)
            target = Target(held.position_mm, held.spin_axis, np.asarray(target.field_axis), held.motor_sign, target.margin_mm)
        self._seq += 1
        milestone = self._milestone if self._milestone is not None else (self._last.milestone if self._last else 0)
        frame_seq = state.seq if state is not None else (self._state.seq if self._state is not None else -1)
        cmd = MagnetCommand(
            seq=self._seq,
            t_issued=float(now),
            frame_seq=int(frame_seq),
            milestone=int(milestone),
            position_mm=as_vec3(target.position_mm),
            spin_axis=as_vec3(target.spin_axis),
            field_axis=as_vec3(target.field_axis),
            sense=Sense(sense),
            frequency_hz=float(self.options.frequency_hz) if rotating else 0.0,
            rotating=rotating,
            motor_sign=int(target.motor_sign),
            margin_mm=float(target.margin_mm),
            arm_move=moved,
            reason=reason,
        )
        if moved and counted:
            self.arm_movements += 1
        self._last = cmd
        # Re-aiming every frame (the continuous baseline) is per-frame volume: debug.
        emit = log.debug if reason == "reaim" else log.info
        emit("command_issued", plugin=self.name, seq=cmd.seq, milestone=cmd.milestone, reason=reason,
             rotating=rotating, sense=int(cmd.sense), arm_move=moved, margin_mm=cmd.margin_mm,
             frame_seq=cmd.frame_seq, arm_movements=self.arm_movements)
        return cmd

    def _differs(self, target: Target) -> bool:
        last = self._last
        if last is None:
            return True
        dp = float(np.linalg.norm(np.asarray(target.position_mm) - np.asarray(last.position_mm)))
        return dp > self.options.deadband_mm or angle_deg(target.spin_axis, last.spin_axis) > self.options.deadband_deg

    def _refuse(self, request: str, why: str) -> None:
        log.warning("request_refused", plugin=self.name, request=request, why=why, phase=self.phase.value)
        return None

    # -- requests ---------------------------------------------------------------------------
    def _default_legs(self) -> list[int]:
        return [self.n - 1, 0] if self.options.return_to_start else [self.n - 1]

    def _set_legs(self, legs: list[int]) -> None:
        self._legs = list(legs)
        self._legs_planned = len(self._legs)
        self._leg_sense = None

    def _start(self, now: float) -> MagnetCommand | None:
        if self.phase in (Phase.ACTIVE, Phase.PAUSED):
            return self._refuse("start", "already navigating")
        self._set_legs(self._pending_legs if self._pending_legs is not None else self._default_legs())
        self._pending_legs = None
        self.phase = Phase.ACTIVE
        self.done = False
        self._milestone = None
        log.info("navigation_started", plugin=self.name, legs=list(self._legs))
        if self._state is None:
            log.info("start_waiting_for_state", plugin=self.name)
            return None
        return self._begin(self._state, now, "start")

    def _pause(self, now: float) -> MagnetCommand | None:
        if self.phase is not Phase.ACTIVE:
            return self._refuse("pause", "not navigating")
        self.phase = Phase.PAUSED
        return self._halt(self._state, now, "pause")

    def _resume(self, now: float) -> MagnetCommand | None:
        # While active, resume re-asserts the drive: after a HOLD the outputs were held (rotor
        # stopped) although this strategy never paused, and the daemon resumes through here.
        if self.phase not in (Phase.PAUSED, Phase.ACTIVE):
            return self._refuse("resume", "not navigating")
        self.phase = Phase.ACTIVE
        if self._milestone is None or self._state is None:
            return None   # never driven yet: the first fresh state starts
        return self._begin(self._state, now, "resume")

    def _reverse(self, now: float) -> MagnetCommand | None:
        if self.phase not in (Phase.ACTIVE, Phase.PAUSED) or self._leg_sense is None:
            return self._refuse("reverse", "no leg under way")
        far = 0 if self._leg_sense is Sense.FORWARD else self.n - 1
        self._set_legs([far])
        log.info("reversed", plugin=self.name, goal=far)
        if self.phase is Phase.PAUSED or self._state is None:
            return None
        return self._begin(self._state, now, "reverse")

    def _goal(self, goal: Any, now: float) -> MagnetCommand | None:
        if isinstance(goal, bool) or not isinstance(goal, (int, np.integer)) or not 0 <= goal < self.n:
            log.warning("goal_refused", plugin=self.name, goal=repr(goal), why=f"expected a milestone index 0..{self.n - 1}")
            return None
        goal = int(goal)
        if self.phase not in (Phase.ACTIVE, Phase.PAUSED):
            self._pending_legs = [goal]
            log.info("goal_set", plugin=self.name, goal=goal, applies="at the next start")
            return None
        self._set_legs([goal])
        log.info("goal_set", plugin=self.name, goal=goal)
        if self.phase is Phase.PAUSED or self._state is None:
            return None
        return self._begin(self._state, now, "goal")

    def _stop(self, now: float) -> MagnetCommand | None:
        if self.phase is Phase.STOPPED:
            return self._refuse("stop", "already stopped")
        self.phase = Phase.STOPPED
        self._set_legs([])
        log.info("navigation_stopped", plugin=self.name, milestone=self._milestone)
        return self._halt(self._state, now, "stop")
