"""CDR of a ReferenceBlock without rclpy (the offline simulator writes MCAP on machines without ROS
too).

Layout (little-endian CDR, decoded by rclpy's deserializer and mcap-ros2-support in the tests;
padding bytes may differ from rclpy's own output): uint64 start_sample, float64 rate_hz, string
feedforward (uint32 length with the NUL, bytes, NUL), bool last, then three float64 sequences
(uint32 count, aligned to 8, values), uint64 sender_id (aligned to 8). A block that ends after
the sequences was written before the field existed: :func:`unpack_reference_block` reads its
sender as 0.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np


def reference_block_cdr(
    start: int, rate_hz: float, feedforward: str, last: bool, x, y, desired, sender: int = 0
) -> bytes:
    out = bytearray(b"\x00\x01\x00\x00")
    pos = 0  # offset after the 4-byte header, for alignment

    def align(n):
        nonlocal pos
        pad = (-pos) % n
        out.extend(b"\x00" * pad)
        pos += pad

    def put(fmt, *vals, al=None):
        nonlocal pos
        size = struct.calcsize("<" + fmt)
        align(al or size)
        out.extend(struct.pack("<" + fmt, *vals))
        pos += size

    put("Q", start)
    put("d", rate_hz)
    s = feedforward.encode() + b"\x00"
    put("I", len(s))
    out.extend(s)
    pos += len(s)
    put("?", bool(last), al=1)
    for arr in (x, y, desired):
        a = np.ascontiguousarray(arr, dtype="<f8")
        put("I", a.size)
        if a.size:
            align(8)
        out.extend(a.tobytes())
        pos += a.nbytes
    put("Q", sender)
    return bytes(out)


class Block(NamedTuple):
    """A decoded ReferenceBlock (the message's field names; x, y, desired_dx as float64 arrays)."""

    start_sample: int
    rate_hz: float
    feedforward: str
    last: bool
    x: np.ndarray
    y: np.ndarray
    desired_dx: np.ndarray
    sender_id: int


def unpack_reference_block(data: bytes) -> Block:
    """A ReferenceBlock's CDR bytes decoded (any serializer's padding); ValueError naming the
    message when the bytes are not one (wrong header, truncated, a count beyond the data)."""
    if len(data) < 4 or data[:4] != b"\x00\x01\x00\x00":
        raise ValueError("ReferenceBlock: not little-endian CDR")
    body = memoryview(data)[4:]
    pos = 0

    def take(fmt: str, al: int | None = None):
        nonlocal pos
        size = struct.calcsize("<" + fmt)
        pos += (-pos) % (al or size)
        if pos + size > len(body):
            raise ValueError(f"ReferenceBlock: truncated ({len(data)} bytes)")
        (v,) = struct.unpack_from("<" + fmt, body, pos)
        pos += size
        return v

    start = take("Q")
    rate = take("d")
    n = take("I")
    if n < 1 or pos + n > len(body) or body[pos + n - 1] != 0:
        raise ValueError("ReferenceBlock: bad string field 'feedforward'")
    ff = bytes(body[pos : pos + n - 1]).decode("utf-8", "replace")
    pos += n
    last = take("B", 1)
    arrays = []
    for _ in range(3):
        count = take("I")
        if count:
            pos += (-pos) % 8
        if pos + 8 * count > len(body):
            raise ValueError(f"ReferenceBlock: a sequence of {count} beyond the data")
        arrays.append(np.frombuffer(body, "<f8", count, pos).astype(float))
        pos += 8 * count
    sender = take("Q") if pos + (-pos) % 8 + 8 <= len(body) else 0
    return Block(start, rate, ff, bool(last), arrays[0], arrays[1], arrays[2], sender)
