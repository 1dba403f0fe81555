"""CDR bytes of the two per-sample messages, packed and unpacked without rclpy (20 kHz in Python).

Layout (little-endian CDR, checked against ``rclpy.serialization`` in the tests): a 4-byte
encapsulation header ``00 01 00 00``, then the fields with their natural alignment:

* ``DriveCommand``: uint64 sample, int32 sec, uint32 nanosec, float64 x_plus, float64 y_plus,
  uint64 sender_id (44 bytes)
* ``Measurement``: uint64 sample, int32 sec, uint32 nanosec, float64 v_x_minus, v_y_minus, d_x, d_y,
  uint64 sender_id (60 bytes)

``sender_id`` is last: every field stays at its natural alignment, and the sample index (offset 4)
and the stamp (offset 12) are where they were before the field existed. A message of the size
without it (36 and 52 bytes) was made by an older piezo_scanner: :class:`OldLayout`.
"""

from __future__ import annotations

import array
import secrets
import struct

import numpy as np

HEADER = b"\x00\x01\x00\x00"
DRIVE = struct.Struct("<4sQiIddQ")
MEASUREMENT = struct.Struct("<4sQiIddddQ")
OLD_SIZE = {"DriveCommand": 36, "Measurement": 52}  # before sender_id


class OldLayout(ValueError):
    """A DriveCommand or Measurement of the layout without ``sender_id``."""

    def __init__(self, kind: str):
        super().__init__(
            f"{kind} of {OLD_SIZE[kind]} bytes: recorded by an older piezo_scanner (no sender_id): "
            "regenerate it"
        )


def new_sender_id(bits: int = 64) -> int:
    """A random nonzero sender id of ``bits`` bits (one per node process, drawn at start; 63: one
    that a ROS integer parameter holds)."""

    while True:
        s = secrets.randbits(bits)
        if s:
            return s


def loop_sender_ids() -> dict:
    """The ``senders.*`` parameters of a graph whose nodes follow each other from the start: a
    random id for each of plant, controller and generator."""
    return {
        f"senders.{role}_id": new_sender_id(63) for role in ("plant", "controller", "generator")
    }


def stamp_of(sample: int, rate_hz: float) -> tuple[int, int]:
    """Simulated time of a sample as (sec, nanosec): sample / rate, exact in integer nanoseconds."""
    ns = (
        (sample * 1_000_000_000) // int(rate_hz)
        if rate_hz == int(rate_hz)
        else int(round(sample * 1e9 / rate_hz))
    )
    return ns // 1_000_000_000, ns % 1_000_000_000


def float64_array(values):
    """``values`` as an ``array.array('d')``: what a generated message's float64[] field takes as
    it is (a list is checked element by element: ~3 ms for a reference block's three fields)."""

    return array.array("d", np.ascontiguousarray(values, dtype=float).tobytes())


def stamper(rate_hz: float):
    """:func:`stamp_of` for one rate, as a function of the sample alone: a multiplication and a
    divmod when the rate divides 1 s in whole nanoseconds (the same values), else stamp_of
    itself."""
    if rate_hz == int(rate_hz) and 1_000_000_000 % int(rate_hz) == 0:
        step = 1_000_000_000 // int(rate_hz)
        return lambda sample: divmod(sample * step, 1_000_000_000)
    return lambda sample: stamp_of(sample, rate_hz)


def _check(kind: str, data: bytes, layout: struct.Struct) -> None:
    if len(data) != layout.size:
        if len(data) == OLD_SIZE[kind]:
            raise OldLayout(kind)
        raise ValueError(f"{kind}: {len(data)} bytes, expected {layout.size}")


def pack_drive(
    sample: int, sec: int, nanosec: int, x_plus: float, y_plus: float, sender: int = 0
) -> bytes:
    return DRIVE.pack(HEADER, sample, sec, nanosec, x_plus, y_plus, sender)


def unpack_drive(data: bytes) -> tuple[int, int, int, float, float, int]:
    """(sample, sec, nanosec, x_plus, y_plus, sender); ValueError on a wrong size (OldLayout for the
    size of the layout without sender_id) or header."""
    _check("DriveCommand", data, DRIVE)
    h, *rest = DRIVE.unpack(data)
    if h != HEADER:
        raise ValueError("DriveCommand: not little-endian CDR")
    return tuple(rest)  # type: ignore[return-value]


def pack_measurement(
    sample: int, sec: int, nanosec: int, vx: float, vy: float, dx: float, dy: float, sender: int = 0
) -> bytes:
    return MEASUREMENT.pack(HEADER, sample, sec, nanosec, vx, vy, dx, dy, sender)


def unpack_measurement(data: bytes) -> tuple[int, int, int, float, float, float, float, int]:
    """(sample, sec, nanosec, vx, vy, dx, dy, sender); errors as :func:`unpack_drive`."""
    _check("Measurement", data, MEASUREMENT)
    h, *rest = MEASUREMENT.unpack(data)
    if h != HEADER:
        raise ValueError("Measurement: not little-endian CDR")
    return tuple(rest)  # type: ignore[return-value]
