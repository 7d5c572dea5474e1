"""Hand-written proto2 wire codec for the FRI messages of SDK 1.15 and 2.7 (FRI.md sections 1-3).

Why by hand and not the protobuf package: wire compatibility with KUKA's nanopb-generated SDK
hinges on details a generic library hides:

* ``JointValues.value`` and ``RobotInfo.driveState`` go out **unpacked** (one tag per element,
  the SDK's ``encode_repeatedDouble``/``encode_repeatedInt`` callbacks); every JointValues
  carries exactly 7 values because the SDK's decoder keeps a running index modulo 7;
* ``CartesianVector.element``, ``Transformation.matrix`` and ``QuaternionTransformation.element``
  go out **packed** (nanopb 0.2.8 packs static arrays);
* fields are written in ascending field number; required fields are always written (nanopb
  rejects a message without them);
* decoders accept the packed and the unpacked form of every repeated scalar, skip unknown
  fields, and enforce the SDK's static bounds and 1500-byte buffers: a JointValues with any
  count but 7, a ``driveState`` list longer than 7, a repeated message beyond its bound, a
  string over 63 bytes or a non-finite double anywhere (NaN/inf joint values, poses,
  redundancy, wrench, tracking performance, analog IO) is a :class:`DecodeError`, so nothing
  downstream ever sees such a value.

Versions: ``"1.15"`` is the bare 1.x schema (``commandedJointPosition``, ``Transformation``,
``MessageEndOf`` exist); ``"2.7"`` is the 2.x schema (``cartesianPose``, redundancy,
``externalForce``, ``QuaternionTransformation``; no ``endOfMessageData``) framed with
length + CRC32 (:mod:`vistad.io.fri.framing`). A field that the chosen schema lacks is an
:class:`EncodeError` when encoding and an unknown (skipped) field when decoding.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from vistad.io.fri.framing import FramingError, frame, unframe
from vistad.io.fri.messages import (
    MAX_DATAGRAM_BYTES,
    NUM_JOINTS,
    ClientCommandMode,
    CommandData,
    CommandMessage,
    ConnectionInfo,
    ConnectionQuality,
    ControlMode,
    DriveState,
    EndOfMessage,
    Header,
    IODirection,
    IOType,
    IOValue,
    IpoData,
    MonitorData,
    MonitoringMessage,
    OperationMode,
    OverlayType,
    QuaternionTransformation,
    RedundancyInformation,
    RedundancyStrategy,
    RobotInfo,
    SafetyState,
    SessionState,
    TimeStamp,
    Transformation,
    fast_constructor,
)

# nanopb static bounds from FRIMessages.pb.h (FRI.md section 3)
MAX_STRING_BYTES = 63          # char[64] incl. NUL
MAX_CARTESIAN_ELEMENTS = 6
MAX_MATRIX_ELEMENTS = 12
MAX_QUATERNION_ELEMENTS = 7
MAX_IO_VALUES = 10
MAX_TRANSFORMATIONS = 5
MAX_DRIVE_STATES = NUM_JOINTS  # RobotInfo.driveState: the SDK maps the callback to numDOF = 7

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_DOUBLE = struct.Struct("<d")
_UNPACKED7 = struct.Struct("<" + "Bd" * NUM_JOINTS)   # tag 0x09 + 8 bytes, seven times
_KEY_JOINT_VALUE = 0x09                                 # field 1, wire type 1
_KEYS7 = (_KEY_JOINT_VALUE,) * NUM_JOINTS


class CodecError(ValueError):
    """Base of the codec's errors."""


class EncodeError(CodecError):
    """A message that cannot be encoded for the chosen version (missing required field, a field
    the schema lacks, a bound exceeded, more than 1500 bytes)."""


class DecodeError(CodecError):
    """A datagram that is not a valid FRI message of the chosen version (truncated, corrupted,
    a required field missing, a bound exceeded, bad framing)."""


@dataclass(frozen=True, slots=True)
class FriVersion:
    """One supported FRI client SDK version: schema generation (1 or 2) and framing."""

    name: str
    schema: int
    framed: bool

    @property
    def has_end_of_message(self) -> bool:
        return self.schema == 1


VERSIONS: dict[str, FriVersion] = {
    "1.15": FriVersion("1.15", 1, False),
    "2.7": FriVersion("2.7", 2, True),
}


def get_version(name: str | FriVersion) -> FriVersion:
    """The :class:`FriVersion` for ``"1.15"`` or ``"2.7"``; ValueError names the choices."""
    if isinstance(name, FriVersion):
        return name
    try:
        return VERSIONS[str(name)]
    except KeyError:
        raise ValueError(f"unsupported FRI version {name!r}: expected one of {sorted(VERSIONS)}") from None


# --------------------------------------------------------------------------------------------
# encoding


def _put_varint(out: bytearray, n: int) -> None:
    if 0 <= n < 0x80:   # the common case (keys, enums, small counters): one byte
        out.append(n)
        return
    if n < 0:  # int32/enum negatives are sign-extended to 10 bytes, as nanopb does
        n += 1 << 64
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)


def _put_key(out: bytearray, field_no: int, wire_type: int) -> None:
    k = (field_no << 3) | wire_type
    if k < 0x80:
        out.append(k)
    else:
        _put_varint(out, k)


def _put_uint(out: bytearray, field_no: int, value: int, what: str) -> None:
    v = int(value)
    if v < 0 or v > 0xFFFFFFFF:
        raise EncodeError(f"{what} = {value} is not a uint32")
    _put_key(out, field_no, _VARINT)
    _put_varint(out, v)


def _put_int32(out: bytearray, field_no: int, value: int, what: str) -> None:
    v = int(value)
    if v < -(1 << 31) or v >= (1 << 31):
        raise EncodeError(f"{what} = {value} is not an int32")
    _put_key(out, field_no, _VARINT)
    _put_varint(out, v)


def _put_double(out: bytearray, field_no: int, value: float) -> None:
    _put_key(out, field_no, _I64)
    out += _DOUBLE.pack(float(value))


def _put_bytes(out: bytearray, field_no: int, payload: bytes | bytearray) -> None:
    n = len(payload)
    if field_no < 16 and n < 0x80:   # one-byte key and length (every FRI submessage but a long IO list)
        out.append((field_no << 3) | _LEN)
        out.append(n)
    else:
        _put_key(out, field_no, _LEN)
        _put_varint(out, n)
    out += payload


def _put_string(out: bytearray, field_no: int, text: str, what: str) -> None:
    if text is None:
        raise EncodeError(f"{what} is required")
    raw = str(text).encode("utf-8")
    if len(raw) > MAX_STRING_BYTES:
        raise EncodeError(f"{what} is {len(raw)} bytes long (at most {MAX_STRING_BYTES})")
    _put_bytes(out, field_no, raw)


_PACKED = {n: struct.Struct(f"<{n}d") for n in range(1, MAX_MATRIX_ELEMENTS + 1)}


def _packed_doubles(out: bytearray, field_no: int, values, bound: int, what: str) -> None:
    vals = tuple(float(v) for v in values)
    if len(vals) > bound:
        raise EncodeError(f"{what} has {len(vals)} elements (at most {bound})")
    if vals:
        _put_bytes(out, field_no, _PACKED[len(vals)].pack(*vals))


def _joint_values(values, what: str) -> bytes:
    if type(values) is tuple and len(values) == NUM_JOINTS:
        a, b, c, d, e, f, g = values
        if (type(a) is float and type(b) is float and type(c) is float and type(d) is float and type(e) is float
                and type(f) is float and type(g) is float):   # 7 plain floats: one pack, no per-value loop
            return _UNPACKED7.pack(9, a, 9, b, 9, c, 9, d, 9, e, 9, f, 9, g)
    vals = tuple(values)
    if len(vals) != NUM_JOINTS:
        raise EncodeError(f"{what} has {len(vals)} values (exactly {NUM_JOINTS})")
    args = []
    for v in vals:
        args.append(_KEY_JOINT_VALUE)
        args.append(float(v))
    return _UNPACKED7.pack(*args)


def _enc_timestamp(ts: TimeStamp) -> bytes:
    out = bytearray()
    _put_uint(out, 1, ts.sec, "TimeStamp.sec")
    _put_uint(out, 2, ts.nanosec, "TimeStamp.nanosec")
    return bytes(out)


def _enc_cartesian_vector(elements, what: str) -> bytes:
    out = bytearray()
    _packed_doubles(out, 1, elements, MAX_CARTESIAN_ELEMENTS, what)
    return bytes(out)


def _enc_transformation(t, v: FriVersion, what: str) -> bytes:
    out = bytearray()
    if v.schema == 1:
        if not isinstance(t, Transformation):
            raise EncodeError(f"{what}: version {v.name} carries Transformation, got {type(t).__name__}")
        _put_string(out, 1, t.name, f"{what}.name")
        _packed_doubles(out, 2, t.matrix, MAX_MATRIX_ELEMENTS, f"{what}.matrix")
    else:
        if not isinstance(t, QuaternionTransformation):
            raise EncodeError(
                f"{what}: version {v.name} carries QuaternionTransformation, got {type(t).__name__}")
        _put_string(out, 1, t.name, f"{what}.name")
        _packed_doubles(out, 2, t.element, MAX_QUATERNION_ELEMENTS, f"{what}.element")
    if t.timestamp is not None:
        _put_bytes(out, 3, _enc_timestamp(t.timestamp))
    return bytes(out)


def _enc_io(io: IOValue, what: str) -> bytes:
    out = bytearray()
    _put_string(out, 1, io.name, f"{what}.name")
    if io.type is None or io.direction is None:
        raise EncodeError(f"{what}: type and direction are required")
    _put_int32(out, 2, int(io.type), f"{what}.type")
    _put_int32(out, 3, int(io.direction), f"{what}.direction")
    if io.digital_value is not None:
        d = int(io.digital_value)
        if d < 0 or d >= (1 << 64):
            raise EncodeError(f"{what}.digitalValue = {d} is not a uint64")
        _put_key(out, 4, _VARINT)
        _put_varint(out, d)
    if io.analog_value is not None:
        _put_double(out, 5, io.analog_value)
    return bytes(out)


def _enc_redundancy(r: RedundancyInformation, what: str) -> bytes:
    if r.strategy is None or r.value is None:
        raise EncodeError(f"{what}: strategy and value are required")
    out = bytearray()
    _put_int32(out, 1, int(r.strategy), f"{what}.strategy")
    _put_double(out, 2, r.value)
    return bytes(out)


def _enc_header(h: Header) -> bytes:
    if h is None:
        raise EncodeError("header is required")
    out = bytearray()
    _put_uint(out, 1, h.message_identifier, "header.messageIdentifier")
    _put_uint(out, 2, h.sequence_counter, "header.sequenceCounter")
    _put_uint(out, 3, h.reflected_sequence_counter, "header.reflectedSequenceCounter")
    return bytes(out)


def _enc_end_of(e: EndOfMessage, v: FriVersion, what: str) -> bytes:
    if not v.has_end_of_message:
        raise EncodeError(f"{what}: version {v.name} has no endOfMessageData")
    out = bytearray()
    if e.message_length is not None:
        _put_int32(out, 1, e.message_length, f"{what}.messageLength")
    if e.message_checksum is not None:
        inner = bytearray()
        _put_int32(inner, 1, e.message_checksum, f"{what}.messageChecksum.crc32")
        _put_bytes(out, 2, inner)
    return bytes(out)


def _enc_io_list(out: bytearray, field_no: int, ios, what: str) -> None:
    if len(ios) > MAX_IO_VALUES:
        raise EncodeError(f"{what} has {len(ios)} entries (at most {MAX_IO_VALUES})")
    for i, io in enumerate(ios):
        _put_bytes(out, field_no, _enc_io(io, f"{what}[{i}]"))


def _enc_transformation_list(out: bytearray, field_no: int, items, v: FriVersion, what: str) -> None:
    if len(items) > MAX_TRANSFORMATIONS:
        raise EncodeError(f"{what} has {len(items)} entries (at most {MAX_TRANSFORMATIONS})")
    for i, t in enumerate(items):
        _put_bytes(out, field_no, _enc_transformation(t, v, f"{what}[{i}]"))


def _only_v2(value, v: FriVersion, what: str) -> None:
    if value is not None and v.schema != 2:
        raise EncodeError(f"{what} does not exist in FRI {v.name}")


def _enc_monitor_data(md: MonitorData, v: FriVersion) -> bytes:
    out = bytearray()
    if md.measured_joint_position is not None:
        _put_bytes(out, 1, _joint_values(md.measured_joint_position, "measuredJointPosition"))
    if md.measured_torque is not None:
        _put_bytes(out, 2, _joint_values(md.measured_torque, "measuredTorque"))
    if md.commanded_joint_position is not None:
        if v.schema != 1:
            raise EncodeError(f"monitorData.commandedJointPosition does not exist in FRI {v.name}")
        _put_bytes(out, 3, _joint_values(md.commanded_joint_position, "commandedJointPosition"))
    if md.commanded_torque is not None:
        _put_bytes(out, 4, _joint_values(md.commanded_torque, "commandedTorque"))
    if md.external_torque is not None:
        _put_bytes(out, 5, _joint_values(md.external_torque, "externalTorque"))
    if md.external_force is not None:
        _only_v2(md.external_force, v, "monitorData.externalForce")
        _put_bytes(out, 6, _enc_cartesian_vector(md.external_force, "externalForce.element"))
    _enc_io_list(out, 8, md.read_io_request, "monitorData.readIORequest")
    if md.measured_cartesian_pose is not None:
        _only_v2(md.measured_cartesian_pose, v, "monitorData.measuredCartesianPose")
        _put_bytes(out, 9, _enc_transformation(md.measured_cartesian_pose, v, "measuredCartesianPose"))
    if md.measured_redundancy_information is not None:
        _only_v2(md.measured_redundancy_information, v, "monitorData.measuredRedundancyInformation")
        _put_bytes(out, 10, _enc_redundancy(md.measured_redundancy_information, "measuredRedundancyInformation"))
    if md.timestamp is not None:
        _put_bytes(out, 15, _enc_timestamp(md.timestamp))
    return bytes(out)


def _enc_ipo_data(ipo: IpoData, v: FriVersion) -> bytes:
    out = bytearray()
    if ipo.joint_position is not None:
        _put_bytes(out, 1, _joint_values(ipo.joint_position, "ipoData.jointPosition"))
    if ipo.cartesian_pose is not None:
        _only_v2(ipo.cartesian_pose, v, "ipoData.cartesianPose")
        _put_bytes(out, 2, _enc_transformation(ipo.cartesian_pose, v, "ipoData.cartesianPose"))
    if ipo.redundancy_information is not None:
        _only_v2(ipo.redundancy_information, v, "ipoData.redundancyInformation")
        _put_bytes(out, 3, _enc_redundancy(ipo.redundancy_information, "ipoData.redundancyInformation"))
    if ipo.client_command_mode is not None:
        if ipo.client_command_mode == ClientCommandMode.CARTESIAN_POSE and v.schema != 2:
            raise EncodeError(f"clientCommandMode CARTESIAN_POSE does not exist in FRI {v.name}")
        _put_int32(out, 10, int(ipo.client_command_mode), "ipoData.clientCommandMode")
    if ipo.overlay_type is not None:
        _put_int32(out, 11, int(ipo.overlay_type), "ipoData.overlayType")
    if ipo.tracking_performance is not None:
        _put_double(out, 12, ipo.tracking_performance)
    return bytes(out)


def _enc_robot_info(ri: RobotInfo) -> bytes:
    out = bytearray()
    if ri.number_of_joints is not None:
        _put_int32(out, 1, ri.number_of_joints, "robotInfo.numberOfJoints")
    if ri.safety_state is not None:
        _put_int32(out, 2, int(ri.safety_state), "robotInfo.safetyState")
    for d in ri.drive_state:  # unpacked, like the SDK's encode_repeatedInt
        _put_int32(out, 5, int(d), "robotInfo.driveState")
    if ri.operation_mode is not None:
        _put_int32(out, 6, int(ri.operation_mode), "robotInfo.operationMode")
    if ri.control_mode is not None:
        _put_int32(out, 7, int(ri.control_mode), "robotInfo.controlMode")
    return bytes(out)


def _enc_connection_info(ci: ConnectionInfo) -> bytes:
    if ci.session_state is None or ci.quality is None:
        raise EncodeError("connectionInfo: sessionState and quality are required")
    out = bytearray()
    _put_int32(out, 1, int(ci.session_state), "connectionInfo.sessionState")
    _put_int32(out, 2, int(ci.quality), "connectionInfo.quality")
    if ci.send_period_ms is not None:
        _put_uint(out, 3, ci.send_period_ms, "connectionInfo.sendPeriod")
    if ci.receive_multiplier is not None:
        _put_uint(out, 4, ci.receive_multiplier, "connectionInfo.receiveMultiplier")
    return bytes(out)


def _require_finite(values, what: str) -> None:
    for x in values:
        if not math.isfinite(x):
            raise EncodeError(f"{what}: non-finite value {x!r} (a command never carries NaN or inf)")


def _enc_command_data(cd: CommandData, v: FriVersion) -> bytes:
    # the last line of defence: whatever built it, a command with NaN/inf never reaches the wire
    for what, vals in (("commandData.jointPosition", cd.joint_position), ("commandData.jointTorque", cd.joint_torque),
                       ("cartesianWrenchFeedForward", cd.cartesian_wrench_feed_forward),
                       ("commandData.cartesianPose", None if cd.cartesian_pose is None else cd.cartesian_pose.element)):
        if vals is not None:
            _require_finite(vals, what)
    if cd.redundancy_information is not None and cd.redundancy_information.value is not None:
        _require_finite((cd.redundancy_information.value,), "commandData.redundancyInformation.value")
    out = bytearray()
    if cd.joint_position is not None:
        _put_bytes(out, 1, _joint_values(cd.joint_position, "commandData.jointPosition"))
    if cd.cartesian_wrench_feed_forward is not None:
        _put_bytes(out, 2, _enc_cartesian_vector(cd.cartesian_wrench_feed_forward,
                                                 "cartesianWrenchFeedForward.element"))
    if cd.joint_torque is not None:
        _put_bytes(out, 3, _joint_values(cd.joint_torque, "commandData.jointTorque"))
    _enc_transformation_list(out, 4, cd.commanded_transformations, v, "commandData.commandedTransformations")
    _enc_io_list(out, 5, cd.write_io_request, "commandData.writeIORequest")
    if cd.cartesian_pose is not None:
        _only_v2(cd.cartesian_pose, v, "commandData.cartesianPose")
        _put_bytes(out, 6, _enc_transformation(cd.cartesian_pose, v, "commandData.cartesianPose"))
    if cd.redundancy_information is not None:
        _only_v2(cd.redundancy_information, v, "commandData.redundancyInformation")
        _put_bytes(out, 7, _enc_redundancy(cd.redundancy_information, "commandData.redundancyInformation"))
    return bytes(out)


# The encoding of the LAST robotInfo / connectionInfo object seen (by identity: both are frozen
# and a robot stand-in sends the same object for as long as its states do not change), as one
# (object, bytes) tuple swapped in whole, so a thread never reads one object's bytes for another.
# A RobotInfo whose driveState is not a tuple (a mutable list) is never remembered.
_last_robot_info: tuple = (None, b"")
_last_connection_info: tuple = (None, b"")


def _robot_info_bytes(ri: RobotInfo) -> bytes:
    global _last_robot_info
    last = _last_robot_info
    if ri is last[0]:
        return last[1]
    raw = _enc_robot_info(ri)
    if type(ri.drive_state) is tuple:
        _last_robot_info = (ri, raw)
    return raw


def _connection_info_bytes(ci: ConnectionInfo) -> bytes:
    global _last_connection_info
    last = _last_connection_info
    if ci is last[0]:
        return last[1]
    raw = _enc_connection_info(ci)
    _last_connection_info = (ci, raw)
    return raw


def encode_monitoring_payload(msg: MonitoringMessage, version: str | FriVersion) -> bytes:
    """The bare protobuf bytes of a monitoring message (no 2.7 frame)."""
    v = get_version(version)
    out = bytearray()
    _put_bytes(out, 1, _enc_header(msg.header))
    if msg.robot_info is not None:
        _put_bytes(out, 2, _robot_info_bytes(msg.robot_info))
    if msg.monitor_data is not None:
        _put_bytes(out, 3, _enc_monitor_data(msg.monitor_data, v))
    if msg.connection_info is not None:
        _put_bytes(out, 4, _connection_info_bytes(msg.connection_info))
    if msg.ipo_data is not None:
        _put_bytes(out, 5, _enc_ipo_data(msg.ipo_data, v))
    _enc_transformation_list(out, 6, msg.requested_transformations, v, "requestedTransformations")
    if msg.end_of_message_data is not None:
        _put_bytes(out, 15, _enc_end_of(msg.end_of_message_data, v, "endOfMessageData"))
    return bytes(out)


def encode_command_payload(msg: CommandMessage, version: str | FriVersion) -> bytes:
    """The bare protobuf bytes of a command message (no 2.7 frame)."""
    v = get_version(version)
    out = bytearray()
    _put_bytes(out, 1, _enc_header(msg.header))
    if msg.command_data is not None:
        _put_bytes(out, 2, _enc_command_data(msg.command_data, v))
    if msg.end_of_message_data is not None:
        _put_bytes(out, 15, _enc_end_of(msg.end_of_message_data, v, "endOfMessageData"))
    return bytes(out)


def _to_datagram(payload: bytes, v: FriVersion) -> bytes:
    data = frame(payload) if v.framed else payload
    if len(data) > MAX_DATAGRAM_BYTES:
        raise EncodeError(f"encoded message is {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
    return data


def encode_monitoring(msg: MonitoringMessage, version: str | FriVersion) -> bytes:
    """One monitoring datagram for the wire (framed for 2.7)."""
    v = get_version(version)
    return _to_datagram(encode_monitoring_payload(msg, v), v)


def encode_command(msg: CommandMessage, version: str | FriVersion) -> bytes:
    """One command datagram for the wire (framed for 2.7)."""
    v = get_version(version)
    return _to_datagram(encode_command_payload(msg, v), v)


class ReplyEncoder:
    """The per-cycle reply, encoded into one preallocated buffer (``struct.pack_into``, no message
    objects): header + optional ``jointPosition`` + the zero torque (TORQUE mode) or zero wrench
    (WRENCH mode) the controller's consistency checks want. Byte-identical to
    :func:`encode_command` for those messages (tests/fri/test_fri_codec.py proves it); about
    1.5 us instead of 5 us per reply. Anything else (Cartesian poses, IO) goes through
    :func:`encode_command`.

    :meth:`encode` returns a ``bytes`` copy of the used part: a transport may queue the object
    it is given when the socket would block, so the buffer itself must never leave.
    """

    __slots__ = ("version", "_buf", "_framed")

    def __init__(self, version: str | FriVersion) -> None:
        self.version = get_version(version)
        self._framed = self.version.framed
        self._buf = bytearray(MAX_DATAGRAM_BYTES)

    def encode(self, seq: int, reflected: int, joints: tuple[float, ...] | None, extra: str | None = None) -> bytes:
        """``joints``: 7 finite floats (rad) or None (header only); ``extra``: None, "torque" or
        "wrench". :class:`EncodeError` for a non-finite or wrong-length joint vector."""
        buf = self._buf
        base = 4 if self._framed else 0
        # header (field 1): id 0x34001 is a 3-byte varint; the counters are uint32 varints
        pos = base + 2
        buf[pos:pos + 4] = b"\x08\x81\x80\x0d"
        pos += 4
        buf[pos] = 0x10
        pos = _varint_into(buf, pos + 1, seq & 0xFFFFFFFF)
        buf[pos] = 0x18
        pos = _varint_into(buf, pos + 1, reflected & 0xFFFFFFFF)
        buf[base] = 0x0A
        buf[base + 1] = pos - base - 2
        if joints is not None:
            if len(joints) != NUM_JOINTS:
                raise EncodeError(f"commandData.jointPosition has {len(joints)} values (exactly {NUM_JOINTS})")
            a, b, c, d, e, f, g = joints
            # x - x is 0.0 for a finite value and NaN for NaN and +-inf: one sum tests all seven
            if (a - a) + (b - b) + (c - c) + (d - d) + (e - e) + (f - f) + (g - g) != 0.0:
                bad = next(x for x in joints if x - x != 0.0)
                raise EncodeError(f"commandData.jointPosition: non-finite value {bad!r} (a command never carries NaN or inf)")
            cd_len = 65 + (65 if extra == "torque" else 52 if extra == "wrench" else 0)
            buf[pos] = 0x12
            pos = _varint_into(buf, pos + 1, cd_len)    # 130 with the torque: a 2-byte varint
            buf[pos] = 0x0A
            buf[pos + 1] = 63
            _UNPACKED7.pack_into(buf, pos + 2, 9, a, 9, b, 9, c, 9, d, 9, e, 9, f, 9, g)   # tag 0x09 + double, x 7
            pos += 2 + 63
            if extra == "torque":
                buf[pos:pos + 65] = _ZERO_TORQUE
                pos += 65
            elif extra == "wrench":
                buf[pos:pos + 52] = _ZERO_WRENCH
                pos += 52
        if not self._framed:
            return bytes(buf[:pos])
        n = pos - 4
        _U32LE.pack_into(buf, 0, n)
        _U32LE.pack_into(buf, pos, zlib.crc32(memoryview(buf)[4:pos]))
        return bytes(buf[:pos + 4])


def _varint_into(buf: bytearray, pos: int, n: int) -> int:
    while n > 0x7F:
        buf[pos] = (n & 0x7F) | 0x80
        n >>= 7
        pos += 1
    buf[pos] = n
    return pos + 1


def _interleave_keys(joints) -> list:
    out = [_KEY_JOINT_VALUE, 0.0] * NUM_JOINTS
    out[1::2] = joints
    return out


_U32LE = struct.Struct("<I")
_ZERO_TORQUE = b"\x1a\x3f" + _UNPACKED7.pack(*_interleave_keys((0.0,) * NUM_JOINTS))   # jointTorque (field 3)
_ZERO_WRENCH = b"\x12\x32\x0a\x30" + struct.pack("<6d", *(0.0,) * 6)   # cartesianWrenchFeedForward (field 2), packed


# --------------------------------------------------------------------------------------------
# decoding


def _read_varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    if pos < end:
        b = buf[pos]
        if b < 0x80:  # the common case: one byte
            return b, pos + 1
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise DecodeError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise DecodeError("varint longer than 10 bytes")


def _fields(buf: bytes, pos: int, end: int) -> list[tuple[int, int, object]]:
    """(field number, wire type, value): int for varint and fixed32, float for fixed64 (every
    fixed64 in the FRI schema is a double), (start, end) for length-delimited.

    A list built in one loop with the one-byte varints inlined, not a generator: the monitoring
    message has ~56 fields and this is the decoder's inner loop (the generator version cost
    about half of the 90 us decode; this one about a fifth)."""
    out = []
    append = out.append
    unpack_double = _DOUBLE.unpack_from
    while pos < end:
        key = buf[pos]
        if key < 0x80:
            pos += 1
        else:
            key, pos = _read_varint(buf, pos, end)
        field_no = key >> 3
        wt = key & 7
        if field_no == 0:
            raise DecodeError("field number 0")
        if wt == 0:  # _VARINT
            if pos < end and buf[pos] < 0x80:
                append((field_no, 0, buf[pos]))
                pos += 1
            else:
                val, pos = _read_varint(buf, pos, end)
                append((field_no, 0, val))
        elif wt == 1:  # _I64
            if pos + 8 > end:
                raise DecodeError("truncated fixed64")
            append((field_no, 1, unpack_double(buf, pos)[0]))
            pos += 8
        elif wt == 2:  # _LEN
            if pos < end and buf[pos] < 0x80:
                n = buf[pos]
                pos += 1
            else:
                n, pos = _read_varint(buf, pos, end)
            if pos + n > end:
                raise DecodeError("truncated length-delimited field")
            append((field_no, 2, (pos, pos + n)))
            pos += n
        elif wt == 5:  # _I32
            if pos + 4 > end:
                raise DecodeError("truncated fixed32")
            append((field_no, 5, int.from_bytes(buf[pos:pos + 4], "little")))
            pos += 4
        else:
            raise DecodeError(f"unsupported wire type {wt} (field {field_no})")
    return out


def _expect(wt: int, allowed: tuple[int, ...], what: str) -> None:
    if wt not in allowed:
        raise DecodeError(f"{what}: wrong wire type {wt}")


def _uint32(val: int) -> int:
    return val & 0xFFFFFFFF   # nanopb stores the low 32 bits


def _int32(val: int) -> int:
    val &= 0xFFFFFFFF
    return val - (1 << 32) if val & 0x80000000 else val


_ENUM_TABLES: dict[type, dict[int, object]] = {}


def _enum(enum_type, val: int, what: str):
    table = _ENUM_TABLES.get(enum_type)
    if table is None:
        table = _ENUM_TABLES[enum_type] = {int(m): m for m in enum_type}
    member = table.get(val if val < 0x80000000 else _int32(val))
    if member is None:
        raise DecodeError(f"{what}: unknown value {_int32(val)}")
    return member


def _doubles_into(acc: list[float], buf: bytes, wt: int, val, what: str) -> None:
    """Append one occurrence of a repeated double: unpacked (fixed64) or packed."""
    if wt == _I64:
        acc.append(val)  # type: ignore[arg-type]
    elif wt == _LEN:
        a, b = val  # type: ignore[misc]
        if (b - a) % 8:
            raise DecodeError(f"{what}: packed length {b - a} is not a multiple of 8")
        acc.extend(struct.unpack_from(f"<{(b - a) // 8}d", buf, a))
    else:
        raise DecodeError(f"{what}: wrong wire type {wt}")


def _varints_into(acc: list[int], buf: bytes, wt: int, val, what: str) -> None:
    if wt == _VARINT:
        acc.append(val)  # type: ignore[arg-type]
    elif wt == _LEN:
        pos, end = val  # type: ignore[misc]
        while pos < end:
            x, pos = _read_varint(buf, pos, end)
            acc.append(x)
    else:
        raise DecodeError(f"{what}: wrong wire type {wt}")


def _dec_joint_values(buf: bytes, a: int, b: int, what: str) -> tuple[float, ...]:
    # fast path: the SDK's own layout (7 x tag 0x09 + double)
    if b - a == _UNPACKED7.size:
        vals = _UNPACKED7.unpack_from(buf, a)
        if vals[0::2] == _KEYS7:
            return _finite_doubles(vals[1::2], what)
    acc: list[float] = []
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _doubles_into(acc, buf, wt, val, what)
            if len(acc) > NUM_JOINTS:
                raise DecodeError(f"{what}: more than {NUM_JOINTS} values")
    if len(acc) != NUM_JOINTS:
        # the SDK's decoder keeps a running index modulo 7: any other count shifts every later message
        raise DecodeError(f"{what}: {len(acc)} values (exactly {NUM_JOINTS})")
    return _finite_doubles(tuple(acc), what)


def _dec_timestamp(buf: bytes, a: int, b: int, what: str) -> TimeStamp:
    sec = nsec = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), what)
            sec = _uint32(val)  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_VARINT,), what)
            nsec = _uint32(val)  # type: ignore[arg-type]
    if sec is None or nsec is None:
        raise DecodeError(f"{what}: missing required sec/nanosec")
    return TimeStamp(sec, nsec)


def _dec_string(buf: bytes, val, what: str) -> str:
    a, b = val
    if b - a > MAX_STRING_BYTES:
        raise DecodeError(f"{what}: string of {b - a} bytes (at most {MAX_STRING_BYTES})")
    try:
        return bytes(buf[a:b]).decode("utf-8")
    except UnicodeDecodeError:
        raise DecodeError(f"{what}: not UTF-8") from None


def _bounded(acc: list, bound: int, what: str) -> tuple:
    if len(acc) > bound:
        raise DecodeError(f"{what}: {len(acc)} elements (at most {bound})")
    return tuple(acc)


def _finite_doubles(vals: tuple, what: str) -> tuple:
    for x in vals:
        if x - x != 0.0:  # NaN or +-inf (x - x is NaN for both); cheaper than math.isfinite per value
            raise DecodeError(f"{what}: non-finite value {x!r}")
    return vals


def _finite(x: float, what: str) -> float:
    if x - x != 0.0:
        raise DecodeError(f"{what}: non-finite value {x!r}")
    return x


def _dec_cartesian_vector(buf: bytes, a: int, b: int, what: str) -> tuple[float, ...]:
    acc: list[float] = []
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _doubles_into(acc, buf, wt, val, what)
    return _finite_doubles(_bounded(acc, MAX_CARTESIAN_ELEMENTS, what), what)


def _dec_transformation(buf: bytes, a: int, b: int, v: FriVersion, what: str):
    name = None
    acc: list[float] = []
    ts = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_LEN,), what)
            name = _dec_string(buf, val, f"{what}.name")
        elif fn == 2:
            _doubles_into(acc, buf, wt, val, what)
        elif fn == 3:
            _expect(wt, (_LEN,), what)
            ts = _dec_timestamp(buf, *val, f"{what}.timestamp")  # type: ignore[misc]
    if name is None:
        raise DecodeError(f"{what}: missing required name")
    if v.schema == 1:
        return Transformation(name, _finite_doubles(_bounded(acc, MAX_MATRIX_ELEMENTS, what), what), ts)
    return QuaternionTransformation(name, _finite_doubles(_bounded(acc, MAX_QUATERNION_ELEMENTS, what), what), ts)


def _dec_io(buf: bytes, a: int, b: int, what: str) -> IOValue:
    name = typ = direction = None
    digital = analog = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_LEN,), what)
            name = _dec_string(buf, val, f"{what}.name")
        elif fn == 2:
            _expect(wt, (_VARINT,), what)
            typ = _enum(IOType, val, f"{what}.type")  # type: ignore[arg-type]
        elif fn == 3:
            _expect(wt, (_VARINT,), what)
            direction = _enum(IODirection, val, f"{what}.direction")  # type: ignore[arg-type]
        elif fn == 4:
            _expect(wt, (_VARINT,), what)
            digital = val & 0xFFFFFFFFFFFFFFFF  # type: ignore[operator]
        elif fn == 5:
            _expect(wt, (_I64,), what)
            analog = _finite(val, f"{what}.analogValue")  # type: ignore[arg-type]
    if name is None or typ is None or direction is None:
        raise DecodeError(f"{what}: missing required name/type/direction")
    return IOValue(name, typ, direction, digital, analog)  # type: ignore[arg-type]


def _dec_redundancy(buf: bytes, a: int, b: int, what: str) -> RedundancyInformation:
    strategy = value = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), what)
            strategy = _enum(RedundancyStrategy, val, f"{what}.strategy")  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_I64,), what)
            value = _finite(val, f"{what}.value")  # type: ignore[arg-type]
    if strategy is None or value is None:
        raise DecodeError(f"{what}: missing required strategy/value")
    return RedundancyInformation(strategy, value)  # type: ignore[arg-type]


def _dec_header(buf: bytes, a: int, b: int) -> Header:
    mid = seq = refl = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), "header.messageIdentifier")
            mid = _uint32(val)  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_VARINT,), "header.sequenceCounter")
            seq = _uint32(val)  # type: ignore[arg-type]
        elif fn == 3:
            _expect(wt, (_VARINT,), "header.reflectedSequenceCounter")
            refl = _uint32(val)  # type: ignore[arg-type]
    if mid is None or seq is None or refl is None:
        raise DecodeError("header: missing a required field")
    return Header(mid, seq, refl)


def _dec_end_of(buf: bytes, a: int, b: int) -> EndOfMessage:
    length = crc = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), "endOfMessageData.messageLength")
            length = _int32(val)  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_LEN,), "endOfMessageData.messageChecksum")
            crc = 0
            for fn2, wt2, val2 in _fields(buf, *val):  # type: ignore[misc]
                if fn2 == 1:
                    _expect(wt2, (_VARINT,), "Checksum.crc32")
                    crc = _int32(val2)  # type: ignore[arg-type]
    return EndOfMessage(length, crc)


def _len_field(wt: int, val, what: str) -> tuple[int, int]:
    if wt != _LEN:
        raise DecodeError(f"{what}: wrong wire type {wt}")
    return val


def _dec_monitor_data(buf: bytes, a: int, b: int, v: FriVersion) -> MonitorData:
    kw: dict = {}
    ios: list[IOValue] = []
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            kw["measured_joint_position"] = _dec_joint_values(buf, *_len_field(wt, val, "measuredJointPosition"), "measuredJointPosition")
        elif fn == 2:
            kw["measured_torque"] = _dec_joint_values(buf, *_len_field(wt, val, "measuredTorque"), "measuredTorque")
        elif fn == 3 and v.schema == 1:
            kw["commanded_joint_position"] = _dec_joint_values(buf, *_len_field(wt, val, "commandedJointPosition"), "commandedJointPosition")
        elif fn == 4:
            kw["commanded_torque"] = _dec_joint_values(buf, *_len_field(wt, val, "commandedTorque"), "commandedTorque")
        elif fn == 5:
            kw["external_torque"] = _dec_joint_values(buf, *_len_field(wt, val, "externalTorque"), "externalTorque")
        elif fn == 6 and v.schema == 2:
            kw["external_force"] = _dec_cartesian_vector(buf, *_len_field(wt, val, "externalForce"), "externalForce")
        elif fn == 8:
            ios.append(_dec_io(buf, *_len_field(wt, val, "readIORequest"), "readIORequest"))
        elif fn == 9 and v.schema == 2:
            kw["measured_cartesian_pose"] = _dec_transformation(buf, *_len_field(wt, val, "measuredCartesianPose"), v, "measuredCartesianPose")
        elif fn == 10 and v.schema == 2:
            kw["measured_redundancy_information"] = _dec_redundancy(buf, *_len_field(wt, val, "measuredRedundancyInformation"), "measuredRedundancyInformation")
        elif fn == 15:
            kw["timestamp"] = _dec_timestamp(buf, *_len_field(wt, val, "monitorData.timestamp"), "monitorData.timestamp")
    kw["read_io_request"] = _bounded(ios, MAX_IO_VALUES, "readIORequest")
    return MonitorData(**kw)


def _dec_ipo_data(buf: bytes, a: int, b: int, v: FriVersion) -> IpoData:
    kw: dict = {}
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            kw["joint_position"] = _dec_joint_values(buf, *_len_field(wt, val, "ipoData.jointPosition"), "ipoData.jointPosition")
        elif fn == 2 and v.schema == 2:
            kw["cartesian_pose"] = _dec_transformation(buf, *_len_field(wt, val, "ipoData.cartesianPose"), v, "ipoData.cartesianPose")
        elif fn == 3 and v.schema == 2:
            kw["redundancy_information"] = _dec_redundancy(buf, *_len_field(wt, val, "ipoData.redundancyInformation"), "ipoData.redundancyInformation")
        elif fn == 10:
            _expect(wt, (_VARINT,), "ipoData.clientCommandMode")
            mode = _enum(ClientCommandMode, val, "ipoData.clientCommandMode")
            if mode == ClientCommandMode.CARTESIAN_POSE and v.schema != 2:
                raise DecodeError(f"ipoData.clientCommandMode: CARTESIAN_POSE does not exist in FRI {v.name}")
            kw["client_command_mode"] = mode
        elif fn == 11:
            _expect(wt, (_VARINT,), "ipoData.overlayType")
            kw["overlay_type"] = _enum(OverlayType, val, "ipoData.overlayType")
        elif fn == 12:
            _expect(wt, (_I64,), "ipoData.trackingPerformance")
            kw["tracking_performance"] = _finite(val, "ipoData.trackingPerformance")  # type: ignore[arg-type]
    return IpoData(**kw)


def _dec_robot_info(buf: bytes, a: int, b: int) -> RobotInfo:
    kw: dict = {}
    drives: list[int] = []
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), "robotInfo.numberOfJoints")
            kw["number_of_joints"] = _int32(val)  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_VARINT,), "robotInfo.safetyState")
            kw["safety_state"] = _enum(SafetyState, val, "robotInfo.safetyState")
        elif fn == 5:
            _varints_into(drives, buf, wt, val, "robotInfo.driveState")
            if len(drives) > MAX_DRIVE_STATES:
                raise DecodeError(f"robotInfo.driveState: more than {MAX_DRIVE_STATES} values")
        elif fn == 6:
            _expect(wt, (_VARINT,), "robotInfo.operationMode")
            kw["operation_mode"] = _enum(OperationMode, val, "robotInfo.operationMode")
        elif fn == 7:
            _expect(wt, (_VARINT,), "robotInfo.controlMode")
            kw["control_mode"] = _enum(ControlMode, val, "robotInfo.controlMode")
    kw["drive_state"] = tuple(_enum(DriveState, d, "robotInfo.driveState") for d in drives)
    return RobotInfo(**kw)


def _dec_connection_info(buf: bytes, a: int, b: int) -> ConnectionInfo:
    state = quality = period = mult = None
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            _expect(wt, (_VARINT,), "connectionInfo.sessionState")
            state = _enum(SessionState, val, "connectionInfo.sessionState")  # type: ignore[arg-type]
        elif fn == 2:
            _expect(wt, (_VARINT,), "connectionInfo.quality")
            quality = _enum(ConnectionQuality, val, "connectionInfo.quality")  # type: ignore[arg-type]
        elif fn == 3:
            _expect(wt, (_VARINT,), "connectionInfo.sendPeriod")
            period = _uint32(val)  # type: ignore[arg-type]
        elif fn == 4:
            _expect(wt, (_VARINT,), "connectionInfo.receiveMultiplier")
            mult = _uint32(val)  # type: ignore[arg-type]
    if state is None or quality is None:
        raise DecodeError("connectionInfo: missing required sessionState/quality")
    return ConnectionInfo(state, quality, period, mult)


def _dec_command_data(buf: bytes, a: int, b: int, v: FriVersion) -> CommandData:
    kw: dict = {}
    trafos: list = []
    ios: list[IOValue] = []
    for fn, wt, val in _fields(buf, a, b):
        if fn == 1:
            kw["joint_position"] = _dec_joint_values(buf, *_len_field(wt, val, "commandData.jointPosition"), "commandData.jointPosition")
        elif fn == 2:
            kw["cartesian_wrench_feed_forward"] = _dec_cartesian_vector(buf, *_len_field(wt, val, "cartesianWrenchFeedForward"), "cartesianWrenchFeedForward")
        elif fn == 3:
            kw["joint_torque"] = _dec_joint_values(buf, *_len_field(wt, val, "commandData.jointTorque"), "commandData.jointTorque")
        elif fn == 4:
            trafos.append(_dec_transformation(buf, *_len_field(wt, val, "commandedTransformations"), v, "commandedTransformations"))
        elif fn == 5:
            ios.append(_dec_io(buf, *_len_field(wt, val, "writeIORequest"), "writeIORequest"))
        elif fn == 6 and v.schema == 2:
            kw["cartesian_pose"] = _dec_transformation(buf, *_len_field(wt, val, "commandData.cartesianPose"), v, "commandData.cartesianPose")
        elif fn == 7 and v.schema == 2:
            kw["redundancy_information"] = _dec_redundancy(buf, *_len_field(wt, val, "commandData.redundancyInformation"), "commandData.redundancyInformation")
    kw["commanded_transformations"] = _bounded(trafos, MAX_TRANSFORMATIONS, "commandedTransformations")
    kw["write_io_request"] = _bounded(ios, MAX_IO_VALUES, "writeIORequest")
    return CommandData(**kw)


def _payload_of(data: bytes | bytearray | memoryview, v: FriVersion) -> bytes:
    if len(data) > MAX_DATAGRAM_BYTES:
        raise DecodeError(f"datagram of {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
    if v.framed:
        try:
            return unframe(data)
        except FramingError as e:
            raise DecodeError(str(e)) from None
    return bytes(data)


def decode_monitoring_payload(buf: bytes, version: str | FriVersion) -> MonitoringMessage:
    """A monitoring message from bare protobuf bytes (no 2.7 frame)."""
    v = get_version(version)
    kw: dict = {}
    trafos: list = []
    for fn, wt, val in _fields(buf, 0, len(buf)):
        if fn == 1:
            kw["header"] = _dec_header(buf, *_len_field(wt, val, "header"))
        elif fn == 2:
            kw["robot_info"] = _dec_robot_info(buf, *_len_field(wt, val, "robotInfo"))
        elif fn == 3:
            kw["monitor_data"] = _dec_monitor_data(buf, *_len_field(wt, val, "monitorData"), v)
        elif fn == 4:
            kw["connection_info"] = _dec_connection_info(buf, *_len_field(wt, val, "connectionInfo"))
        elif fn == 5:
            kw["ipo_data"] = _dec_ipo_data(buf, *_len_field(wt, val, "ipoData"), v)
        elif fn == 6:
            trafos.append(_dec_transformation(buf, *_len_field(wt, val, "requestedTransformations"), v, "requestedTransformations"))
        elif fn == 15 and v.has_end_of_message:
            kw["end_of_message_data"] = _dec_end_of(buf, *_len_field(wt, val, "endOfMessageData"))
    if "header" not in kw:
        raise DecodeError("monitoring message: missing required header")
    kw["requested_transformations"] = _bounded(trafos, MAX_TRANSFORMATIONS, "requestedTransformations")
    return MonitoringMessage(**kw)


def decode_command_payload(buf: bytes, version: str | FriVersion) -> CommandMessage:
    """A command message from bare protobuf bytes (no 2.7 frame)."""
    v = get_version(version)
    fast = _command_sdk(buf)
    if fast is not None:
        return fast
    return _decode_command_generic(buf, v)


def _command_sdk(buf: bytes) -> CommandMessage | None:
    """The SDK's joint reply read inline (the header, then nothing or commandData holding only a
    jointPosition of 7 x tag + double), else None: the generic decoder gives the same message
    for these bytes (tests/fri/test_fri_codec_fast_encode.py compares them on mutated replies)."""
    n = len(buf)
    if n < 2 or buf[0] != 0x0A or buf[1] >= 0x80 or 2 + buf[1] > n:
        return None
    b = 2 + buf[1]
    if b == n:
        return _new_command_message(_header_fast(buf, 2, b), None, None)
    if n - b == 67 and buf[b + 1:b + 4] == b"\x41\x0a\x3f" and buf[b] == 0x12:
        vals = _jv_sdk(buf, b + 4)
        if vals is not None:
            jp = _finite_doubles(vals, "commandData.jointPosition")
            return _new_command_message(_header_fast(buf, 2, b), _new_command_data(jp, None, None, (), (), None, None), None)
    return None


def _decode_command_generic(buf: bytes, v: FriVersion) -> CommandMessage:
    kw: dict = {}
    for fn, wt, val in _fields(buf, 0, len(buf)):
        if fn == 1:
            kw["header"] = _dec_header(buf, *_len_field(wt, val, "header"))
        elif fn == 2:
            kw["command_data"] = _dec_command_data(buf, *_len_field(wt, val, "commandData"), v)
        elif fn == 15 and v.has_end_of_message:
            kw["end_of_message_data"] = _dec_end_of(buf, *_len_field(wt, val, "endOfMessageData"))
    if "header" not in kw:
        raise DecodeError("command message: missing required header")
    return CommandMessage(**kw)


def decode_monitoring(data: bytes | bytearray | memoryview, version: str | FriVersion) -> MonitoringMessage:
    """One monitoring datagram (framed for 2.7) -> message; :class:`DecodeError` when damaged."""
    v = get_version(version)
    try:
        return decode_monitoring_payload(_payload_of(data, v), v)
    except (struct.error, IndexError) as e:  # defensive: every malformed input is a DecodeError
        raise DecodeError(f"malformed monitoring message: {e}") from None


def decode_command(data: bytes | bytearray | memoryview, version: str | FriVersion) -> CommandMessage:
    """One command datagram (framed for 2.7) -> message; :class:`DecodeError` when damaged."""
    v = get_version(version)
    try:
        return decode_command_payload(_payload_of(data, v), v)
    except (struct.error, IndexError) as e:
        raise DecodeError(f"malformed command message: {e}") from None


def all_finite(values) -> bool:
    """True when every value is a finite float (for checks before a command leaves)."""
    return all(math.isfinite(x) for x in values)


# --------------------------------------------------------------------------------------------
# the per-cycle decoder (issue #11: the 1 kHz reply path)

_MON_NAMES = {2: "robotInfo", 3: "monitorData", 4: "connectionInfo", 5: "ipoData"}
_new_header = fast_constructor(Header)
_new_timestamp = fast_constructor(TimeStamp)
_new_monitor_data = fast_constructor(MonitorData)
_new_ipo_data = fast_constructor(IpoData)
_new_monitoring = fast_constructor(MonitoringMessage)
_new_quaternion = fast_constructor(QuaternionTransformation)
_new_redundancy = fast_constructor(RedundancyInformation)
_new_command_data = fast_constructor(CommandData)
_new_command_message = fast_constructor(CommandMessage)


class MonitoringDecoder:
    """:func:`decode_monitoring` for one link, several times faster on a controller's steady
    stream, with the SAME result and the SAME errors for every input (tests/fri prove it by
    comparing both on the codec corpus and on mutated datagrams):

    * a submessage whose bytes equal those of the previous good datagram (robotInfo and
      connectionInfo nearly always, ipoData and monitorData while the arm stands) is not decoded
      again: the decoded value (immutable) is reused. Only a submessage that decoded without
      error is remembered, so a memo never lets an unchecked value through;
    * ``monitorData`` and ``ipoData`` in the SDK's own layout (each JointValues as 7 x tag 0x09 +
      double, one-byte enums, the timestamp) are read inline with one fixed struct per
      JointValues; any other layout (packed values, IO, Cartesian poses, an unknown field) goes
      to the generic decoder for that submessage.

    * before all that, a datagram in a LEARNED layout (see "learned layouts" below: the same
      size and every structure bit equal to a datagram that decoded before; up to
      ``_MAX_LAYOUTS`` of them) is read with one masked integer compare, the 2.7 CRC, one
      struct for all its doubles and one finiteness test of their sum: about 6 us instead of
      20-40 us for a whole controller datagram, and the same cost on both versions.

    Every bound and finiteness check of the generic decoder applies to each decoded value. Why
    by hand: the generic decoder builds a list of every field of every submessage (~60 per
    datagram), about 40 us per datagram, the largest part of the reply (measured in
    ``bench/fri_latency.py --stages``).

    ``layout_hits`` counts the datagrams read through a learned layout, ``layouts_learned`` the
    layouts learned (for the bench and the tests).
    """

    __slots__ = ("version", "_memo", "_schema1", "_framed", "_layouts", "layout_hits", "layouts_learned")

    def __init__(self, version: str | FriVersion) -> None:
        self.version = get_version(version)
        self._schema1 = self.version.schema == 1
        self._framed = self.version.framed
        self._memo: dict[int, tuple[bytes, object]] = {}
        self._layouts: dict[int, _Layout] = {}   # datagram size -> its learned layout
        self.layout_hits = 0
        self.layouts_learned = 0

    def decode(self, data: bytes | bytearray | memoryview) -> MonitoringMessage:
        lay = self._layouts.get(len(data))
        if lay is not None:
            if _from_bytes(data, "little") & lay.mask == lay.expect:
                if not self._framed or zlib.crc32(memoryview(data)[4:-4]) == _U32LE.unpack_from(data, len(data) - 4)[0]:
                    vals = lay.unpack(data)
                    s = sum(vals)
                    # every double finite: a NaN or an inf makes the sum NaN or +-inf; finite
                    # values whose sum overflows only cost the ordinary way (which accepts them)
                    if s - s == 0.0:
                        self.layout_hits += 1
                        return lay.build(data, vals)
                # a bad CRC or a non-finite value: the ordinary way raises the ordinary error
                return self._ordinary(data)
        msg = self._ordinary(data)
        learned = _learn_layout(data, msg, self.version)
        if learned is not None:
            layouts = self._layouts
            if len(layouts) >= _MAX_LAYOUTS and len(data) not in layouts:
                del layouts[next(iter(layouts))]   # the oldest
            layouts[len(data)] = learned
            self.layouts_learned += 1
        return msg

    def _ordinary(self, data) -> MonitoringMessage:
        try:
            return self._decode(_payload_of(data, self.version))
        except (struct.error, IndexError) as e:
            raise DecodeError(f"malformed monitoring message: {e}") from None

    def _decode(self, buf: bytes) -> MonitoringMessage:
        v = self.version
        memo = self._memo
        header = robot = mon = conn = ipo = end = None
        trafos: list = []
        for fn, wt, val in _fields(buf, 0, len(buf)):
            if fn == 1:
                header = _header_fast(buf, *_len_field(wt, val, "header"))
            elif 2 <= fn <= 5:
                a, b = _len_field(wt, val, _MON_NAMES[fn])
                raw = buf[a:b]
                m = memo.get(fn)
                if m is not None and m[0] == raw:
                    obj = m[1]
                else:
                    if fn == 3:
                        obj = self._monitor_data(raw)
                    elif fn == 5:
                        obj = self._ipo_data(raw)
                    elif fn == 2:
                        obj = _dec_robot_info(raw, 0, len(raw))
                    else:
                        obj = _dec_connection_info(raw, 0, len(raw))
                    memo[fn] = (raw, obj)
                if fn == 2:
                    robot = obj
                elif fn == 3:
                    mon = obj
                elif fn == 4:
                    conn = obj
                else:
                    ipo = obj
            elif fn == 6:
                trafos.append(_dec_transformation(buf, *_len_field(wt, val, "requestedTransformations"), v,
                                                  "requestedTransformations"))
            elif fn == 15 and v.has_end_of_message:
                end = _dec_end_of(buf, *_len_field(wt, val, "endOfMessageData"))
        if header is None:
            raise DecodeError("monitoring message: missing required header")
        return _new_monitoring(header, robot, mon, conn, ipo,
                               _bounded(trafos, MAX_TRANSFORMATIONS, "requestedTransformations"), end)

    def _monitor_data(self, buf: bytes) -> MonitorData:
        """monitorData in the SDK layout (JointValues fields 1-5, timestamp 15), else generic."""
        end = len(buf)
        got: list = [None] * 6   # index = field number 1..5
        ts = force = cart = red = None
        pos = 0
        schema1 = self._schema1
        while pos < end:
            key = buf[pos]
            fn = key >> 3
            if key & 7 == 2 and 1 <= fn <= 5 and (fn != 3 or schema1) and pos + 65 <= end and buf[pos + 1] == 63:
                vals = _jv_sdk(buf, pos + 2)
                if vals is None:
                    return _dec_monitor_data(buf, 0, end, self.version)
                got[fn] = _finite_doubles(vals, _MD_NAMES[fn])
                pos += 65
            elif key == 0x7A and pos + 1 < end and buf[pos + 1] < 0x80:   # timestamp (field 15)
                n = buf[pos + 1]
                if pos + 2 + n > end:
                    raise DecodeError("truncated length-delimited field")
                ts = _timestamp_fast(buf, pos + 2, pos + 2 + n)
                pos += 2 + n
            elif schema1:
                return _dec_monitor_data(buf, 0, end, self.version)
            elif key == 0x32 and pos + 52 <= end and buf[pos + 1:pos + 4] == b"\x32\x0a\x30":
                # externalForce (2.x): a CartesianVector of 6 packed doubles
                force = _finite_doubles(_DOUBLES6.unpack_from(buf, pos + 4), "externalForce")
                pos += 52
            elif key == 0x4A:   # measuredCartesianPose (2.x)
                got_pose = _quaternion_sdk(buf, pos, end, "measuredCartesianPose")
                if got_pose is None:
                    return _dec_monitor_data(buf, 0, end, self.version)
                cart, pos = got_pose
            elif key == 0x52:   # measuredRedundancyInformation (2.x)
                got_red = _redundancy_sdk(buf, pos, end, "measuredRedundancyInformation")
                if got_red is None:
                    return _dec_monitor_data(buf, 0, end, self.version)
                red, pos = got_red
            else:
                return _dec_monitor_data(buf, 0, end, self.version)
        return _new_monitor_data(got[1], got[2], got[3], got[4], got[5], force, (), cart, red, ts)

    def _ipo_data(self, buf: bytes) -> IpoData:
        """ipoData in the joint layout (jointPosition, one-byte enums, trackingPerformance), else generic."""
        end = len(buf)
        jp = mode = overlay = perf = cart = red = None
        pos = 0
        while pos < end:
            key = buf[pos]
            if key == 0x0A and pos + 65 <= end and buf[pos + 1] == 63:
                vals = _jv_sdk(buf, pos + 2)
                if vals is None:
                    return _dec_ipo_data(buf, 0, end, self.version)
                jp = _finite_doubles(vals, "ipoData.jointPosition")
                pos += 65
            elif (key == 0x50 or key == 0x58) and pos + 1 < end and buf[pos + 1] < 0x80:
                if key == 0x50:
                    mode = _enum(ClientCommandMode, buf[pos + 1], "ipoData.clientCommandMode")
                    if mode == ClientCommandMode.CARTESIAN_POSE and self._schema1:
                        raise DecodeError(f"ipoData.clientCommandMode: CARTESIAN_POSE does not exist in FRI {self.version.name}")
                else:
                    overlay = _enum(OverlayType, buf[pos + 1], "ipoData.overlayType")
                pos += 2
            elif key == 0x61 and pos + 9 <= end:
                perf = _finite(_DOUBLE.unpack_from(buf, pos + 1)[0], "ipoData.trackingPerformance")
                pos += 9
            elif key == 0x12 and not self._schema1:   # cartesianPose (2.x, CARTESIAN_POSE mode)
                got_pose = _quaternion_sdk(buf, pos, end, "ipoData.cartesianPose")
                if got_pose is None:
                    return _dec_ipo_data(buf, 0, end, self.version)
                cart, pos = got_pose
            elif key == 0x1A and not self._schema1:   # redundancyInformation (2.x)
                got_red = _redundancy_sdk(buf, pos, end, "ipoData.redundancyInformation")
                if got_red is None:
                    return _dec_ipo_data(buf, 0, end, self.version)
                red, pos = got_red
            else:
                return _dec_ipo_data(buf, 0, end, self.version)
        return _new_ipo_data(jp, cart, red, mode, overlay, perf)


_KEY_BYTES7 = bytes(_KEYS7)
_DOUBLES6 = struct.Struct("<6d")
_DOUBLES7 = struct.Struct("<7d")


def _quaternion_sdk(buf: bytes, pos: int, end: int, what: str) -> tuple[QuaternionTransformation, int] | None:
    """The QuaternionTransformation field at ``pos`` in the SDK layout (name "", 7 packed doubles,
    an optional timestamp) and the position after it, else None (the caller decodes generically)."""
    if pos + 62 > end:
        return None
    n = buf[pos + 1]
    a = pos + 2
    b = a + n
    if n >= 0x80 or b > end or buf[a:a + 4] != b"\x0a\x00\x12\x38":
        return None
    el = _finite_doubles(_DOUBLES7.unpack_from(buf, a + 4), what)
    if n == 60:
        return _new_quaternion("", el, None), b
    if n > 62 and buf[a + 60] == 0x1A and buf[a + 61] == n - 62:
        return _new_quaternion("", el, _timestamp_fast(buf, a + 62, b)), b
    return None


def _redundancy_sdk(buf: bytes, pos: int, end: int, what: str) -> tuple[RedundancyInformation, int] | None:
    """The RedundancyInformation field at ``pos`` in the SDK layout (a one-byte strategy, then the
    value) and the position after it, else None."""
    if pos + 13 > end or buf[pos + 1] != 11 or buf[pos + 2] != 0x08 or buf[pos + 3] >= 0x80 or buf[pos + 4] != 0x11:
        return None
    strategy = _enum(RedundancyStrategy, buf[pos + 3], f"{what}.strategy")
    return _new_redundancy(strategy, _finite(_DOUBLE.unpack_from(buf, pos + 5)[0], f"{what}.value")), pos + 13
_DOUBLES7_STRIDE9 = struct.Struct("<" + "xd" * NUM_JOINTS)   # the 7 doubles of the SDK layout, keys skipped


def _jv_sdk(buf: bytes, pos: int) -> tuple | None:
    """The 7 values of a JointValues payload at ``pos`` (63 bytes) in the SDK layout, else None."""
    if buf[pos:pos + 63:9] != _KEY_BYTES7:
        return None
    return _DOUBLES7_STRIDE9.unpack_from(buf, pos)


def _header_fast(buf: bytes, a: int, b: int) -> Header:
    """The header in the SDK layout (fields 1, 2, 3 in order, each once), else the generic decoder."""
    if b - a >= 6 and buf[a] == 0x08:
        mid, pos = _read_varint(buf, a + 1, b)
        if pos < b and buf[pos] == 0x10:
            seq, pos = _read_varint(buf, pos + 1, b)
            if pos < b and buf[pos] == 0x18:
                refl, pos = _read_varint(buf, pos + 1, b)
                if pos == b:
                    return _new_header(mid & 0xFFFFFFFF, seq & 0xFFFFFFFF, refl & 0xFFFFFFFF)
    return _dec_header(buf, a, b)


def _timestamp_fast(buf: bytes, a: int, b: int) -> TimeStamp:
    """The timestamp in the SDK layout (sec, then nanosec), else the generic decoder."""
    if b - a >= 4 and buf[a] == 0x08:
        sec, pos = _read_varint(buf, a + 1, b)
        if pos < b and buf[pos] == 0x10:
            nsec, pos = _read_varint(buf, pos + 1, b)
            if pos == b:
                return _new_timestamp(sec & 0xFFFFFFFF, nsec & 0xFFFFFFFF)
    return _dec_timestamp(buf, a, b, "monitorData.timestamp")


_MD_NAMES = (None, "measuredJointPosition", "measuredTorque", "commandedJointPosition", "commandedTorque", "externalTorque")


# --------------------------------------------------------------------------------------------
# learned layouts: a controller's steady stream read with one mask check and one struct
#
# A controller sends the same layout every cycle: the same fields in the same order, the same
# lengths, enums and states; only the doubles (joint values, torques, poses), the sequence
# counters and the timestamp change. After a datagram decoded the ordinary way, its layout is
# learned: which bytes are VALUES (the 8 bytes of each double; the low 7 bits of each byte of a
# counter or timestamp varint) and which are STRUCTURE (every other bit: keys, lengths, enums,
# states, robotInfo, connectionInfo, the continuation bits that fix each varint's length, the
# 2.7 length prefix). A later datagram of the same size whose structure bits are all equal
# (one masked compare of the whole datagram as an integer) has, byte for byte, the structure
# the generic decoder walked for the learned one, so it decodes to the learned message with
# only the values replaced; the values get every check the generic decoder gives them: each
# double finite, each counter the low 32 bits of its varint, the 2.7 CRC. Anything else
# (another size, any structure bit changed, a bad CRC, a non-finite double) goes the ordinary
# way, which raises the ordinary error or returns the message (and learns its layout).

_from_bytes = int.from_bytes
_MAX_LAYOUTS = 8   # a timestamp's nanosec varint alone takes 3 lengths in a second; states a few more


def _walk(buf, a: int, b: int) -> list[tuple[int, int, int, int]] | None:
    """(field number, wire type, first byte of the value, end of the value) of each field in
    ``buf[a:b]``; for a varint the value bytes are the varint's own. None when malformed (the
    layout is then not learned; the generic decoder decided what the datagram is)."""
    out = []
    pos = a
    while pos < b:
        try:
            key, pos = _read_varint(buf, pos, b)
        except DecodeError:
            return None
        fn, wt = key >> 3, key & 7
        if wt == _VARINT:
            start = pos
            while pos < b and buf[pos] & 0x80:
                pos += 1
            pos += 1
            if pos > b or pos - start > 10:
                return None
            out.append((fn, wt, start, pos))
        elif wt == _I64 or wt == _I32:
            n = 8 if wt == _I64 else 4
            if pos + n > b:
                return None
            out.append((fn, wt, pos, pos + n))
            pos += n
        elif wt == _LEN:
            try:
                n, pos = _read_varint(buf, pos, b)
            except DecodeError:
                return None
            if pos + n > b:
                return None
            out.append((fn, wt, pos, pos + n))
            pos += n
        else:
            return None
    return out


class _Layout:
    """One learned layout (see above): ``mask`` has the structure bits of a datagram of this
    size set, ``expect`` is the learned datagram's structure, ``unpack`` reads its value doubles
    in wire order; the rest says where each value goes (indexes into those doubles, (offset,
    length) of the value varints) and holds the learned message's constant parts."""

    __slots__ = ("mask", "expect", "unpack", "mid", "seq", "refl", "robot", "conn", "trafos", "end", "md", "ipo")

    def build(self, d, v: tuple) -> MonitoringMessage:
        """The message of datagram ``d`` (structure already compared) from its doubles ``v``
        (already checked finite)."""
        md = self.md
        if md is not None:
            k1, k2, k3, k4, k5, kf, cart, red, ts = md
            md = _new_monitor_data(
                None if k1 < 0 else v[k1:k1 + 7], None if k2 < 0 else v[k2:k2 + 7], None if k3 < 0 else v[k3:k3 + 7],
                None if k4 < 0 else v[k4:k4 + 7], None if k5 < 0 else v[k5:k5 + 7], None if kf < 0 else v[kf:kf + 6],
                (), None if cart is None else _layout_pose(d, v, cart),
                None if red is None else _new_redundancy(red[0], v[red[1]]),
                None if ts is None else _layout_ts(d, ts))
        ipo = self.ipo
        if ipo is not None:
            kj, cart, red, mode, overlay, kp = ipo
            ipo = _new_ipo_data(None if kj < 0 else v[kj:kj + 7], None if cart is None else _layout_pose(d, v, cart),
                                None if red is None else _new_redundancy(red[0], v[red[1]]), mode, overlay,
                                None if kp < 0 else v[kp])
        p, n = self.seq
        q, m = self.refl
        return _new_monitoring(_new_header(self.mid, _uvarint32(d, p, n), _uvarint32(d, q, m)), self.robot, md,
                               self.conn, ipo, self.trafos, self.end)


def _uvarint32(d, p: int, n: int) -> int:
    """The low 32 bits of the ``n``-byte varint at ``d[p]`` (its length is structure, already
    compared, so every byte but the last has its continuation bit set): the 7-bit groups of its
    first 5 bytes, as nanopb keeps them for a uint32. Counters of a 1 kHz stream have 3 bytes
    from 16 s to 35 min, 4 bytes to 74 h; nanoseconds 3 to 5."""
    if n == 3:
        return (d[p] & 0x7F) | (d[p + 1] & 0x7F) << 7 | d[p + 2] << 14
    if n == 4:
        return (d[p] & 0x7F) | (d[p + 1] & 0x7F) << 7 | (d[p + 2] & 0x7F) << 14 | d[p + 3] << 21
    x = _from_bytes(d[p:p + n if n < 5 else p + 5], "little")
    return ((x & 0x7F) | (x >> 1 & 0x3F80) | (x >> 2 & 0x1FC000) | (x >> 3 & 0xFE00000) | (x >> 4 & 0x7F0000000)) & _U32MAX


_U32MAX = 0xFFFFFFFF


def _layout_ts(d, ts: tuple[int, int, int, int]) -> TimeStamp:
    return _new_timestamp(_uvarint32(d, ts[0], ts[1]), _uvarint32(d, ts[2], ts[3]))


def _layout_pose(d, v: tuple, cart: tuple) -> QuaternionTransformation:
    k, ts = cart
    return _new_quaternion("", v[k:k + 7], None if ts is None else _layout_ts(d, ts))


class _LayoutPlan:
    """Collects a datagram's value positions while its layout is learned."""

    def __init__(self, size: int) -> None:
        self.mask = bytearray(b"\xff" * size)
        self.doubles: list[int] = []   # offsets of the value doubles, in wire order

    def double(self, off: int) -> int:
        self.mask[off:off + 8] = bytes(8)
        self.doubles.append(off)
        return len(self.doubles) - 1

    def varint(self, a: int, b: int) -> tuple[int, int]:
        for i in range(a, b):
            self.mask[i] = 0x80   # the continuation bits (the varint's length) stay structure
        return a, b - a

    def joint_values(self, d, a: int, b: int) -> int:
        """The first double's index of a JointValues in the SDK layout, else -1."""
        if b - a != 63 or bytes(d[a:b:9]) != _KEY_BYTES7:
            return -1
        first = self.double(a + 1)
        for j in range(1, NUM_JOINTS):
            self.double(a + 1 + 9 * j)
        return first

    def timestamp(self, d, a: int, b: int) -> tuple[int, int, int, int] | None:
        f = _walk(d, a, b)
        if f is None or len(f) != 2 or f[0][:2] != (1, _VARINT) or f[1][:2] != (2, _VARINT):
            return None
        return self.varint(f[0][2], f[0][3]) + self.varint(f[1][2], f[1][3])

    def pose(self, d, a: int, b: int) -> tuple | None:
        """A QuaternionTransformation in the SDK layout (name "", 7 packed doubles, optional timestamp)."""
        if b - a < 60 or bytes(d[a:a + 4]) != b"\x0a\x00\x12\x38":
            return None
        first = -1
        for j in range(MAX_QUATERNION_ELEMENTS):
            k = self.double(a + 4 + 8 * j)
            first = k if j == 0 else first
        if b - a == 60:
            return first, None
        rest = _walk(d, a + 60, b)
        if rest is None or len(rest) != 1 or rest[0][:2] != (3, _LEN):
            return None
        ts = self.timestamp(d, rest[0][2], rest[0][3])
        return None if ts is None else (first, ts)

    def redundancy(self, d, a: int, b: int, value) -> tuple | None:
        """RedundancyInformation in the SDK layout (a one-byte strategy, the value)."""
        if b - a != 11 or d[a] != 0x08 or d[a + 1] >= 0x80 or d[a + 2] != 0x11 or value is None:
            return None
        return value.strategy, self.double(a + 3)


def _learn_layout(d, msg: MonitoringMessage, v: FriVersion) -> _Layout | None:
    """The layout of datagram ``d`` (which decoded to ``msg`` the ordinary way), or None when
    it is not one a controller sends steadily (the SDK's layouts of header, monitorData and
    ipoData; robotInfo, connectionInfo and anything else at the top level are constant parts)."""
    base = 4 if v.framed else 0
    end = len(d) - base
    fields = _walk(d, base, end)
    if fields is None:
        return None
    plan = _LayoutPlan(len(d))
    lay = _Layout()
    lay.md = lay.ipo = lay.seq = None
    seen: set[int] = set()
    for fn, wt, a, b in fields:
        if fn not in (1, 3, 5):
            continue   # robotInfo, connectionInfo, transformations, endOfMessageData: constant parts
        if wt != _LEN or fn in seen:
            return None
        seen.add(fn)
        if fn == 1:
            f = _walk(d, a, b)
            if f is None or [x[:2] for x in f] != [(1, _VARINT), (2, _VARINT), (3, _VARINT)]:
                return None
            lay.seq = plan.varint(f[1][2], f[1][3])
            lay.refl = plan.varint(f[2][2], f[2][3])
        elif fn == 3:
            lay.md = _plan_monitor(plan, d, a, b, v, msg.monitor_data)
            if lay.md is None:
                return None
        else:
            lay.ipo = _plan_ipo(plan, d, a, b, v, msg.ipo_data)
            if lay.ipo is None:
                return None
    if lay.seq is None:
        return None
    if v.framed:   # the CRC is a value (checked on its own); the length prefix is structure
        plan.mask[-4:] = bytes(4)
    lay.mask = _from_bytes(plan.mask, "little")
    lay.expect = _from_bytes(d, "little") & lay.mask
    fmt, at = ["<"], 0
    for off in plan.doubles:
        fmt.append(f"{off - at}xd" if off > at else "d")
        at = off + 8
    lay.unpack = struct.Struct("".join(fmt)).unpack_from
    lay.mid = msg.header.message_identifier
    lay.robot, lay.conn = msg.robot_info, msg.connection_info
    lay.trafos, lay.end = msg.requested_transformations, msg.end_of_message_data
    # the learned datagram must come out of its own layout as it came out of the decoder
    return lay if lay.build(d, lay.unpack(d)) == msg else None


def _plan_monitor(plan: _LayoutPlan, d, a: int, b: int, v: FriVersion, md: MonitorData) -> tuple | None:
    f = _walk(d, a, b)
    if f is None or md is None or md.read_io_request:
        return None
    jv = [-1] * 6
    kf = -1
    cart = red = ts = None
    seen: set[int] = set()
    for fn, wt, x, y in f:
        if fn in seen:
            return None
        seen.add(fn)
        if 1 <= fn <= 5 and wt == _LEN and (fn != 3 or v.schema == 1):
            jv[fn] = plan.joint_values(d, x, y)
            if jv[fn] < 0:
                return None
        elif fn == 15 and wt == _LEN:
            ts = plan.timestamp(d, x, y)
            if ts is None:
                return None
        elif v.schema == 2 and fn == 6 and wt == _LEN and y - x == 50 and d[x] == 0x0A and d[x + 1] == 0x30:
            kf = plan.double(x + 2)
            for j in range(1, MAX_CARTESIAN_ELEMENTS):
                plan.double(x + 2 + 8 * j)
        elif v.schema == 2 and fn == 9 and wt == _LEN:
            cart = plan.pose(d, x, y)
            if cart is None:
                return None
        elif v.schema == 2 and fn == 10 and wt == _LEN:
            red = plan.redundancy(d, x, y, md.measured_redundancy_information)
            if red is None:
                return None
        else:
            return None
    return (jv[1], jv[2], jv[3], jv[4], jv[5], kf, cart, red, ts)


def _plan_ipo(plan: _LayoutPlan, d, a: int, b: int, v: FriVersion, ipo: IpoData) -> tuple | None:
    f = _walk(d, a, b)
    if f is None or ipo is None:
        return None
    kj = kp = -1
    cart = red = None
    seen: set[int] = set()
    for fn, wt, x, y in f:
        if fn in seen:
            return None
        seen.add(fn)
        if fn == 1 and wt == _LEN:
            kj = plan.joint_values(d, x, y)
            if kj < 0:
                return None
        elif (fn == 10 or fn == 11) and wt == _VARINT:
            pass   # clientCommandMode, overlayType: structure (the learned message's members)
        elif fn == 12 and wt == _I64:
            kp = plan.double(x)
        elif v.schema == 2 and fn == 2 and wt == _LEN:
            cart = plan.pose(d, x, y)
            if cart is None:
                return None
        elif v.schema == 2 and fn == 3 and wt == _LEN:
            red = plan.redundancy(d, x, y, ipo.redundancy_information)
            if red is None:
                return None
        else:
            return None
    return (kj, cart, red, ipo.client_command_mode, ipo.overlay_type, kp)
