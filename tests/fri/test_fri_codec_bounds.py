"""The codec enforces the SDK's static bounds and never lets a non-finite double through, and the
fuzz tests check the decoded VALUES: the mutated payload is re-framed with a valid CRC, so the
mutation reaches the protobuf decoder instead of dying at the frame check."""

from __future__ import annotations

import dataclasses
import math
import random
import struct

import pytest

from vistad.io.fri import codec
from vistad.io.fri.codec import DecodeError, EncodeError
from vistad.io.fri.framing import frame, unframe
from vistad.io.fri.messages import (
    COMMAND_MESSAGE_ID,
    NUM_JOINTS,
    CommandData,
    CommandMessage,
    DriveState,
    Header,
    IOValue,
    MonitoringMessage,
    QuaternionTransformation,
    RedundancyInformation,
    RobotInfo,
    Transformation,
)

from .test_fri_codec import _full_monitoring

VERSIONS = ["1.15", "2.7"]


def _payload(version: str, msg: MonitoringMessage | None = None) -> bytes:
    return codec.encode_monitoring_payload(msg or _full_monitoring(version), version)


def _datagram(payload: bytes, version: str) -> bytes:
    """The wire form of a payload: re-framed with a VALID length and CRC for 2.7."""
    return frame(payload) if version == "2.7" else payload


def _joint_values_raw(values) -> bytes:
    return b"".join(b"\x09" + struct.pack("<d", v) for v in values)


def _monitor_with_measured(version: str, inner: bytes) -> bytes:
    """A monitoring payload whose monitorData.measuredJointPosition carries ``inner`` verbatim."""
    hdr = codec.encode_monitoring_payload(MonitoringMessage(Header(0x245142, 1, 0)), version)
    md = bytearray()
    codec._put_bytes(md, 1, inner)
    out = bytearray(hdr)
    codec._put_bytes(out, 3, md)
    return bytes(out)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("count", [0, 1, 6, 8, 14])
def test_joint_values_must_have_exactly_7(version, count):
    data = _datagram(_monitor_with_measured(version, _joint_values_raw([0.1] * count)), version)
    with pytest.raises(DecodeError, match="exactly 7|more than 7"):
        codec.decode_monitoring(data, version)
    # packed form too
    packed = bytearray()
    codec._put_bytes(packed, 1, struct.pack(f"<{count}d", *([0.1] * count)))
    packed = bytes(packed)
    with pytest.raises(DecodeError, match="exactly 7|more than 7"):
        codec.decode_monitoring(_datagram(_monitor_with_measured(version, packed), version), version)
    ok = _datagram(_monitor_with_measured(version, _joint_values_raw([0.1] * 7)), version)
    assert codec.decode_monitoring(ok, version).monitor_data.measured_joint_position == (0.1,) * 7


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_doubles_are_decode_errors_everywhere(version, bad):
    base = _full_monitoring(version)
    md, ipo = base.monitor_data, base.ipo_data
    q = list(md.measured_joint_position)
    q[3] = bad
    variants = [
        dataclasses.replace(base, monitor_data=dataclasses.replace(md, measured_joint_position=tuple(q))),
        dataclasses.replace(base, monitor_data=dataclasses.replace(md, external_torque=tuple(q))),
        dataclasses.replace(base, ipo_data=dataclasses.replace(ipo, joint_position=tuple(q))),
        dataclasses.replace(base, ipo_data=dataclasses.replace(ipo, tracking_performance=bad)),
        dataclasses.replace(base, monitor_data=dataclasses.replace(
            md, read_io_request=(dataclasses.replace(md.read_io_request[1], analog_value=bad),))),
    ]
    if version == "2.7":
        pose = list(ipo.cartesian_pose.element)
        pose[4] = bad
        variants += [
            dataclasses.replace(base, ipo_data=dataclasses.replace(
                ipo, cartesian_pose=QuaternionTransformation("", tuple(pose)))),
            dataclasses.replace(base, ipo_data=dataclasses.replace(
                ipo, redundancy_information=RedundancyInformation(ipo.redundancy_information.strategy, bad))),
            dataclasses.replace(base, monitor_data=dataclasses.replace(md, external_force=(0.0,) * 5 + (bad,))),
        ]
    else:
        m = list(base.requested_transformations[0].matrix)
        m[11] = bad
        variants.append(dataclasses.replace(base, requested_transformations=(Transformation("frame_a", tuple(m)),)))
    for msg in variants:
        data = codec.encode_monitoring(msg, version)   # the robot side may encode anything
        with pytest.raises(DecodeError, match="non-finite"):
            codec.decode_monitoring(data, version)


@pytest.mark.parametrize("version", VERSIONS)
def test_drive_state_is_bounded_to_7(version):
    base = _full_monitoring(version)
    for n, ok in ((7, True), (8, False), (30, False)):
        msg = dataclasses.replace(base, robot_info=RobotInfo(7, drive_state=(DriveState.ACTIVE,) * n))
        data = codec.encode_monitoring(msg, version)
        if ok:
            assert len(codec.decode_monitoring(data, version).robot_info.drive_state) == 7
        else:
            with pytest.raises(DecodeError, match="driveState"):
                codec.decode_monitoring(data, version)


@pytest.mark.parametrize("version", VERSIONS)
def test_a_command_with_nan_never_encodes(version):
    for cd in (CommandData(joint_position=(0.0,) * 6 + (math.nan,)),
               CommandData(joint_position=(0.0,) * 7, joint_torque=(math.inf,) + (0.0,) * 6),
               CommandData(joint_position=(0.0,) * 7, cartesian_wrench_feed_forward=(math.nan,) * 6)):
        with pytest.raises(EncodeError, match="non-finite"):
            codec.encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), cd), version)
    if version == "2.7":
        with pytest.raises(EncodeError, match="non-finite"):
            codec.encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, 0, 0), CommandData(
                cartesian_pose=QuaternionTransformation("", (0.0, 0.0, math.nan, 1.0, 0.0, 0.0, 0.0)),
                redundancy_information=RedundancyInformation(0, 0.0))), version)


def _check_values(msg: MonitoringMessage, version: str) -> None:
    """What every decoded message must satisfy, whatever bytes produced it."""

    def doubles(x):
        if isinstance(x, float):
            yield x
        elif isinstance(x, (tuple, list)):
            for y in x:
                yield from doubles(y)
        elif dataclasses.is_dataclass(x):
            for f in dataclasses.fields(x):
                yield from doubles(getattr(x, f.name))

    assert all(math.isfinite(v) for v in doubles(msg))
    md = msg.monitor_data
    if md is not None:
        for jv in (md.measured_joint_position, md.measured_torque, md.commanded_joint_position,
                   md.commanded_torque, md.external_torque):
            assert jv is None or len(jv) == NUM_JOINTS
        assert len(md.read_io_request) <= codec.MAX_IO_VALUES
        for io in md.read_io_request:
            assert isinstance(io, IOValue) and len(io.name.encode()) <= codec.MAX_STRING_BYTES
    if msg.ipo_data is not None and msg.ipo_data.joint_position is not None:
        assert len(msg.ipo_data.joint_position) == NUM_JOINTS
    if msg.robot_info is not None:
        assert len(msg.robot_info.drive_state) <= NUM_JOINTS
    assert len(msg.requested_transformations) <= codec.MAX_TRANSFORMATIONS
    for t in msg.requested_transformations:
        n = len(t.matrix) if isinstance(t, Transformation) else len(t.element)
        assert n <= (codec.MAX_MATRIX_ELEMENTS if version == "1.15" else codec.MAX_QUATERNION_ELEMENTS)
    # what was decoded is a message of this schema: it encodes, and decodes back to itself
    again = codec.encode_monitoring(msg, version)
    assert codec.decode_monitoring(again, version) == msg


@pytest.mark.parametrize("version", VERSIONS)
def test_fuzz_mutated_payloads_reach_the_decoder_and_decode_to_valid_values(version):
    payload = _payload(version)
    rng = random.Random(20261216 + len(version))
    outcomes = {"decoded": 0, "refused": 0}
    for _ in range(3000):
        b = bytearray(payload)
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        data = _datagram(bytes(b), version)
        if version == "2.7":
            assert unframe(data) == bytes(b)    # the frame is valid: only the decoder can refuse it
        try:
            msg = codec.decode_monitoring(data, version)
        except DecodeError:
            outcomes["refused"] += 1
            continue
        outcomes["decoded"] += 1
        _check_values(msg, version)
    # the mutations really reached the decoder: many decode (a value changed), many are refused
    assert outcomes["decoded"] > 300 and outcomes["refused"] > 300, outcomes


@pytest.mark.parametrize("version", VERSIONS)
def test_fuzz_a_mutated_joint_value_decodes_to_exactly_those_bytes_or_is_refused(version):
    """Mutate bytes inside one double of ipoData.jointPosition: the decoded value is exactly the
    double those 8 bytes spell when it is finite, and the datagram is refused when it is not."""
    msg = _full_monitoring(version)
    payload = _payload(version, msg)
    raw_q = _joint_values_raw(msg.ipo_data.joint_position)
    start = payload.index(raw_q, payload.index(b"\x2a"))   # ipoData (field 5) comes after monitorData
    rng = random.Random(7)
    seen = {"finite": 0, "refused": 0}
    for _ in range(2000):
        j = rng.randrange(NUM_JOINTS)
        off = start + 9 * j + 1      # skip the 0x09 tag of value j
        b = bytearray(payload)
        for _ in range(rng.randint(1, 3)):
            b[off + rng.randrange(8)] = rng.randrange(256)
        if rng.random() < 0.1:   # an all-ones exponent: NaN or inf, whatever the mantissa
            b[off + 7] |= 0x7F
            b[off + 6] |= 0xF0
        (expected,) = struct.unpack_from("<d", b, off)
        data = _datagram(bytes(b), version)
        if not math.isfinite(expected):
            with pytest.raises(DecodeError, match="non-finite"):
                codec.decode_monitoring(data, version)
            seen["refused"] += 1
            continue
        got = codec.decode_monitoring(data, version)
        q = list(msg.ipo_data.joint_position)
        q[j] = expected
        assert got.ipo_data.joint_position == tuple(q)
        assert got.monitor_data == msg.monitor_data     # nothing else changed
        seen["finite"] += 1
    assert seen["finite"] > 1000 and seen["refused"] > 5, seen


@pytest.mark.parametrize("version", VERSIONS)
def test_fuzz_command_payloads_decode_to_valid_values(version):
    cd = CommandData(joint_position=(0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7))
    if version == "2.7":
        cd = CommandData(cartesian_pose=QuaternionTransformation("", (1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)),
                         redundancy_information=RedundancyInformation(0, 0.25))
    payload = codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, 7, 8), cd), version)
    rng = random.Random(99)
    decoded = 0
    for _ in range(2000):
        b = bytearray(payload)
        b[rng.randrange(len(b))] = rng.randrange(256)
        try:
            m = codec.decode_command(_datagram(bytes(b), version), version)
        except DecodeError:
            continue
        decoded += 1
        c = m.command_data
        if c is not None:
            assert c.joint_position is None or (len(c.joint_position) == 7 and all(map(math.isfinite, c.joint_position)))
            if c.cartesian_pose is not None:
                assert len(c.cartesian_pose.element) <= 7 and all(map(math.isfinite, c.cartesian_pose.element))
    assert decoded > 200
