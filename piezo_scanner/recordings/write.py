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
LIST_STRETCH = 1 << 16  # samples of an .mcap's messages converted at a time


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

    w = McapWriter(path, force=force)
    drive = w.add_topic(
        "/drive", "piezo_scanner_msgs/msg/DriveCommand", qos_yaml(True, False, 0, keep_all=True)
    )
    meas = w.add_topic(
        "/measurement",
        "piezo_scanner_msgs/msg/Measurement",
        qos_yaml(True, False, 0, keep_all=True),
    )
    ref = w.add_topic(
        "/reference", "piezo_scanner_msgs/msg/ReferenceBlock", qos_yaml(True, True, 64)
    )
    n = len(result.t)
    spec = meta.get("spec", {})

    def write_block(start: int) -> None:
        m = min(block, n - start)
        data = reference_block_cdr(
            start,
            rate_hz,
            spec.get("feedforward", "none"),
            start + m >= n,
            result.r[start : start + m, 0],
            result.r[start : start + m, 1],
            result.desired_dx_m[start : start + m],
        )
        t = int(start * 1_000_000_000 // int(rate_hz))
        w.write(ref, data, t, t)

    # each reference block, then its samples' drives, then their measurements, as the recorder
    # lays a graph's file out: a reader that goes through the file in order holds a block's
    # samples alone, not every block of the run, and takes each topic's messages a run of them at
    # a time; the samples as Python floats a stretch at a time (a list of the whole run's would
    # cost about 200 bytes a sample)
    stretch = max(block, LIST_STRETCH // block * block)  # (whole blocks)
    for a in range(0, n, stretch):
        b = min(n, a + stretch)
        u, V, d = result.u[a:b].tolist(), result.V[a:b].tolist(), result.d[a:b].tolist()
        for lo in range(a, b, block):
            hi = min(b, lo + block)
            write_block(lo)
            stamps = [wire.stamp_of(k, rate_hz) for k in range(lo, hi)]
            for k, (sec, ns) in zip(range(lo, hi), stamps):
                i, t = k - a, sec * 1_000_000_000 + ns
                w.write(drive, wire.pack_drive(k, sec, ns, u[i][0], u[i][1]), t, t, k)
            for k, (sec, ns) in zip(range(lo, hi), stamps):
                i, t = k - a, sec * 1_000_000_000 + ns
                v = V[i]
                data = wire.pack_measurement(k, sec, ns, v[0], v[1], d[i][0], d[i][1])
                w.write(meas, data, t, t, k)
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
            "log_time": json.dumps("simulated: the simulated stamp, ns (offline: no receive time)"),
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
    return path
