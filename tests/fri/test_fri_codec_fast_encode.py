"""The encoder's fast paths (issue #18: the simulated robot encodes a monitoring message per
cycle) give the generic encoder's bytes: 7 plain floats in one pack, the remembered encoding of
the last robotInfo / connectionInfo object, one-byte keys and lengths."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from vistad.io.fri import codec
from vistad.io.fri.messages import (
    ConnectionInfo,
    ConnectionQuality,
    ControlMode,
    DriveState,
    OperationMode,
    RobotInfo,
    SafetyState,
    SessionState,
)


def _generic_joint_values(values) -> bytes:
    return b"".join(b"\x09" + struct.pack("<d", float(v)) for v in values)


@pytest.mark.parametrize("values", [
    (0.1, -0.0, 0.0, 1e-300, -2.5, 3.0, 1e300),
    tuple(np.linspace(-1, 1, 7)),                    # numpy float64 (a float subclass: the loop path)
    [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7],            # a list
    (1, 2, 3, 4, 5, 6, 7),                          # ints
])
def test_joint_values_fast_path_is_the_generic_encoding(values):
    assert codec._joint_values(values, "x") == _generic_joint_values(values)


def test_joint_values_count_is_still_enforced():
    with pytest.raises(codec.EncodeError, match="exactly 7"):
        codec._joint_values((0.0,) * 6, "x")


def _robot_info(safety=SafetyState.NORMAL_OPERATION, drives=(DriveState.ACTIVE,) * 7) -> RobotInfo:
    return RobotInfo(7, safety, drives, OperationMode.AUTOMATIC_MODE, ControlMode.POSITION_CONTROLMODE)


def test_remembered_robot_and_connection_info_follow_every_change():
    a, b = _robot_info(), _robot_info(SafetyState.SAFETY_STOP_LEVEL_1)
    assert codec._robot_info_bytes(a) == codec._enc_robot_info(a)
    assert codec._robot_info_bytes(a) == codec._enc_robot_info(a)      # from the memo
    assert codec._robot_info_bytes(b) == codec._enc_robot_info(b) != codec._enc_robot_info(a)
    assert codec._robot_info_bytes(a) == codec._enc_robot_info(a)
    # a mutable driveState list is never remembered: a change to it shows at once
    drives = [DriveState.ACTIVE] * 7
    m = _robot_info(drives=drives)
    first = codec._robot_info_bytes(m)
    drives[3] = DriveState.OFF
    assert codec._robot_info_bytes(m) == codec._enc_robot_info(m) != first
    c1 = ConnectionInfo(SessionState.COMMANDING_ACTIVE, ConnectionQuality.EXCELLENT, 10, 1)
    c2 = ConnectionInfo(SessionState.COMMANDING_ACTIVE, ConnectionQuality.POOR, 10, 1)
    for c in (c1, c1, c2, c1, c2, c2):
        assert codec._connection_info_bytes(c) == codec._enc_connection_info(c)


def test_put_bytes_and_varints_match_the_wire_rules():
    for n in (0, 1, 127, 128, 300, 2**32 - 1, -1, -(2**31)):
        out = bytearray()
        codec._put_varint(out, n)
        v = n + (1 << 64) if n < 0 else n
        want = bytearray()
        while v > 0x7F:
            want.append((v & 0x7F) | 0x80)
            v >>= 7
        want.append(v)
        assert out == want, n
    for field_no, payload in ((1, b""), (15, b"x" * 127), (15, b"x" * 128), (16, b"ab"), (3, b"y" * 300)):
        out = bytearray()
        codec._put_bytes(out, field_no, payload)
        key = bytearray()
        codec._put_varint(key, (field_no << 3) | 2)
        ln = bytearray()
        codec._put_varint(ln, len(payload))
        assert out == key + ln + payload


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_decode_command_fast_path_agrees_with_the_generic_decoder_on_mutated_replies(version):
    import random

    from vistad.io.fri.messages import COMMAND_MESSAGE_ID, CommandData, CommandMessage, Header

    v = codec.get_version(version)
    rng = random.Random(5)
    q = (0.1, -0.2, 0.3, -1.4, 0.5, 1.1, -0.7)
    seeds = [codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, i * 1000, i)), v) for i in (1, 300)]
    seeds += [codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, 7 + i, 99999 + i), CommandData(q)), v)
              for i in range(3)]
    seeds.append(codec.encode_command_payload(CommandMessage(Header(COMMAND_MESSAGE_ID, 1, 2), CommandData(q, joint_torque=(0.0,) * 7)), v))
    counts = {"ok": 0, "error": 0, "fast": 0}
    for n in range(5000):
        base = bytearray(rng.choice(seeds))
        for _ in range(rng.choice((0, 1, 1, 2))):
            k = rng.randrange(len(base))
            op = rng.random()
            if op < 0.6:
                base[k] = rng.randrange(256)
            elif op < 0.8:
                base.insert(k, rng.randrange(256))
            else:
                del base[k]
        buf = bytes(base)
        try:
            want = codec._decode_command_generic(buf, v)
        except codec.DecodeError:
            want = None
        try:
            got = codec.decode_command_payload(buf, v)
        except codec.DecodeError:
            got = None
        assert got == want, buf.hex()
        counts["ok" if want is not None else "error"] += 1
        try:
            counts["fast"] += codec._command_sdk(buf) is not None
        except codec.DecodeError:
            pass
    assert counts["ok"] > 1000 and counts["error"] > 500 and counts["fast"] > 1000, counts
