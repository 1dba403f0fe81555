"""CDR bytes of the two per-sample messages, packed and unpacked without rclpy (20 kHz in Python).

Layout (little-endian CDR, checked against ``rclpy.serialization`` in the tests): a 4-byte
encapsulation header ``00 01 00 00``, then the fields with their natural alignment:

* ``DriveCommand``: uint64 sample, int32 sec, uint32 nanosec, float64 x_plus, float64 y_plus (36 bytes)
* ``Measurement``: uint64 sample, int32 sec, uint32 nanosec, float64 v_x_minus, v_y_minus, d_x, d_y (52 bytes)
"""
from __future__ import annotations

import struct

HEADER = b"\x00\x01\x00\x00"
DRIVE = struct.Struct("<4sQiIdd")
MEASUREMENT = struct.Struct("<4sQiIdddd")


def stamp_of(sample: int, rate_hz: float) -> tuple[int, int]:
    """Simulated time of a sample as (sec, nanosec): sample / rate, exact in integer nanoseconds."""
    ns = (sample * 1_000_000_000) // int(rate_hz) if rate_hz == int(rate_hz) else int(round(sample * 1e9 / rate_hz))
    return ns // 1_000_000_000, ns % 1_000_000_000


def pack_drive(sample: int, sec: int, nanosec: int, x_plus: float, y_plus: float) -> bytes:
    return DRIVE.pack(HEADER, sample, sec, nanosec, x_plus, y_plus)


def unpack_drive(data: bytes) -> tuple[int, int, int, float, float]:
    """(sample, sec, nanosec, x_plus, y_plus); ValueError on a wrong size or header."""
    if len(data) != DRIVE.size:
        raise ValueError(f"DriveCommand: {len(data)} bytes, expected {DRIVE.size}")
    h, *rest = DRIVE.unpack(data)
    if h != HEADER:
        raise ValueError("DriveCommand: not little-endian CDR")
    return tuple(rest)  # type: ignore[return-value]


def pack_measurement(sample: int, sec: int, nanosec: int, vx: float, vy: float, dx: float, dy: float) -> bytes:
    return MEASUREMENT.pack(HEADER, sample, sec, nanosec, vx, vy, dx, dy)


def unpack_measurement(data: bytes) -> tuple[int, int, int, float, float, float, float]:
    if len(data) != MEASUREMENT.size:
        raise ValueError(f"Measurement: {len(data)} bytes, expected {MEASUREMENT.size}")
    h, *rest = MEASUREMENT.unpack(data)
    if h != HEADER:
        raise ValueError("Measurement: not little-endian CDR")
    return tuple(rest)  # type: ignore[return-value]
