"""Recordings read back into numpy: ``piezo_scanner.bag.load(path)`` (the analysis and the tests use it)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from . import wire
from .mcap_io import iter_raw, read_metadata


@dataclass
class Recording:
    """Per-sample arrays by topic (sorted by sample, duplicates dropped) and the file's metadata."""

    drive: np.ndarray  # (N, 3): sample, x_plus, y_plus
    measurement: np.ndarray  # (N, 5): sample, V_x-, V_y-, d_x (m), d_y (m)
    reference: dict  # start_sample -> (x, y, desired_dx) arrays
    status: list  # decoded ScannerStatus as dicts (needs the generated messages) or []
    counts: dict  # messages per topic, as recorded (duplicates included)
    metadata: dict = field(default_factory=dict)
    recovered: bool = False
    # (log, publish) times, ns, of the first and the last Measurement in the file: receive wall time, stamp
    measurement_times: tuple | None = None

    @property
    def real_time_factor(self) -> float:
        """Simulated time over wall time between the first and last measurement the recorder received."""
        if self.measurement_times is None:
            return 0.0
        (log0, pub0), (log1, pub1) = self.measurement_times
        return (pub1 - pub0) / (log1 - log0) if log1 > log0 else 0.0

    def desired_dx(self) -> np.ndarray:
        if not self.reference:
            return np.zeros(0)
        parts = [self.reference[k][2] for k in sorted(self.reference)]
        return np.concatenate(parts)

    @property
    def run_info(self) -> dict:
        """How the run was made (mode, overrides, ...), as the recorder stored it; {} if it did not."""
        info = self.metadata.get("piezo_scanner.parameters", {}).get("run_info", "")
        if isinstance(info, str):  # (metadata values are decoded from JSON where they can be)
            try:
                info = json.loads(info) if info else {}
            except ValueError:
                info = {}
        return info if isinstance(info, dict) else {}

    @property
    def rate_hz(self) -> float:
        return float(self.metadata.get("piezo_scanner.recording", {}).get("rate_hz", 20000.0))


def load(path: str, recover: bool | None = None) -> Recording:
    """Read a recording. ``recover`` (default: when the file has no summary) reads a killed writer's file."""
    meta = {}
    if recover is None:
        try:
            meta = {k: _maybe_json(v) for k, v in read_metadata(path).items()}
            recover = False
        except Exception:  # noqa: BLE001 - no summary: the writer did not finish
            recover = True
    recovered = bool(recover)
    drives, meas, refs, status, counts = {}, {}, {}, [], {}
    first = last = None
    for topic, schema, data, log, pub in iter_raw(path, recover=recover):
        counts[topic] = counts.get(topic, 0) + 1
        kind = schema.rsplit("/", 1)[-1]
        if kind == "DriveCommand":
            k, _, _, x, y = wire.unpack_drive(data)
            drives[k] = (k, x, y)
        elif kind == "Measurement":
            k, _, _, vx, vy, dx, dy = wire.unpack_measurement(data)
            meas[k] = (k, vx, vy, dx, dy)
            first = first or (log, pub)
            last = (log, pub)
        elif kind == "ReferenceBlock":
            msg = _decode(data, "ReferenceBlock")
            if msg is not None:
                refs[msg.start_sample] = (np.asarray(msg.x), np.asarray(msg.y), np.asarray(msg.desired_dx))
        elif kind == "ScannerStatus":
            msg = _decode(data, "ScannerStatus")
            if msg is not None:
                status.append({f: getattr(msg, f) for f in ("node", "mode", "sample", "saturated_samples",
                                                            "rejected_nonfinite", "rejected_duplicate",
                                                            "rejected_index", "timeouts", "real_time_factor")})
    arr = lambda d, w: np.array([d[k] for k in sorted(d)], float).reshape(-1, w)  # noqa: E731
    return Recording(arr(drives, 3), arr(meas, 5), refs, status, counts, meta, recovered,
                     (first, last) if first is not None else None)


def _decode(data: bytes, name: str):
    try:
        from rclpy.serialization import deserialize_message

        import piezo_scanner_msgs.msg as m
    except ImportError:
        return None
    return deserialize_message(data, getattr(m, name))


def _maybe_json(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out

