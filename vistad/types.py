"""Value types that flow through the loop: source -> detector -> localizer -> actuation -> output.

Frames of reference used throughout vistad:

* **image**: pixels, ``u`` to the right, ``v`` down, origin at the centre of the top-left pixel.
* **twin**: millimetres, the frame of the vessel's digital twin (the lumen mesh / centerline).
  The registration maps twin millimetres to image pixels.
* **base**: the robot arm's base frame (``lbr_link_0``), millimetres; reached from the twin frame
  through the configured ``base_from_twin`` transform.

All times are seconds on the injected :class:`vistad.clock.Clock` (``t_*`` fields), never wall time.
Every type here is a small frozen dataclass: a stage hands it on and never mutates it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

Vec3 = tuple[float, float, float]


def as_vec3(x: Any) -> Vec3:
    """A 3-tuple of Python floats from any length-3 sequence or array."""
    a = np.asarray(x, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def is_finite(*values: Any) -> bool:
    """True when every number (or array) given is finite."""
    for v in values:
        if v is None:
            return False
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            return False
    return True


@dataclass(frozen=True, slots=True)
class Frame:
    """One fluoroscopic frame.

    ``image`` is a 2-D ``uint8`` array (rows = v, columns = u), radiopaque = dark.
    ``t_acquired`` is the acquisition time on the injected clock (for a live capture, the arrival
    time). ``truth`` carries simulator ground truth when the source knows it (never used by
    the controller, only recorded).
    """

    seq: int
    t_acquired: float
    image: np.ndarray
    source: str = ""
    truth: Mapping[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class Detection:
    """A robot candidate in image pixels.

    ``u_px``/``v_px``: centroid; ``confidence`` in [0, 1]; ``bbox_px`` = (u0, v0, u1, v1);
    ``length_px``/``width_px``/``angle_deg`` describe the blob's principal axes when known
    (angle from +u toward +v).
    """

    u_px: float
    v_px: float
    confidence: float
    bbox_px: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    length_px: float = 0.0
    width_px: float = 0.0
    angle_deg: float = 0.0
    label: str = "robot"

    def to_json(self) -> dict[str, float]:
        return {"u": round(self.u_px, 3), "v": round(self.v_px, 3), "confidence": round(self.confidence, 4)}


@dataclass(frozen=True, slots=True)
class SearchHint:
    """Where the localizer expects the robot in the next frame (image pixels).

    Detectors may restrict their search to a window of ``radius_px`` around (``u_px``, ``v_px``)
    when ``fresh`` is true; they must still honour the ROI.
    """

    u_px: float
    v_px: float
    radius_px: float
    fresh: bool = True


@dataclass(frozen=True, slots=True)
class NavState:
    """The 3-D navigation state on the twin, derived from one frame.

    ``milestone`` indexes ``twin.milestones_mm`` (None until initialized). ``s_mm`` is the arc
    length along the twin centerline, ``position_mm`` = c(s) and ``tangent`` the unit direction
    of increasing s (twin frame). ``stale_age_s`` is the time since the last accepted detection.
    ``s_std_mm`` is the standard deviation of s when the localizer estimates it.
    ``speed_mm_s`` is signed (positive toward increasing s); ``speed_1s_mm_s`` and
    ``speed_10s_mm_s`` are averages over those windows.
    """

    seq: int
    t: float
    milestone: int | None
    s_mm: float
    position_mm: Vec3
    tangent: Vec3
    confidence: float = 0.0
    stale_age_s: float = 0.0
    detection: Detection | None = None
    s_std_mm: float | None = None
    speed_mm_s: float = 0.0
    speed_1s_mm_s: float = 0.0
    speed_10s_mm_s: float = 0.0
    uncertain: bool = False
    ambiguous: bool = False
    s_predicted_mm: float | None = None
    t_predicted: float | None = None
    # a route twin (#17): the robot is past route junction ``off_route_junction`` (index into
    # route.junctions) in graph edge ``off_route_edge``, ``off_route_mm`` into it
    off_route: bool = False
    off_route_junction: int | None = None
    off_route_edge: int | None = None
    off_route_mm: float | None = None

    @property
    def initialized(self) -> bool:
        return self.milestone is not None

    def to_json(self) -> dict[str, Any]:
        return {
            "milestone": self.milestone,
            "s_mm": _r(self.s_mm),
            "position_mm": [_r(x) for x in self.position_mm],
            "tangent": [_r(x, 5) for x in self.tangent],
            "confidence": _r(self.confidence, 4),
            "stale_age_s": _r(self.stale_age_s, 4),
            "s_std_mm": None if self.s_std_mm is None else _r(self.s_std_mm, 4),
            "speed_mm_s": _r(self.speed_mm_s),
            "speed_1s_mm_s": _r(self.speed_1s_mm_s),
            "speed_10s_mm_s": _r(self.speed_10s_mm_s),
            "uncertain": self.uncertain,
            "ambiguous": self.ambiguous,
            "off_route": self.off_route,
            **({"off_route_junction": self.off_route_junction, "off_route_edge": self.off_route_edge,
                "off_route_mm": None if self.off_route_mm is None else _r(self.off_route_mm)} if self.off_route else {}),
        }


def _r(x: float, nd: int = 3) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd)


class Sense(enum.IntEnum):
    """Direction of travel along the vessel: +1 toward increasing s, -1 back."""

    FORWARD = 1
    BACKWARD = -1


@dataclass(frozen=True, slots=True)
class MagnetCommand:
    """A new target for the actuator: where the magnet goes and how it spins (twin frame).

    ``position_mm``: magnet centre. ``spin_axis``: unit motor axis Omega (the magnet spins about
    it, right-handed, at ``frequency_hz`` >= 0 when ``rotating``). ``field_axis``: the unit axis
    about which the field AT THE ROBOT then rotates (the vessel tangent t_i), with
    ``sense`` giving the travel direction. ``motor_sign`` (+1/-1) is the sign the rotor must spin
    with so that the field at the robot turns the robot forward along ``field_axis * sense``
    (radial placements reverse it). ``margin_mm`` is the translational margin applied (0 if none).
    ``arm_move`` is true when the target pose differs from the previous command (counts as an
    arm movement); a command that only changes the spin keeps the pose.
    """

    seq: int
    t_issued: float
    frame_seq: int
    milestone: int
    position_mm: Vec3
    spin_axis: Vec3
    field_axis: Vec3
    sense: Sense
    frequency_hz: float
    rotating: bool
    motor_sign: int = 1
    margin_mm: float = 0.0
    arm_move: bool = True
    reason: str = "milestone"

    def to_json(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "milestone": self.milestone,
            "position_mm": [_r(x) for x in self.position_mm],
            "spin_axis": [_r(x, 5) for x in self.spin_axis],
            "field_axis": [_r(x, 5) for x in self.field_axis],
            "sense": int(self.sense),
            "frequency_hz": _r(self.frequency_hz),
            "rotating": self.rotating,
            "motor_sign": self.motor_sign,
            "margin_mm": _r(self.margin_mm),
            "arm_move": self.arm_move,
            "reason": self.reason,
        }


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """Everything the loop learned from one frame, for recordings and the status API."""

    seq: int
    t_acquired: float
    detection: Detection | None
    state: NavState | None
    command: MagnetCommand | None
    latency_ms: Mapping[str, float]
    supervisor_state: str
    stale: bool = False
    truth: Mapping[str, Any] | None = None
    candidates: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "frame": self.seq,
            "t": _r(self.t_acquired, 6),
            "detection": None if self.detection is None else self.detection.to_json(),
            "candidates": self.candidates,
            "state": None if self.state is None else self.state.to_json(),
            "command": None if self.command is None else self.command.to_json(),
            "latency_ms": {k: _r(v, 4) for k, v in self.latency_ms.items()},
            "supervisor": self.supervisor_state,
            "stale": self.stale,
            "truth": dict(self.truth) if self.truth else None,
        }


class FaultLevel(enum.Enum):
    """How bad a reported fault is. WARN is logged and counted; HOLD stops rotation and holds the
    arm (recoverable: navigation may resume); SAFE_STOP latches until an explicit acknowledge."""

    WARN = "warn"
    HOLD = "hold"
    SAFE_STOP = "safe_stop"


@dataclass(frozen=True, slots=True)
class Fault:
    """A fault reported by any component to the supervisor."""

    source: str
    reason: str
    level: FaultLevel
    t: float
    detail: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ArmTelemetry:
    """What the arm output knows about the real arm, published on the bus each FRI cycle.

    ``measured_joints_rad``: the 7 measured joint positions; ``commanded_joints_rad``: the last
    command sent; ``session_state``/``quality``: FRI names; ``magnet_pose_twin``: the magnet centre
    (mm) and spin axis in the twin frame from forward kinematics of the MEASURED joints, when
    the output knows its transforms.
    """

    t: float
    measured_joints_rad: tuple[float, ...]
    commanded_joints_rad: tuple[float, ...] | None
    session_state: str
    quality: str
    magnet_position_mm: Vec3 | None = None
    magnet_spin_axis: Vec3 | None = None
    moving: bool = False


@dataclass(frozen=True, slots=True)
class RotorTelemetry:
    """The magnet motor's state: ``frequency_hz`` >= 0, ``sign`` +1/-1 about the spin axis."""

    t: float
    frequency_hz: float
    sign: int
    on: bool
