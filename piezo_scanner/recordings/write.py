"""One writer for every run's samples, the offline simulator's and the graph's.

* ``.mcap``: the same topics and file layout as the recorder writes from the graph (``/drive``,
  ``/measurement``, ``/reference`` blocks of 1000 samples), through
  :class:`piezo_scanner.recordings.mcap_writer.McapWriter` (with the ``rosbag2`` record and the type
  hashes); ``log_time`` is the simulated time too (there is no receive time offline), as the
  recorder writes it with ``log_time: simulated``.
* ``.npz``: arrays ``t, r, u, V, d, desired_dx_m`` (s, drive unit, drive unit, V, m, m) and a JSON
  string ``meta`` (the scan, the config parameters, the metrics).
"""

from __future__ import annotations

import json
import os

import numpy as np

from piezo_scanner import __version__
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import reference_block_cdr
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.ros2_profile import qos_yaml

ARRAYS = ("t", "r", "u", "V", "d", "desired_dx_m")


def save_run(path: str, result, meta: dict, force: bool = True, rate_hz: float = 20000.0) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext == ".mcap":
        return _save_mcap(path, result, meta, force, rate_hz)
    if ext != ".npz":
        raise PiezoScannerError(
            f"parameter '--out': {path!r} (accepted: a .mcap recording or .npz samples)"
        )
    if os.path.exists(path) and not force:
        raise PiezoScannerError(f"parameter '--out': {path} exists (pass --force to overwrite)")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".part.npz"
    np.savez_compressed(
        tmp, **{k: getattr(result, k) for k in ARRAYS}, meta=json.dumps(meta, default=str)
    )
    os.replace(tmp, path)
    return path


def load_run(path: str) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in ARRAYS if k in z}
        meta = json.loads(str(z["meta"])) if "meta" in z else {}
    return arrays, meta


def _save_mcap(
    path: str, result, meta: dict, force: bool, rate_hz: float, block: int = 1000
) -> str:
    """A run's arrays to MCAP (:class:`RunRecording` fed them at once)."""
    spec = meta.get("spec", {})
    rec = RunRecording(path, len(result.t), rate_hz, spec.get("feedforward", "none"), force, block)
    rec.feed(result)
    return rec.finish(meta)


class RunRecording:
    """An offline run's samples written to MCAP as they come: a sink of
    :func:`piezo_scanner.loop.chunked.simulate_chunked` (``feed(chunk)``, any object with ``r``,
    ``u``, ``V``, ``d`` and ``desired_dx_m`` of consecutive samples from 0 on), so that a long
    run's recording needs no sample kept; :meth:`finish` writes the metadata of the run's ``n``
    samples. The layout is the recorder's: each reference block of ``block`` samples, then its
    samples' drives, then their measurements (a reader going through the file in order holds a
    block's samples alone and takes each topic's messages a run at a time); ``log_time`` is the
    simulated time."""

    FIELDS = ("r", "u", "V", "d", "desired_dx_m")

    def __init__(
        self,
        path: str,
        n: int,
        rate_hz: float,
        feedforward: str = "none",
        force: bool = True,
        block: int = 1000,
    ):
        self.path, self.n, self.rate_hz = path, int(n), float(rate_hz)
        self.feedforward, self.block = feedforward, int(block)
        self.w = w = McapWriter(path, force=force)
        self.drive = w.add_topic(
            "/drive",
            "piezo_scanner_msgs/msg/DriveCommand",
            qos_yaml(True, False, 0, keep_all=True),
        )
        self.meas = w.add_topic(
            "/measurement",
            "piezo_scanner_msgs/msg/Measurement",
            qos_yaml(True, False, 0, keep_all=True),
        )
        self.ref = w.add_topic(
            "/reference", "piezo_scanner_msgs/msg/ReferenceBlock", qos_yaml(True, True, 64)
        )
        self.written = 0  # samples written
        self._held = None  # the samples after those, short of a whole block

    def feed(self, c) -> None:
        arrays = tuple(np.asarray(getattr(c, f)) for f in self.FIELDS)
        if self._held is not None:
            arrays = tuple(np.concatenate([h, a]) for h, a in zip(self._held, arrays))
        m = len(arrays[0])
        whole = m if self.written + m >= self.n else m // self.block * self.block
        for lo in range(0, whole, self.block):
            self._write_block([a[lo : min(whole, lo + self.block)] for a in arrays])
        self._held = tuple(a[whole:] for a in arrays) if whole < m else None

    def _write_block(self, arrays) -> None:
        """Samples written .. written + len - 1: their reference block, drives, measurements."""
        r, u, V, d, desired = arrays
        start, m, rate_hz, w = self.written, len(r), self.rate_hz, self.w
        data = reference_block_cdr(
            start, rate_hz, self.feedforward, start + m >= self.n, r[:, 0], r[:, 1], desired
        )
        t = int(start * 1_000_000_000 // int(rate_hz))
        w.write(self.ref, data, t, t)
        # as Python floats a block at a time (a list of the whole run's would cost about 200 bytes
        # a sample)
        u, V, d = u.tolist(), V.tolist(), d.tolist()
        stamps = [wire.stamp_of(k, rate_hz) for k in range(start, start + m)]
        for i, (sec, ns) in enumerate(stamps):
            k, t = start + i, sec * 1_000_000_000 + ns
            w.write(self.drive, wire.pack_drive(k, sec, ns, u[i][0], u[i][1]), t, t, k)
        for i, (sec, ns) in enumerate(stamps):
            k, t, v = start + i, sec * 1_000_000_000 + ns, V[i]
            data = wire.pack_measurement(k, sec, ns, v[0], v[1], d[i][0], d[i][1])
            w.write(self.meas, data, t, t, k)
        self.written += m

    def abandon(self) -> None:
        """Close the file as it is (it reads up to its last complete chunk)."""
        self.w.abandon()

    def finish(self, meta: dict) -> str:
        """The samples still held, the run's metadata (``meta``: its scan, parameters and
        metrics), the summary; the path."""
        if self._held is not None and len(self._held[0]):
            self._write_block(self._held)
            self._held = None
        w, n, rate_hz = self.w, self.written, self.rate_hz
        spec = meta.get("spec", {})
        overrides = {
            f"scan.{k}": spec.get(k)
            for k in (
                "amplitude",
                "frequency_hz",
                "waveform",
                "feedforward",
                "band_low_hz",
                "band_high_hz",
                "excite",
                "period_samples",
            )
            if spec.get(k) is not None
        }
        overrides["controller.enabled"] = spec.get("controller", "pvpf") != "off"
        w.metadata(
            "piezo_scanner.recording",
            {
                "messages": json.dumps({"drive": n, "measurement": n}),
                "gaps": json.dumps({"drive": [], "measurement": []}),
                "samples": json.dumps({"drive": n, "measurement": n}),
                "rate_hz": json.dumps(rate_hz),
                "package_version": json.dumps(__version__),
                "source": json.dumps("offline simulator"),
                "log_time": json.dumps(
                    "simulated: the simulated stamp, ns (offline: no receive time)"
                ),
                "publish_time": json.dumps("simulated time, ns"),
            },
        )
        w.metadata(
            "piezo_scanner.parameters",
            {
                "run_info": json.dumps({"mode": "offline", "overrides": overrides}),
                "meta": json.dumps(meta, default=str),
            },
        )
        w.finish()
        return self.path
