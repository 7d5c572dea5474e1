"""The per-link MonitoringDecoder (the 1 kHz reply path's decoder) gives exactly what
decode_monitoring gives: the same message for every good datagram, a DecodeError for every bad
one, with its memo of unchanged submessages live across a whole stream of mutated datagrams."""

from __future__ import annotations

import dataclasses
import math
import random
import struct

import pytest

from vistad.io.fri import codec
from vistad.io.fri.codec import DecodeError, MonitoringDecoder
from vistad.io.fri.framing import frame
from vistad.io.fri.messages import (
    MONITOR_MESSAGE_ID,
    ClientCommandMode,
    ConnectionInfo,
    ConnectionQuality,
    ControlMode,
    DriveState,
    Header,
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
)

from .test_fri_codec import _full_monitoring

VERSIONS = ["1.15", "2.7"]
Q = (0.1, 0.5, -0.2, -1.5, 0.05, 1.0, 0.3)


def _steady(version: str, i: int = 0, state: SessionState = SessionState.COMMANDING_ACTIVE) -> MonitoringMessage:
    """What a controller sends every cycle in joint mode: the layout the fast paths read."""
    q = tuple(x + 1e-3 * i for x in Q)
    tau = tuple(0.5 + 0.01 * ((i + j) % 5) for j in range(7))
    return MonitoringMessage(
        header=Header(MONITOR_MESSAGE_ID, 1000 + i, 999 + i),
        robot_info=RobotInfo(7, SafetyState.NORMAL_OPERATION, (DriveState.ACTIVE,) * 7, OperationMode.AUTOMATIC_MODE,
                             ControlMode.POSITION_CONTROLMODE),
        monitor_data=MonitorData(measured_joint_position=q, measured_torque=tau,
                                 commanded_joint_position=q if version == "1.15" else None, commanded_torque=tau,
                                 external_torque=tau, timestamp=TimeStamp(1_700_000_000 + i // 1000, 1_000_000 * (i % 1000))),
        connection_info=ConnectionInfo(state, ConnectionQuality.EXCELLENT, 1, 1),
        ipo_data=IpoData(joint_position=q, client_command_mode=ClientCommandMode.JOINT_POSITION,
                         overlay_type=OverlayType.JOINT, tracking_performance=1.0),
    )


def _steady_poses(version: str, i: int = 0, cartesian_mode: bool = False) -> MonitoringMessage:
    """The 2.7 layout with the Cartesian fields (as the simulated robot and a Sunrise controller send
    them): externalForce, measuredCartesianPose with its timestamp, the measured redundancy, and in
    CARTESIAN_POSE mode the IPO pose and redundancy; the fast paths read these too."""
    m = _steady(version, i)
    if version != "2.7":
        return m
    ts = m.monitor_data.timestamp
    pose = (500.0 + i, -20.0, 300.0 - 0.1 * i, 0.0, 0.6, 0.8, 0.0)
    md = dataclasses.replace(m.monitor_data, external_force=tuple(0.1 * j + 0.01 * i for j in range(6)),
                             measured_cartesian_pose=QuaternionTransformation("", pose, ts if i % 2 else None),
                             measured_redundancy_information=RedundancyInformation(RedundancyStrategy.E1, 0.3 + 1e-3 * i))
    ipo = m.ipo_data
    if cartesian_mode:
        ipo = dataclasses.replace(ipo, cartesian_pose=QuaternionTransformation("", pose),
                                  redundancy_information=RedundancyInformation(RedundancyStrategy.E1, 0.3),
                                  client_command_mode=ClientCommandMode.CARTESIAN_POSE)
    return dataclasses.replace(m, monitor_data=md, ipo_data=ipo)


def _wire(payload: bytes, version: str) -> bytes:
    return frame(payload) if version == "2.7" else payload


def _same(dec: MonitoringDecoder, data: bytes, version: str) -> str:
    """'ok' or 'error' when both decoders agree; fails the test when they do not."""
    try:
        want = codec.decode_monitoring(data, version)
    except DecodeError:
        want = None
    try:
        got = dec.decode(data)
    except DecodeError:
        got = None
    assert got == want, f"fast decoder disagrees on {data.hex()}"
    return "error" if want is None else "ok"


@pytest.mark.parametrize("version", VERSIONS)
def test_stream_of_steady_datagrams(version):
    dec = MonitoringDecoder(version)
    for i in range(300):
        data = codec.encode_monitoring(_steady(version, i % 7 if i % 3 else i), version)
        assert dec.decode(data) == codec.decode_monitoring(data, version)
    # the memo is in use (the unchanged robotInfo is reused) and still equal
    a = dec.decode(codec.encode_monitoring(_steady(version, 1), version))
    b = dec.decode(codec.encode_monitoring(_steady(version, 2), version))
    assert a.robot_info is b.robot_info and a.monitor_data != b.monitor_data


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("cartesian_mode", [False, True])
def test_stream_with_cartesian_fields_takes_the_fast_path(version, cartesian_mode, monkeypatch):
    dec = MonitoringDecoder(version)
    for i in range(50):
        data = codec.encode_monitoring(_steady_poses(version, i, cartesian_mode), version)
        assert dec.decode(data) == codec.decode_monitoring(data, version) == _steady_poses(version, i, cartesian_mode)
    if version == "2.7":   # read inline: the generic submessage decoders are not called
        def no(*a, **k):
            raise AssertionError("generic decoder called")

        monkeypatch.setattr(codec, "_dec_monitor_data", no)
        monkeypatch.setattr(codec, "_dec_ipo_data", no)
        for i in range(50, 60):
            assert dec.decode(codec.encode_monitoring(_steady_poses(version, i, cartesian_mode), version)) == \
                _steady_poses(version, i, cartesian_mode)


@pytest.mark.parametrize("version", VERSIONS)
def test_full_message_with_io_and_poses(version):
    dec = MonitoringDecoder(version)
    msg = _full_monitoring(version)
    data = codec.encode_monitoring(msg, version)
    assert dec.decode(data) == msg
    assert dec.decode(data) == msg   # from the memo


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("where", ["measured_joint_position", "external_torque", "ipo"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_value_after_a_good_datagram_is_an_error(version, where, bad):
    """The memo never lets a changed submessage through unchecked."""
    dec = MonitoringDecoder(version)
    good = _steady(version, 1)
    assert dec.decode(codec.encode_monitoring(good, version)) == good
    sentinel = 12345.678   # encoded once, then overwritten with the non-finite value (encode refuses NaN)
    if where == "ipo":
        q = list(good.ipo_data.joint_position)
        q[3] = sentinel
        msg = dataclasses.replace(good, ipo_data=dataclasses.replace(good.ipo_data, joint_position=tuple(q)))
    else:
        q = list(getattr(good.monitor_data, where))
        q[3] = sentinel
        msg = dataclasses.replace(good, monitor_data=dataclasses.replace(good.monitor_data, **{where: tuple(q)}))
    payload = codec.encode_monitoring_payload(msg, version)
    assert payload.count(struct.pack("<d", sentinel)) == 1
    data = _wire(payload.replace(struct.pack("<d", sentinel), struct.pack("<d", bad)), version)
    with pytest.raises(DecodeError, match="non-finite"):
        dec.decode(data)
    with pytest.raises(DecodeError, match="non-finite"):
        codec.decode_monitoring(data, version)
    # the good datagram still decodes (the memo holds only submessages that decoded without error)
    assert dec.decode(codec.encode_monitoring(good, version)) == good


@pytest.mark.parametrize("version", VERSIONS)
def test_mutated_datagrams_agree(version):
    """Random byte flips, insertions and deletions of the protobuf payload (re-framed with a valid
    CRC for 2.7, so the mutation reaches the decoder), one decoder instance for the whole stream:
    the fast decoder returns the generic decoder's message or raises where it raises."""
    rng = random.Random(11)
    dec = MonitoringDecoder(version)
    seeds = [codec.encode_monitoring_payload(_steady(version, i), version) for i in range(4)]
    seeds.append(codec.encode_monitoring_payload(_full_monitoring(version), version))
    seeds += [codec.encode_monitoring_payload(_steady_poses(version, i, i == 2), version) for i in range(3)]
    counts = {"ok": 0, "error": 0}
    for n in range(6000):
        base = bytearray(rng.choice(seeds))
        for _ in range(rng.choice((1, 1, 1, 2, 3))):
            op = rng.random()
            k = rng.randrange(len(base))
            if op < 0.6:
                base[k] = rng.randrange(256)
            elif op < 0.8:
                base.insert(k, rng.randrange(256))
            else:
                del base[k]
        counts[_same(dec, _wire(bytes(base), version), version)] += 1
        if n % 5 == 0:   # interleave good datagrams, so the memo keeps changing
            counts[_same(dec, _wire(rng.choice(seeds), version), version)] += 1
    assert counts["ok"] > 500 and counts["error"] > 500, counts


@pytest.mark.parametrize("version", VERSIONS)
def test_layouts_the_fast_path_does_not_read(version):
    """Packed JointValues, fields out of order, a repeated field, a multi-byte enum varint: the
    fallback to the generic decoder gives the same message."""
    dec = MonitoringDecoder(version)
    msg = _steady(version, 3)
    payload = codec.encode_monitoring_payload(msg, version)
    hdr = codec.encode_monitoring_payload(MonitoringMessage(msg.header), version)
    # monitorData with packed measuredJointPosition
    packed = bytearray()
    codec._put_bytes(packed, 1, struct.pack("<7d", *msg.monitor_data.measured_joint_position))
    md = bytearray()
    codec._put_bytes(md, 1, packed)
    out = bytearray(hdr)
    codec._put_bytes(out, 3, md)
    # ipoData: overlayType before jointPosition, the mode as a padded (2-byte) varint
    ipo = bytearray(b"\x58\x01\x50\x81\x00")
    codec._put_bytes(ipo, 1, b"".join(b"\x09" + struct.pack("<d", v) for v in Q))
    codec._put_bytes(out, 5, ipo)
    for data in (payload, bytes(out), payload + payload):
        _same(dec, _wire(data, version), version)
    got = dec.decode(_wire(bytes(out), version))
    assert got.monitor_data.measured_joint_position == msg.monitor_data.measured_joint_position
    assert got.ipo_data.joint_position == Q and got.ipo_data.client_command_mode == ClientCommandMode.JOINT_POSITION


def test_fast_constructor_builds_the_same_frozen_object():
    from vistad.io.fri import messages as m

    cases = {
        m.Header: (1, 2, 3), m.TimeStamp: (4, 5),
        m.MonitorData: (Q, Q, None, Q, Q, None, (), None, None, m.TimeStamp(1, 2)),
        m.IpoData: (Q, None, None, ClientCommandMode.TORQUE, OverlayType.JOINT, 0.5),
        m.CommandData: (Q, None, (0.0,) * 7, (), (), None, None),
        m.CommandMessage: (m.Header(1, 2, 3), m.CommandData(Q), None),
        m.MonitoringMessage: (m.Header(1, 2, 3), None, None, None, None, (), None),
    }
    for cls, args in cases.items():
        made = m.fast_constructor(cls)(*args)
        assert type(made) is cls and made == cls(*args) and hash(made) == hash(cls(*args))
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(made, dataclasses.fields(cls)[0].name, None)
    with pytest.raises(TypeError):   # every field, no defaults
        m.fast_constructor(m.CommandData)(Q)
