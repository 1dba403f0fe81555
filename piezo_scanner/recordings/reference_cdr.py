"""CDR of a ReferenceBlock without rclpy (the offline simulator writes MCAP on machines without ROS
too).

Layout (little-endian CDR, decoded by rclpy's deserializer and mcap-ros2-support in the tests;
padding bytes may differ from rclpy's own output): uint64 start_sample, float64 rate_hz, string
feedforward (uint32 length with the NUL, bytes, NUL), bool last, then three float64 sequences
(uint32 count, aligned to 8, values).
"""

from __future__ import annotations

import struct

import numpy as np


def reference_block_cdr(
    start: int, rate_hz: float, feedforward: str, last: bool, x, y, desired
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
    return bytes(out)
