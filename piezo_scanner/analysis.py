"""Metrics and plots of a recording: the same definitions as ``simulate --json`` (:mod:`piezo_scanner.metrics`)."""
from __future__ import annotations

import os

import numpy as np

from .bag import load
from .errors import PiezoScannerError
from .metrics import scan_metrics


def analyze(path: str, frequency_hz: float | None = None) -> dict:
    rec = load(path)
    n = min(len(rec.drive), len(rec.measurement))
    if n == 0:
        raise PiezoScannerError(f"parameter 'FILE': {path} holds no drive and measurement samples")
    ov = rec.run_info.get("overrides", {})
    f = frequency_hz or ov.get("scan.frequency_hz") or 40.0
    rate = rec.rate_hz
    desired = rec.desired_dx()[:n]
    if len(desired) < n:
        raise PiezoScannerError(f"parameter 'FILE': {path} has reference for {len(desired)} of {n} samples")
    controller_on = ov.get("controller.enabled", True)
    # settle: five time constants of the slowest loop pole (33 ms open loop; a few ms with PVPF)
    settle = 5.0 / 30.1 if not controller_on else 0.025
    plant_status = [s for s in rec.status if s["node"].endswith("plant_emulator")]
    saturated = max((s["saturated_samples"] for s in plant_status), default=0)
    metrics = {}
    if ov.get("scan.waveform") in ("sweep", "multisine"):
        metrics["excitation"] = {k[5:]: v for k, v in ov.items() if k.startswith("scan.")}
    elif n >= int(round(rate / f)):
        metrics = scan_metrics(rec.measurement[:n, 3], desired, rec.drive[:n, 1], rate, f, settle, saturated,
                               ov.get("scan.waveform", "triangle"))
    meta = rec.metadata.get("piezo_scanner.recording", {})
    metrics["messages"] = rec.counts
    metrics["gaps"] = meta.get("gaps", {}) if not rec.recovered else "unknown: recovered file"
    metrics["samples"] = n
    metrics["real_time_factor"] = rec.real_time_factor
    metrics["recovered"] = rec.recovered
    return metrics


def plot_recording(path: str, out_dir: str) -> list[str]:
    from .plots import plot_scan, plt, save_figure

    rec = load(path)
    n = min(len(rec.drive), len(rec.measurement))
    if n == 0:
        raise PiezoScannerError(f"parameter 'FILE': {path} holds no samples")
    t = rec.measurement[:n, 0] / rec.rate_hz
    desired = rec.desired_dx()[:n]
    if len(desired) < n:
        desired = np.full(n, np.nan)
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.splitext(os.path.basename(path))[0]
    files = [plot_scan(os.path.join(out_dir, f"{base}_dx.png"), t, rec.measurement[:n, 3], desired,
                       f"{base}: d_x against the desired path, and the error")]
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.plot(rec.measurement[:n, 3] * 1e6, rec.measurement[:n, 4] * 1e6, lw=0.6)
    ax.set_xlabel("d_x (um)")
    ax.set_ylabel("d_y (um)")
    ax.set_title(f"{base}: x-y raster path")
    ax.grid(alpha=0.3)
    files.append(save_figure(fig, os.path.join(out_dir, f"{base}_xy.png")))
    return files
