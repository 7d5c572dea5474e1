"""The command safety validator: every MagnetCommand is checked before it reaches an output.

DESIGN.md "Safety, never optional". :meth:`CommandValidator.validate` raises
:class:`vistad.errors.SafetyError` with one clear reason when a command

* holds a non-finite number, a non-unit axis, or a sense/motor sign other than +1/-1;
* spins faster than ``max_frequency_hz`` (or at a negative frequency);
* puts the magnet outside the workspace box (twin frame, mm);
* puts the magnet nearer than ``min_distance_mm`` or farther than ``max_distance_mm`` from the
  robot (the state's ``position_mm``), when an initialized state is given;
* is rotating while the field at the robot would rotate more than ``max_field_axis_error_deg``
  away from the declared ``field_axis`` (directed: a wrong sense is 180 deg), i.e. a command that
  would drive the robot the wrong way or not at all;
* jumps more than ``max_step_mm`` / ``max_step_deg`` from the previous ACCEPTED target (the arm
  interpolates between targets; a huge step means a planning error, not a motion to make).

Joint limits and joint speeds are the FRI output's check (it knows the kinematics); this module
works on twin-frame targets only. The daemon turns a SafetyError into HOLD. Checks run in the
order above; a rejected command does not become the reference for the next step check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from vistad.errors import SafetyError
from vistad.twin.magnet import field_rotation_axis
from vistad.types import MagnetCommand, NavState, is_finite

if TYPE_CHECKING:
    from vistad.twin.model import Twin

_AXIS_NORM_TOL = 1e-3


@dataclass(frozen=True)
class SafetyOptions:
    """The ``[safety]`` table. Lengths in twin-frame millimetres, angles in degrees."""

    workspace_min_mm: tuple[float, ...] = field(default=(-400.0, -400.0, -400.0), metadata={"help": "workspace box corner (twin mm) the magnet centre must stay above"})
    workspace_max_mm: tuple[float, ...] = field(default=(400.0, 400.0, 400.0), metadata={"help": "workspace box corner (twin mm) the magnet centre must stay below"})
    min_distance_mm: float = field(default=60.0, metadata={"min": 0.0, "help": "nearest allowed magnet-to-robot distance (mm)"})
    max_distance_mm: float = field(default=120.0, metadata={"min": 0.0, "help": "farthest allowed magnet-to-robot distance (mm)"})
    max_frequency_hz: float = field(default=20.0, metadata={"min": 0.0, "help": "fastest allowed magnet spin (Hz)"})
    max_step_mm: float = field(default=60.0, metadata={"min": 0.0, "help": "largest magnet position change between consecutive targets (mm)"})
    max_step_deg: float = field(default=90.0, metadata={"min": 0.0, "max": 180.0, "help": "largest spin-axis change between consecutive targets (deg)"})
    max_field_axis_error_deg: float | None = field(default=45.0, metadata={"min": 0.0, "max": 180.0, "help": "largest angle between the field rotation axis at the robot and the declared field_axis (deg); unset disables"})

    def __post_init__(self) -> None:
        lo, hi = self.workspace_min_mm, self.workspace_max_mm
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"workspace_min_mm / workspace_max_mm must be [x, y, z] (got {list(lo)}, {list(hi)})")
        if not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"workspace_min_mm {list(lo)} must be below workspace_max_mm {list(hi)} on every axis")
        if not self.min_distance_mm < self.max_distance_mm:
            raise ValueError(f"min_distance_mm ({self.min_distance_mm}) must be below max_distance_mm ({self.max_distance_mm})")

    def around_twin(self, twin: "Twin", pad_mm: float = 150.0) -> "SafetyOptions":
        """These options with the workspace box = the twin's centerline bounding box grown by
        ``pad_mm`` on every side (the magnet rides ~90 mm off the vessel)."""
        c = np.asarray(twin.centerline_mm, dtype=float)
        lo = tuple(float(x) for x in c.min(axis=0) - pad_mm)
        hi = tuple(float(x) for x in c.max(axis=0) + pad_mm)
        return replace(self, workspace_min_mm=lo, workspace_max_mm=hi)


class CommandValidator:
    """Checks commands against :class:`SafetyOptions`; remembers the last accepted target."""

    def __init__(self, options: SafetyOptions | None = None) -> None:
        self.options = options or SafetyOptions()
        self._previous: MagnetCommand | None = None
        self.accepted = 0
        self.rejected = 0

    def reset(self) -> None:
        """Forget the previous target (e.g. after a safe stop, when the arm was re-homed)."""
        self._previous = None

    def stats(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "rejected": self.rejected}

    def validate(self, cmd: MagnetCommand, state: NavState | None) -> None:
        """Raise SafetyError naming the first violated check; accept the command otherwise."""
        try:
            self._shape(cmd)
            self._check(cmd, state)
        except SafetyError:
            self.rejected += 1
            raise
        except Exception as e:  # a malformed command the checks could not even evaluate: refused
            self.rejected += 1
            raise SafetyError(f"command {getattr(cmd, 'seq', '?')}: cannot be checked ({type(e).__name__}: {e})") from None
        self._previous = cmd
        self.accepted += 1

    @staticmethod
    def _shape(cmd: MagnetCommand) -> None:
        """The vectors are 3 real numbers, the flags booleans, sense and motor_sign integers: the
        checks below do numpy arithmetic on them, which a 2-vector or a string would defeat."""
        what = f"command {getattr(cmd, 'seq', '?')}"
        if not isinstance(cmd, MagnetCommand):
            raise SafetyError(f"{what}: is a {type(cmd).__name__}, expected a MagnetCommand")
        for name in ("position_mm", "spin_axis", "field_axis"):
            v = getattr(cmd, name)
            if not (isinstance(v, (tuple, list, np.ndarray)) and len(v) == 3 and all(isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool) for x in v)):
                raise SafetyError(f"{what}: {name} = {v!r} is not 3 numbers")
        for name in ("frequency_hz", "margin_mm", "t_issued"):
            v = getattr(cmd, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise SafetyError(f"{what}: {name} = {v!r} is not a number")
        for name in ("sense", "motor_sign"):
            v = getattr(cmd, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise SafetyError(f"{what}: {name} = {v!r} is not an integer +1 or -1")
        for name in ("rotating", "arm_move"):
            if not isinstance(getattr(cmd, name), (bool, np.bool_)):
                raise SafetyError(f"{what}: {name} = {getattr(cmd, name)!r} is not a boolean")

    def _check(self, cmd: MagnetCommand, state: NavState | None) -> None:
        o = self.options
        what = f"command {cmd.seq} ({cmd.reason}, milestone {cmd.milestone})"

        def fail(msg: str) -> None:
            raise SafetyError(f"{what}: {msg}")

        for name in ("position_mm", "spin_axis", "field_axis", "frequency_hz", "margin_mm", "t_issued"):
            if not is_finite(getattr(cmd, name)):
                fail(f"{name} = {_fmt(getattr(cmd, name))} is not finite")
        for name in ("spin_axis", "field_axis"):
            n = float(np.linalg.norm(getattr(cmd, name)))
            if abs(n - 1.0) > _AXIS_NORM_TOL:
                fail(f"{name} = {_fmt(getattr(cmd, name))} is not a unit vector (norm {n:.4f})")
        if int(cmd.sense) not in (1, -1) or cmd.motor_sign not in (1, -1):
            fail(f"sense {cmd.sense!r} and motor_sign {cmd.motor_sign!r} must be +1 or -1")
        if cmd.frequency_hz < 0.0 or cmd.frequency_hz > o.max_frequency_hz:
            fail(f"frequency {cmd.frequency_hz:.3g} Hz outside 0..{o.max_frequency_hz:g} Hz")

        p = np.asarray(cmd.position_mm, dtype=float)
        lo, hi = np.asarray(o.workspace_min_mm), np.asarray(o.workspace_max_mm)
        if np.any(p < lo) or np.any(p > hi):
            fail(f"magnet position {_fmt(p)} mm outside the workspace box {_fmt(lo)}..{_fmt(hi)} (twin mm)")

        if state is not None and state.initialized:
            robot = np.asarray(state.position_mm, dtype=float)
            if not is_finite(robot):
                fail(f"robot position {_fmt(robot)} of frame {state.seq} is not finite")
            rel = robot - p
            d = float(np.linalg.norm(rel))
            if not o.min_distance_mm <= d <= o.max_distance_mm:
                fail(f"magnet-to-robot distance {d:.1f} mm outside {o.min_distance_mm:g}..{o.max_distance_mm:g} mm")
            if cmd.rotating and o.max_field_axis_error_deg is not None:
                w = cmd.motor_sign * field_rotation_axis(rel, np.asarray(cmd.spin_axis))
                err = angle_deg(w, cmd.field_axis)
                if err > o.max_field_axis_error_deg:
                    fail(f"field at the robot would rotate {err:.1f} deg away from field_axis (limit {o.max_field_axis_error_deg:g} deg)")

        prev = self._previous
        if prev is not None:
            step = float(np.linalg.norm(p - np.asarray(prev.position_mm)))
            if step > o.max_step_mm:
                fail(f"magnet jumps {step:.1f} mm from the previous target (command {prev.seq}); limit {o.max_step_mm:g} mm")
            turn = angle_deg(cmd.spin_axis, prev.spin_axis)
            if turn > o.max_step_deg:
                fail(f"spin axis turns {turn:.1f} deg from the previous target (command {prev.seq}); limit {o.max_step_deg:g} deg")


def angle_deg(a: Any, b: Any) -> float:
    """Directed angle between two vectors, 0..180 deg (a flipped axis is 180 deg)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _fmt(v: Any) -> str:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    return "[" + ", ".join(f"{x:.1f}" for x in a) + "]" if a.size > 1 else f"{a[0]:.3g}"
