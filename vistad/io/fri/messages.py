"""The KUKA FRI messages of client SDK 1.15 and 2.7 as plain dataclasses (FRI.md section 3).

One set of dataclasses serves both schemas; a field that exists in only one schema says so and
the codec (:mod:`vistad.io.fri.codec`) refuses to encode it for the other version. ``None`` means
"absent on the wire" (proto2 ``has_*`` false). Joint values are tuples of 7 floats in rad (or Nm
for torques); Cartesian poses of 2.x are ``(tx, ty, tz mm, qw, qx, qy, qz)`` of the TCP in the
robot base frame.

Direction: :class:`MonitoringMessage` goes robot -> client every send period;
:class:`CommandMessage` goes client -> robot as the reply.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

MONITOR_MESSAGE_ID = 0x245142   # 2380098: FRIMonitoringMessage.header.messageIdentifier
COMMAND_MESSAGE_ID = 0x34001    # 212993: FRICommandMessage.header.messageIdentifier
NUM_JOINTS = 7                   # the SDK maps every JointValues to exactly 7 values
MAX_DATAGRAM_BYTES = 1500        # FRI_MONITOR_MSG_MAX_SIZE / FRI_COMMAND_MSG_MAX_SIZE


class SessionState(enum.IntEnum):
    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class ConnectionQuality(enum.IntEnum):
    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class SafetyState(enum.IntEnum):
    NORMAL_OPERATION = 0
    SAFETY_STOP_LEVEL_0 = 1
    SAFETY_STOP_LEVEL_1 = 2
    SAFETY_STOP_LEVEL_2 = 3


class OperationMode(enum.IntEnum):
    TEST_MODE_1 = 0
    TEST_MODE_2 = 1
    AUTOMATIC_MODE = 2


class DriveState(enum.IntEnum):
    OFF = 0
    TRANSITIONING = 1
    ACTIVE = 2


class ControlMode(enum.IntEnum):
    POSITION_CONTROLMODE = 0
    CARTESIAN_IMPEDANCE_CONTROLMODE = 1
    JOINT_IMPEDANCE_CONTROLMODE = 2
    NO_CONTROLMODE = 3


class ClientCommandMode(enum.IntEnum):
    """1 is called POSITION in 1.x and JOINT_POSITION in 2.x; CARTESIAN_POSE exists from 2.5."""

    NO_COMMAND_MODE = 0
    JOINT_POSITION = 1
    WRENCH = 2
    TORQUE = 3
    CARTESIAN_POSE = 4


class OverlayType(enum.IntEnum):
    NO_OVERLAY = 0
    JOINT = 1
    CARTESIAN = 2


class IOType(enum.IntEnum):
    BOOLEAN = 0
    DIGITAL = 1
    ANALOG = 2


class IODirection(enum.IntEnum):
    INPUT = 0
    OUTPUT = 1


class RedundancyStrategy(enum.IntEnum):
    """2.x. E1: the redundancy value is the A3 joint angle in rad. NONE is the SDK's NO_STRATEGY."""

    E1 = 0
    NONE = 4


Joints = tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Header:
    message_identifier: int
    sequence_counter: int
    reflected_sequence_counter: int


@dataclass(frozen=True, slots=True)
class TimeStamp:
    sec: int
    nanosec: int


@dataclass(frozen=True, slots=True)
class ConnectionInfo:
    """``send_period_ms`` and ``receive_multiplier`` are optional on the wire (None = absent)."""

    session_state: SessionState
    quality: ConnectionQuality
    send_period_ms: int | None = None
    receive_multiplier: int | None = None


@dataclass(frozen=True, slots=True)
class RobotInfo:
    number_of_joints: int | None = None
    safety_state: SafetyState | None = None
    drive_state: tuple[DriveState, ...] = ()
    operation_mode: OperationMode | None = None
    control_mode: ControlMode | None = None


@dataclass(frozen=True, slots=True)
class Transformation:
    """1.x only: a named frame, ``matrix`` = 12 values of a 3x4 [R | t], row-major."""

    name: str
    matrix: tuple[float, ...] = ()
    timestamp: TimeStamp | None = None


@dataclass(frozen=True, slots=True)
class QuaternionTransformation:
    """2.x only: ``element`` = (tx, ty, tz mm, qw, qx, qy, qz). The SDK sends name "" for poses."""

    name: str
    element: tuple[float, ...] = ()
    timestamp: TimeStamp | None = None


@dataclass(frozen=True, slots=True)
class IOValue:
    """FriIOValue: ``name`` is "IOGroupName.IOName"."""

    name: str
    type: IOType
    direction: IODirection
    digital_value: int | None = None
    analog_value: float | None = None


@dataclass(frozen=True, slots=True)
class RedundancyInformation:
    """2.x: with strategy E1, ``value`` is the A3 angle in rad."""

    strategy: RedundancyStrategy
    value: float


@dataclass(frozen=True, slots=True)
class EndOfMessage:
    """1.x MessageEndOf: defined by the schema, never filled by the SDK (kept for decoding)."""

    message_length: int | None = None
    message_checksum: int | None = None   # Checksum.crc32 (int32); None = no Checksum


@dataclass(frozen=True, slots=True)
class MonitorData:
    """MessageMonitorData. ``commanded_joint_position``: 1.x only; ``external_force``,
    ``measured_cartesian_pose`` and ``measured_redundancy_information``: 2.x only."""

    measured_joint_position: Joints | None = None
    measured_torque: Joints | None = None
    commanded_joint_position: Joints | None = None
    commanded_torque: Joints | None = None
    external_torque: Joints | None = None
    external_force: tuple[float, ...] | None = None
    read_io_request: tuple[IOValue, ...] = ()
    measured_cartesian_pose: QuaternionTransformation | None = None
    measured_redundancy_information: RedundancyInformation | None = None
    timestamp: TimeStamp | None = None


@dataclass(frozen=True, slots=True)
class IpoData:
    """MessageIpoData: the robot interpolator's state. ``cartesian_pose`` and
    ``redundancy_information`` are 2.x only (Cartesian overlay)."""

    joint_position: Joints | None = None
    cartesian_pose: QuaternionTransformation | None = None
    redundancy_information: RedundancyInformation | None = None
    client_command_mode: ClientCommandMode | None = None
    overlay_type: OverlayType | None = None
    tracking_performance: float | None = None


@dataclass(frozen=True, slots=True)
class CommandData:
    """MessageCommandData. ``commanded_transformations`` holds :class:`Transformation` (1.x) or
    :class:`QuaternionTransformation` (2.x); ``cartesian_pose`` and ``redundancy_information``
    are 2.x only."""

    joint_position: Joints | None = None
    cartesian_wrench_feed_forward: tuple[float, ...] | None = None
    joint_torque: Joints | None = None
    commanded_transformations: tuple[Transformation | QuaternionTransformation, ...] = ()
    write_io_request: tuple[IOValue, ...] = ()
    cartesian_pose: QuaternionTransformation | None = None
    redundancy_information: RedundancyInformation | None = None


@dataclass(frozen=True, slots=True)
class MonitoringMessage:
    """FRIMonitoringMessage (robot -> client). ``end_of_message_data``: 1.x only."""

    header: Header
    robot_info: RobotInfo | None = None
    monitor_data: MonitorData | None = None
    connection_info: ConnectionInfo | None = None
    ipo_data: IpoData | None = None
    requested_transformations: tuple[Transformation | QuaternionTransformation, ...] = ()
    end_of_message_data: EndOfMessage | None = None

    @property
    def session_state(self) -> SessionState:
        """The SDK's reading: IDLE when connectionInfo is absent."""
        ci = self.connection_info
        return SessionState.IDLE if ci is None else ci.session_state


@dataclass(frozen=True, slots=True)
class CommandMessage:
    """FRICommandMessage (client -> robot); ``command_data`` None is a header-only reply."""

    header: Header
    command_data: CommandData | None = None
    end_of_message_data: EndOfMessage | None = None


def fast_constructor(cls):
    """A positional constructor for the frozen, slotted message class ``cls`` that sets each
    slot through its descriptor, ALL fields in declaration order, no defaults: the same object
    as ``cls(*args)`` at about half the cost (a frozen dataclass's ``__init__`` goes through
    ``object.__setattr__`` per field; measured 2.8 -> 1.4 us for MonitorData). For the 1 kHz
    reply path only (decoder and reply); the instances stay frozen (``FrozenInstanceError`` on
    assignment), as the class's own ``__setattr__`` is untouched."""
    import dataclasses

    names = [f.name for f in dataclasses.fields(cls)]
    src = (f"def make({', '.join(names)}):\n    o = _new(_cls)\n"
           + "".join(f"    _set_{n}(o, {n})\n" for n in names) + "    return o\n")
    ns: dict = {"_new": object.__new__, "_cls": cls, **{f"_set_{n}": getattr(cls, n).__set__ for n in names}}
    exec(src, ns)   # noqa: S102 - generated from the class's own field names, as dataclasses does
    make = ns["make"]
    make.__doc__ = f"{cls.__name__}({', '.join(names)}), all positional (see fast_constructor)"
    return make


__all__ = [
    "MONITOR_MESSAGE_ID", "COMMAND_MESSAGE_ID", "NUM_JOINTS", "MAX_DATAGRAM_BYTES",
    "SessionState", "ConnectionQuality", "SafetyState", "OperationMode", "DriveState",
    "ControlMode", "ClientCommandMode", "OverlayType", "IOType", "IODirection",
    "RedundancyStrategy", "Header", "TimeStamp", "ConnectionInfo", "RobotInfo",
    "Transformation", "QuaternionTransformation", "IOValue", "RedundancyInformation",
    "EndOfMessage", "MonitorData", "IpoData", "CommandData", "MonitoringMessage",
    "CommandMessage", "Joints", "fast_constructor",
]
