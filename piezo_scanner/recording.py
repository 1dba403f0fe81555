"""One writer for every run's samples: the offline simulator's and (later) the graph's.

``.npz`` today: arrays ``t, r, u, V, d, desired_dx_m`` (s, drive unit, drive unit, V, m, m) and a
JSON string ``meta`` (the scan, the config parameters, the metrics). MCAP comes with the recorder.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .errors import PiezoScannerError

ARRAYS = ("t", "r", "u", "V", "d", "desired_dx_m")


def save_run(path: str, result, meta: dict, force: bool = True) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext != ".npz":
        raise PiezoScannerError(f"parameter '--out': {path!r} (accepted: a .npz file; MCAP comes with the recorder)")
    if os.path.exists(path) and not force:
        raise PiezoScannerError(f"parameter '--out': {path} exists (pass --force to overwrite)")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".part.npz"
    np.savez_compressed(tmp, **{k: getattr(result, k) for k in ARRAYS}, meta=json.dumps(meta, default=str))
    os.replace(tmp, path)
    return path


def load_run(path: str) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in ARRAYS if k in z}
        meta = json.loads(str(z["meta"])) if "meta" in z else {}
    return arrays, meta
