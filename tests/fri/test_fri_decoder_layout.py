"""The MonitoringDecoder's learned layouts (the 1 kHz reply path's decoder): a datagram read
through a layout is exactly what decode_monitoring makes of it, and everything a layout cannot
vouch for (a changed structure bit, a bad CRC, a non-finite double) takes the ordinary way,
which gives the ordinary message or the ordinary error."""

from __future__ import annotations

import dataclasses
import math
import struct

import pytest

from vistad.io.fri import codec
from vistad.io.fri.codec import DecodeError, MonitoringDecoder
from vistad.io.fri.framing import frame
from vistad.io.fri.messages import MONITOR_MESSAGE_ID, Header, SessionState

from .test_fri_decoder_fast import _steady, _steady_poses

VERSIONS = ["1.15", "2.7"]


def _wire(payload: bytes, version: str) -> bytes:
    return frame(payload) if version == "2.7" else payload


def _agree(dec: MonitoringDecoder, data: bytes, version: str) -> str:
    try:
        want = codec.decode_monitoring(data, version)
    except DecodeError:
        want = None
    try:
        got = dec.decode(data)
    except DecodeError:
        got = None
    assert got == want, f"layout decoder disagrees on {data.hex()}"
    return "error" if want is None else "ok"


def _learned(version: str, msg) -> tuple[MonitoringDecoder, bytes]:
    dec = MonitoringDecoder(version)
    data = codec.encode_monitoring(msg, version)
    assert dec.decode(data) == msg
    assert dec.layouts_learned == 1
    return dec, data


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("shape", ["joint", "poses", "cartesian_mode"])
def test_a_steady_stream_is_read_through_its_layout(version, shape, monkeypatch):
    def make(i):
        return _steady(version, i) if shape == "joint" else _steady_poses(version, i, shape == "cartesian_mode")

    dec = MonitoringDecoder(version)
    for i in range(3):   # the timestamp's nanosec varint takes a few lengths: learn them
        assert dec.decode(codec.encode_monitoring(make(i), version)) == make(i)
    assert dec.layouts_learned >= 1

    def no(*a, **k):
        raise AssertionError("the ordinary decoder was called")

    monkeypatch.setattr(MonitoringDecoder, "_ordinary", no)
    hits = dec.layout_hits
    for i in (1, 2, 1, 2):   # new values, same layouts
        msg = dataclasses.replace(make(i), header=Header(MONITOR_MESSAGE_ID, 5000 + i, 4000 + i))
        got = dec.decode(codec.encode_monitoring(msg, version))
        assert got == msg and got == codec.decode_monitoring(codec.encode_monitoring(msg, version), version)
    assert dec.layout_hits == hits + 4


@pytest.mark.parametrize("version", VERSIONS)
def test_every_single_byte_change_of_a_learned_datagram_agrees(version):
    """Each byte of the learned datagram set to several values (structure bytes, value bytes,
    continuation bits of the counters; for 2.7 re-framed with a valid CRC so the change reaches
    the decoder): the same message or the same error as decode_monitoring."""
    msg = _steady_poses(version, 3)
    payload = codec.encode_monitoring_payload(msg, version)
    counts = {"ok": 0, "error": 0}
    dec, data = _learned(version, msg)
    via_layout = 0
    for k in range(len(payload)):
        for new in {payload[k] ^ 0x80, payload[k] ^ 0x01, 0x00, 0xFF}:
            mutated = bytearray(payload)
            mutated[k] = new
            hits = dec.layout_hits
            counts[_agree(dec, _wire(bytes(mutated), version), version)] += 1
            via_layout += dec.layout_hits - hits
            # the original after each (it relearns its layout if the mutated one replaced it),
            # so every mutated datagram meets the original's layout
            assert dec.decode(data) == msg
    assert counts["ok"] > len(payload) and counts["error"] > 50, counts
    assert via_layout > len(payload), via_layout   # the value bytes' changes were read through the layout


def test_a_27_datagram_with_a_bad_crc_is_refused_in_a_learned_layout():
    msg = _steady("2.7", 1)
    dec, data = _learned("2.7", msg)
    bad = bytearray(data)
    bad[-1] ^= 0x01
    with pytest.raises(DecodeError, match="CRC"):
        dec.decode(bytes(bad))
    bad = bytearray(data)
    bad[40] ^= 0x01   # a value byte, the CRC left as it was
    with pytest.raises(DecodeError, match="CRC"):
        dec.decode(bytes(bad))
    assert dec.decode(data) == msg


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_value_in_any_double_of_a_learned_layout_is_an_error(version, bad):
    msg = _steady_poses(version, 2, cartesian_mode=True)
    payload = codec.encode_monitoring_payload(msg, version)
    dec, data = _learned(version, msg)
    lay = dec._layouts[len(data)]
    base = 4 if version == "2.7" else 0
    # the value doubles are the bytes the mask leaves out entirely (8 each; in 2.7 also the CRC)
    zero = [i for i in range(len(data) - (4 if version == "2.7" else 0)) if lay.mask >> (8 * i) & 0xFF == 0]
    doubles = zero[::8]
    assert len(doubles) == len(lay.unpack(data))
    for off in doubles:
        mutated = bytearray(payload)
        struct.pack_into("<d", mutated, off - base, bad)
        with pytest.raises(DecodeError, match="non-finite"):
            dec.decode(_wire(bytes(mutated), version))
        assert dec.decode(data) == msg   # the layout is still there and still reads good datagrams


@pytest.mark.parametrize("version", VERSIONS)
def test_finite_values_whose_sum_overflows_are_accepted(version):
    msg = _steady(version, 1)
    dec, _ = _learned(version, msg)
    q = (1.7e308, 1.7e308, -1.0, 0.0, 1.0, 2.0, 3.0)
    big = dataclasses.replace(msg, monitor_data=dataclasses.replace(msg.monitor_data, measured_torque=q))
    data = codec.encode_monitoring(big, version)
    assert dec.decode(data) == big == codec.decode_monitoring(data, version)


def _varint(n: int, pad_to: int = 0) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
        if not n:
            break
    while len(out) < pad_to:   # an over-long (padded) varint: valid protobuf, same value
        out.append(0x80)
    out[-1] &= 0x7F
    return bytes(out)


@pytest.mark.parametrize("version", VERSIONS)
def test_counters_of_every_varint_length_agree(version):
    """The header counters and the timestamp are values: 1 to 10 bytes, up to and beyond 32
    bits (nanopb keeps the low 32), read through a layout learned from the same lengths."""
    msg = _steady(version, 1)
    payload = codec.encode_monitoring_payload(msg, version)
    hdr_len = payload[1]
    rest = payload[2 + hdr_len:]
    values = [0, 1, 127, 128, 16383, 16384, 2 ** 21 - 1, 2 ** 21, 2 ** 28 - 1, 2 ** 28, 2 ** 32 - 1, 2 ** 32,
              2 ** 35 + 5, 2 ** 63 + 12345]
    for pad in (0, 6, 10):
        for a in values:
            b = values[(values.index(a) + 3) % len(values)]
            hdr = b"\x08" + _varint(MONITOR_MESSAGE_ID) + b"\x10" + _varint(a, pad) + b"\x18" + _varint(b, pad)
            if len(hdr) >= 0x80:
                continue
            dec = MonitoringDecoder(version)
            first = _wire(bytes([0x0A, len(hdr)]) + hdr + rest, version)
            _agree(dec, first, version)
            # the same lengths, other values: read through the learned layout
            hdr2 = b"\x08" + _varint(MONITOR_MESSAGE_ID) + b"\x10" + _varint(a ^ 1 if a else 0, pad) + b"\x18" + _varint(b, pad)
            second = _wire(bytes([0x0A, len(hdr2)]) + hdr2 + rest, version)
            hits = dec.layout_hits
            _agree(dec, second, version)
            if len(hdr2) == len(hdr) and (a ^ 1 if a else 0).bit_length() // 7 == a.bit_length() // 7:
                assert dec.layout_hits == hits + 1
            got = dec.decode(second)
            assert got.header.sequence_counter == (a ^ 1 if a else 0) & 0xFFFFFFFF
            assert got.header.reflected_sequence_counter == b & 0xFFFFFFFF


@pytest.mark.parametrize("version", VERSIONS)
def test_many_sizes_and_a_structure_change_of_the_same_size(version):
    """More sizes than the decoder keeps layouts for, and a datagram of a learned size with
    another structure (the session state changed): every one still agrees."""
    dec = MonitoringDecoder(version)
    msgs = []
    for k in range(25):   # counters of 1-5 bytes each: 9 sizes
        m = _steady(version, k)
        msgs.append(dataclasses.replace(m, header=Header(MONITOR_MESSAGE_ID, 1 << (7 * (k % 5)), 1 << (7 * (k // 5)))))
    for m in msgs + msgs:
        assert dec.decode(codec.encode_monitoring(m, version)) == m
    assert len({len(codec.encode_monitoring(m, version)) for m in msgs}) > codec._MAX_LAYOUTS
    assert len(dec._layouts) <= codec._MAX_LAYOUTS
    active = _steady(version, 5)
    wait = dataclasses.replace(active, connection_info=dataclasses.replace(active.connection_info,
                                                                            session_state=SessionState.COMMANDING_WAIT))
    a, w = codec.encode_monitoring(active, version), codec.encode_monitoring(wait, version)
    assert len(a) == len(w)
    for data, want in ((a, active), (w, wait), (a, active), (w, wait)):
        assert dec.decode(data) == want


@pytest.mark.parametrize("version", VERSIONS)
def test_bytes_bytearray_and_memoryview_read_alike(version):
    msg = _steady(version, 4)
    dec, data = _learned(version, msg)
    for d in (data, bytearray(data), memoryview(data)):
        assert dec.decode(d) == msg
    assert dec.layout_hits == 3
