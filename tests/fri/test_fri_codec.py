"""The FRI codec against golden bytes built by hand from FRI.md section 2, plus robustness."""

from __future__ import annotations

import random
import struct
import zlib

import pytest

from vistad.io.fri import codec
from vistad.io.fri.codec import DecodeError, EncodeError
from vistad.io.fri.framing import FramingError, frame, unframe
from vistad.io.fri.messages import (
    COMMAND_MESSAGE_ID,
    MONITOR_MESSAGE_ID,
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
)

Q = (0.1, -0.2, 0.3, -1.5, 0.05, 1.0, -0.7)
# varints written out by hand: 0x34001 -> 81 80 0d, 0x245142 -> c2 a2 91 01
CMD_ID_VARINT = bytes([0x81, 0x80, 0x0D])
MON_ID_VARINT = bytes([0xC2, 0xA2, 0x91, 0x01])


def _crc32_bitwise(data: bytes) -> int:
    """Reflected CRC-32 (poly 0xEDB88320, init and final xor 0xFFFFFFFF), as SDK 2.7 crc32.cpp."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _unpacked_joints(values) -> bytes:
    return b"".join(b"\x09" + struct.pack("<d", v) for v in values)


def test_1x_monitoring_reply_with_joint_position_is_the_77_byte_message():
    msg = CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 1), CommandData(joint_position=Q))
    header = b"\x0a\x08" + b"\x08" + CMD_ID_VARINT + b"\x10\x00" + b"\x18\x01"
    joints = _unpacked_joints(Q)                    # 7 x (tag 0x09 + 8 bytes) = 63
    command_data = b"\x12\x41" + b"\x0a\x3f" + joints  # commandData(2){ jointPosition(1){...} }
    expected = header + command_data
    got = codec.encode_command(msg, "1.15")
    assert len(expected) == 77
    assert got == expected
    assert codec.decode_command(got, "1.15") == msg


def test_27_header_only_reply_is_18_bytes_with_length_and_crc():
    msg = CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 1))
    payload = b"\x0a\x08\x08" + CMD_ID_VARINT + b"\x10\x00\x18\x01"
    expected = struct.pack("<I", 10) + payload + struct.pack("<I", _crc32_bitwise(payload))
    got = codec.encode_command(msg, "2.7")
    assert len(got) == 18
    assert got == expected
    assert _crc32_bitwise(payload) == zlib.crc32(payload)
    decoded = codec.decode_command(got, "2.7")
    assert decoded.command_data is None and decoded.header == msg.header


def test_monitoring_header_id_and_counters_bytes():
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, 300, 7),
                            connection_info=ConnectionInfo(SessionState.MONITORING_WAIT, ConnectionQuality.POOR, 5, 1))
    got = codec.encode_monitoring(msg, "1.15")
    # header{1: id, 2: 300 -> ac 02, 3: 7}, connectionInfo(4){1:1, 2:0, 3:5, 4:1}
    expected = (b"\x0a\x0a\x08" + MON_ID_VARINT + b"\x10\xac\x02\x18\x07"
                + b"\x22\x08\x08\x01\x10\x00\x18\x05\x20\x01")
    assert got == expected


def test_packed_and_unpacked_repeated_fields_on_the_wire():
    force = (1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    pose = (10.0, 20.0, 30.0, 1.0, 0.0, 0.0, 0.0)
    md = MonitorData(measured_joint_position=Q, external_force=force,
                     measured_cartesian_pose=QuaternionTransformation("", pose))
    ri = RobotInfo(drive_state=(DriveState.ACTIVE,) * 7)
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, 1, 0), robot_info=ri, monitor_data=md)
    raw = codec.encode_monitoring_payload(msg, "2.7")
    # driveState unpacked: tag 0x28 (field 5, varint) per element
    assert b"\x12\x0e" + b"\x28\x02" * 7 in raw
    # JointValues unpacked inside measuredJointPosition(1)
    assert b"\x0a\x3f" + _unpacked_joints(Q) in raw
    # CartesianVector packed: externalForce(6){ element(1) len 48 }
    assert b"\x32\x32\x0a\x30" + struct.pack("<6d", *force) in raw
    # QuaternionTransformation: name "" then element(2) packed len 56
    assert b"\x4a\x3c\x0a\x00\x12\x38" + struct.pack("<7d", *pose) in raw


def test_transformation_matrix_is_packed_in_1x():
    m = tuple(float(i) for i in range(12))
    cd = CommandData(commanded_transformations=(Transformation("tool", m),))
    raw = codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), cd), "1.15")
    assert b"\x0a\x04tool\x12\x60" + struct.pack("<12d", *m) in raw


def _full_monitoring(version: str) -> MonitoringMessage:
    v2 = version == "2.7"
    ts = TimeStamp(1700000000, 123456789)
    md = MonitorData(
        measured_joint_position=Q,
        measured_torque=tuple(x * 10 for x in Q),
        commanded_joint_position=None if v2 else Q,
        commanded_torque=(0.0,) * 7,
        external_torque=(0.5,) * 7,
        external_force=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0) if v2 else None,
        read_io_request=(IOValue("Grp.Io1", IOType.DIGITAL, IODirection.INPUT, digital_value=2**40),
                         IOValue("Grp.Io2", IOType.ANALOG, IODirection.OUTPUT, analog_value=-0.25)),
        measured_cartesian_pose=QuaternionTransformation("", (1.0, 2.0, 3.0, 0.0, 1.0, 0.0, 0.0), ts) if v2 else None,
        measured_redundancy_information=RedundancyInformation(RedundancyStrategy.E1, 0.3) if v2 else None,
        timestamp=ts,
    )
    ipo = IpoData(
        joint_position=Q,
        cartesian_pose=QuaternionTransformation("", (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)) if v2 else None,
        redundancy_information=RedundancyInformation(RedundancyStrategy.NONE, 0.0) if v2 else None,
        client_command_mode=ClientCommandMode.CARTESIAN_POSE if v2 else ClientCommandMode.JOINT_POSITION,
        overlay_type=OverlayType.CARTESIAN if v2 else OverlayType.JOINT,
        tracking_performance=0.75,
    )
    ri = RobotInfo(7, SafetyState.SAFETY_STOP_LEVEL_1, (DriveState.ACTIVE,) * 6 + (DriveState.TRANSITIONING,),
                   OperationMode.AUTOMATIC_MODE, ControlMode.JOINT_IMPEDANCE_CONTROLMODE)
    req = ((QuaternionTransformation("frame_a", (0.0,) * 7),) if v2
           else (Transformation("frame_a", tuple(float(i) for i in range(12)), ts),))
    return MonitoringMessage(
        header=Header(MONITOR_MESSAGE_ID, 4_000_000_000, 123),
        robot_info=ri, monitor_data=md,
        connection_info=ConnectionInfo(SessionState.COMMANDING_ACTIVE, ConnectionQuality.EXCELLENT, 2, 3),
        ipo_data=ipo, requested_transformations=req,
        end_of_message_data=None if v2 else EndOfMessage(-1, -5),
    )


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_full_monitoring_roundtrip(version):
    msg = _full_monitoring(version)
    data = codec.encode_monitoring(msg, version)
    assert codec.decode_monitoring(data, version) == msg


def test_command_roundtrip_27_cartesian_and_1x_everything():
    cd27 = CommandData(
        joint_position=Q, cartesian_wrench_feed_forward=(0.0,) * 6, joint_torque=(1.0,) * 7,
        commanded_transformations=(QuaternionTransformation("t", (0.0,) * 7),),
        write_io_request=(IOValue("G.O", IOType.BOOLEAN, IODirection.OUTPUT, digital_value=1),),
        cartesian_pose=QuaternionTransformation("", (500.0, 0.0, 300.0, 0.0, 1.0, 0.0, 0.0)),
        redundancy_information=RedundancyInformation(RedundancyStrategy.E1, 0.1))
    m = CommandMessage(Header(COMMAND_MESSAGE_ID, 5, 6), cd27)
    assert codec.decode_command(codec.encode_command(m, "2.7"), "2.7") == m
    cd1 = CommandData(joint_position=Q, joint_torque=(0.0,) * 7,
                      commanded_transformations=(Transformation("t", (1.0,) * 12),))
    m1 = CommandMessage(Header(COMMAND_MESSAGE_ID, 5, 6), cd1, EndOfMessage(77, None))
    assert codec.decode_command(codec.encode_command(m1, "1.15"), "1.15") == m1


def test_negative_int32_is_ten_bytes():
    raw = codec.encode_command_payload(
        CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), end_of_message_data=EndOfMessage(-1)), "1.15")
    assert raw.endswith(b"\x7a\x0b\x08" + b"\xff" * 9 + b"\x01")


def test_decoders_accept_packed_joint_values_and_unpacked_cartesian_elements():
    header = b"\x0a\x08\x08" + CMD_ID_VARINT + b"\x10\x00\x18\x01"
    packed_joints = b"\x0a\x3a" + b"\x0a\x38" + struct.pack("<7d", *Q)   # jointPosition{value packed}
    wrench = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    unpacked_wrench = b"".join(b"\x09" + struct.pack("<d", w) for w in wrench)
    body = packed_joints + b"\x12" + bytes([len(unpacked_wrench)]) + unpacked_wrench
    raw = header + b"\x12" + bytes([len(body)]) + body
    m = codec.decode_command(raw, "1.15")
    assert m.command_data.joint_position == Q
    assert m.command_data.cartesian_wrench_feed_forward == wrench
    # driveState packed (wire type 2) is accepted as well
    ri = b"\x2a\x03\x02\x02\x01"
    mon = b"\x0a\x09\x08" + MON_ID_VARINT + b"\x10\x01\x18\x00" + b"\x12" + bytes([len(ri)]) + ri
    d = codec.decode_monitoring(mon, "1.15")
    assert d.robot_info.drive_state == (DriveState.ACTIVE, DriveState.ACTIVE, DriveState.TRANSITIONING)


def test_version_specific_fields_are_refused_when_encoding_and_skipped_when_decoding():
    h = Header(MONITOR_MESSAGE_ID, 1, 0)
    with pytest.raises(EncodeError, match="commandedJointPosition"):
        codec.encode_monitoring(MonitoringMessage(h, monitor_data=MonitorData(commanded_joint_position=Q)), "2.7")
    with pytest.raises(EncodeError, match="cartesianPose"):
        codec.encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), CommandData(
            cartesian_pose=QuaternionTransformation("", (0.0,) * 7))), "1.15")
    with pytest.raises(EncodeError, match="endOfMessageData"):
        codec.encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), end_of_message_data=EndOfMessage(1)), "2.7")
    # a 1.x message decoded with the 2.7 schema: commandedJointPosition (field 3) is unknown
    raw1 = codec.encode_monitoring_payload(MonitoringMessage(h, monitor_data=MonitorData(
        measured_joint_position=Q, commanded_joint_position=Q)), "1.15")
    d = codec.decode_monitoring(frame(raw1), "2.7")
    assert d.monitor_data.commanded_joint_position is None and d.monitor_data.measured_joint_position == Q


def test_unknown_fields_are_skipped():
    base = codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, 2, 3)), "1.15")
    extra = b"\xb8\x06\x2a" + b"\xa2\x06\x02hi" + b"\xa9\x06" + b"\x00" * 8 + b"\xad\x06" + b"\x00" * 4
    m = codec.decode_command(base + extra, "1.15")
    assert m.header == Header(COMMAND_MESSAGE_ID, 2, 3)


@pytest.mark.parametrize("raw, what", [
    (b"\x12\x00", "missing required header"),
    (b"\x0a\x06\x08" + CMD_ID_VARINT + b"\x10\x00", "header: missing"),
    (b"\x0a\x07\x08" + MON_ID_VARINT + b"\x10\x00" + b"\x22\x04\x08\x01\x10\x00", "header: missing"),
    (b"\x0a\x09\x08" + MON_ID_VARINT + b"\x10\x00\x18", "truncated"),
])
def test_missing_required_fields_are_decode_errors(raw, what):
    with pytest.raises(DecodeError, match=what):
        codec.decode_monitoring(raw, "1.15")


def test_connection_info_without_quality_is_a_decode_error():
    raw = b"\x0a\x09\x08" + MON_ID_VARINT + b"\x10\x01\x18\x00" + b"\x22\x02\x08\x01"
    with pytest.raises(DecodeError, match="quality"):
        codec.decode_monitoring(raw, "1.15")


def test_bounds_and_sizes():
    h = Header(COMMAND_MESSAGE_ID, 0, 0)
    with pytest.raises(EncodeError, match="exactly 7"):
        codec.encode_command(CommandMessage(h, CommandData(joint_position=Q[:6])), "1.15")
    with pytest.raises(EncodeError, match="at most 6"):
        codec.encode_command(CommandMessage(h, CommandData(cartesian_wrench_feed_forward=(0.0,) * 7)), "1.15")
    with pytest.raises(EncodeError, match="at most 63"):
        codec.encode_command(CommandMessage(h, CommandData(write_io_request=(
            IOValue("x" * 64, IOType.BOOLEAN, IODirection.OUTPUT),))), "1.15")
    big = MonitoringMessage(
        Header(MONITOR_MESSAGE_ID, 0, 0),
        monitor_data=MonitorData(read_io_request=tuple(
            IOValue("G." + "x" * 61, IOType.ANALOG, IODirection.INPUT, analog_value=1.0) for _ in range(10))),
        requested_transformations=tuple(Transformation("f" * 63, (0.0,) * 12) for _ in range(5)))
    with pytest.raises(EncodeError, match="at most 1500"):
        codec.encode_monitoring(big, "1.15")
    with pytest.raises(DecodeError, match="1500"):
        codec.decode_monitoring(b"\x00" * 1501, "1.15")
    # 8 packed CartesianVector elements exceed the static bound of 6
    body = b"\x0a\x40" + struct.pack("<8d", *range(8))
    raw = b"\x0a\x08\x08" + CMD_ID_VARINT + b"\x10\x00\x18\x01" + b"\x12" + bytes([len(body) + 2]) + b"\x12" + bytes([len(body)]) + body
    with pytest.raises(DecodeError, match="at most 6"):
        codec.decode_command(raw, "1.15")


def test_framing_rejects_short_mismatched_and_corrupted():
    payload = b"\x0a\x08\x08" + CMD_ID_VARINT + b"\x10\x00\x18\x01"
    good = frame(payload)
    assert unframe(good) == payload
    with pytest.raises(FramingError, match="too short"):
        unframe(good[:7])
    with pytest.raises(FramingError, match="length field"):
        unframe(good + b"\x00")
    bad = bytearray(good)
    bad[6] ^= 0x01
    with pytest.raises(FramingError, match="CRC"):
        unframe(bytes(bad))


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_truncated_and_corrupted_datagrams_raise_only_decode_errors(version):
    data = codec.encode_monitoring(_full_monitoring(version), version)
    outcomes = {"ok": 0, "error": 0}
    for n in range(len(data)):
        try:
            codec.decode_monitoring(data[:n], version)
            outcomes["ok"] += 1
        except DecodeError:
            outcomes["error"] += 1
    if version == "2.7":
        assert outcomes["ok"] == 0   # every strict prefix breaks the frame
    assert outcomes["error"] > len(data) // 2
    rng = random.Random(1234)
    for _ in range(1500):
        b = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        if bytes(b) == data:
            continue
        try:
            codec.decode_monitoring(bytes(b), version)
        except DecodeError:
            pass
    # a single flipped bit anywhere in a 2.7 datagram is always caught (length or CRC)
    if version == "2.7":
        for i in range(len(data)):
            b = bytearray(data)
            b[i] ^= 1 << (i % 8)
            with pytest.raises(DecodeError):
                codec.decode_monitoring(bytes(b), version)


def test_unsupported_version_names_the_choices():
    with pytest.raises(ValueError, match="1.15"):
        codec.get_version("3.0")


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_the_preallocated_reply_encoder_is_byte_identical_to_the_message_encoder(version):
    from vistad.io.fri.codec import ReplyEncoder
    from vistad.io.fri.messages import COMMAND_MESSAGE_ID, CommandData, CommandMessage

    enc = ReplyEncoder(version)
    rng = random.Random(5)
    for _ in range(2000):
        seq = rng.choice([0, 1, 127, 128, 16383, 16384, 2**32 - 1, rng.randrange(2**32)])
        refl = rng.choice([0, 127, 128, rng.randrange(2**32)])
        joints = tuple(rng.uniform(-3.0, 3.0) for _ in range(7)) if rng.random() < 0.8 else None
        extra = rng.choice([None, "torque", "wrench"]) if joints else None
        cd = None if joints is None else CommandData(
            joint_position=joints, joint_torque=(0.0,) * 7 if extra == "torque" else None,
            cartesian_wrench_feed_forward=(0.0,) * 6 if extra == "wrench" else None)
        ref = codec.encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, seq, refl), cd), version)
        assert enc.encode(seq, refl, joints, extra) == ref
    # the golden 77-byte 1.x joint reply comes out of it too
    if version == "1.15":
        assert len(enc.encode(0, 1, Q)) == 77
    with pytest.raises(EncodeError, match="non-finite"):
        enc.encode(0, 0, (0.0,) * 6 + (float("nan"),))
    with pytest.raises(EncodeError, match="exactly 7"):
        enc.encode(0, 0, (0.0,) * 6)
