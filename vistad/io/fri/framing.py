"""FRI 2.7 datagram framing: ``u32le N`` + N protobuf bytes + ``u32le CRC32(payload)``.

SDK 2.7 (friCommandMessageEncoder.cpp, friMonitoringMessageDecoder.cpp, crc32.cpp) wraps every
datagram in both directions this way; the CRC is the standard reflected CRC-32 that
:func:`zlib.crc32` computes. 1.x carries the bare protobuf message.

The SDK does not compare N + 8 with the datagram size; we do (a datagram whose length field
disagrees with its size is truncated or padded, i.e. damaged), so :func:`unframe` rejects it.
"""

from __future__ import annotations

import struct
import zlib

FRAME_OVERHEAD_BYTES = 8

_U32 = struct.Struct("<I")


class FramingError(ValueError):
    """A 2.7 datagram whose length or CRC does not check out."""


def frame(payload: bytes) -> bytes:
    """Wrap one encoded protobuf message for the wire."""
    return _U32.pack(len(payload)) + payload + _U32.pack(zlib.crc32(payload))


def unframe(datagram: bytes | bytearray | memoryview) -> bytes:
    """The protobuf payload of one framed datagram; :class:`FramingError` if it is damaged."""
    size = len(datagram)
    if size < FRAME_OVERHEAD_BYTES:
        raise FramingError(f"framed datagram too short: {size} bytes (at least 8)")
    (n,) = _U32.unpack_from(datagram, 0)
    if n + FRAME_OVERHEAD_BYTES != size:
        raise FramingError(f"framed datagram length field {n} + 8 != datagram size {size}")
    payload = bytes(datagram[4:4 + n])
    (crc,) = _U32.unpack_from(datagram, 4 + n)
    actual = zlib.crc32(payload)
    if crc != actual:
        raise FramingError(f"framed datagram CRC mismatch: got 0x{crc:08x}, computed 0x{actual:08x}")
    return payload
