"""Scan metrics, the same for the offline simulator, the graph and (later) recordings.

* ``tracking``: the error of d_x against the desired triangle (the triangle at the DC gain of the
  path driven), in % of the desired peak-to-peak range. ``rms_central80_pct``: RMS over the
  central 80 % of each scan line (half period); ``peak_pct``: the largest error over whole periods.
* ``harmonics_db``: ``h21``, ``h23``: the 21st and 23rd harmonics of d_x against those of the
  desired output, dB. The desired output has the DC gain of the path, so this is the gain of
  the harmonic relative to DC (about +25 dB in open loop: the corrugations of Fig. 6).
* ``hysteresis_width_pct``: :func:`piezo_scanner.hysteresis.loop_width_pct` of d_x against the
  drive command u_x (the input of Fig. 18), over the last period. It counts every gap between
  the branches: the hysteresis, and also the phase lag of G_dv at the scan frequency (about
  1.6 % at 40 Hz under voltage drive) and any ripple of the resonance.

All are taken in steady state: over the whole periods after ``settle_s``.
"""
from __future__ import annotations

import math

import numpy as np

from .hysteresis import loop_width_pct


def steady_window(n: int, rate_hz: float, frequency_hz: float, settle_s: float) -> tuple[slice, int, bool]:
    """(slice of whole periods after settle_s, number of periods, whether a full period fits after settle_s).

    Needs an integer number of samples per period. When the run is too short, the last period is used.
    """
    per = rate_hz / frequency_hz
    P = int(round(per))
    if abs(per - P) > 1e-9 * per:
        raise ValueError(f"parameter 'frequency': {rate_hz:g} Hz / {frequency_hz:g} Hz is not an integer number "
                         "of samples per period (accepted: frequencies that divide the loop rate)")
    start = int(math.ceil(settle_s * rate_hz / P)) * P
    periods = (n - start) // P
    steady = periods >= 1
    if not steady:
        periods = max(1, n // P)
        start = n - periods * P
        if start < 0:
            raise ValueError("parameter 'duration': shorter than one period of the scan")
    return slice(start, start + periods * P), periods, steady


def tracking(d: np.ndarray, desired: np.ndarray, window: slice, samples_per_period: int) -> dict:
    e = (d - desired)[window]
    des = desired[window]
    span = des.max() - des.min()
    if span <= 0:
        return {"rms_central80_pct": float("nan"), "peak_pct": float("nan")}
    line = samples_per_period / 2.0
    idx = np.arange(e.size)
    pos = np.mod(idx, line) / line  # position along each scan line, 0..1
    central = (pos >= 0.1) & (pos < 0.9)
    return {"rms_central80_pct": float(100.0 * np.sqrt(np.mean(e[central] ** 2)) / span),
            "peak_pct": float(100.0 * np.max(np.abs(e)) / span)}


def harmonic_gains_db(d: np.ndarray, desired: np.ndarray, window: slice, periods: int,
                      harmonics=(21, 23)) -> dict:
    Y = np.fft.rfft(d[window])
    F = np.fft.rfft(desired[window])
    out = {}
    for k in harmonics:
        b = k * periods
        out[f"h{k}"] = float(20.0 * np.log10(abs(Y[b]) / abs(F[b]))) if b < F.size and abs(F[b]) > 0 else float("nan")
    return out


def scan_metrics(d_x: np.ndarray, desired: np.ndarray, drive_x: np.ndarray, rate_hz: float, frequency_hz: float,
                 settle_s: float, saturated_samples: int, waveform: str = "triangle") -> dict:
    window, periods, steady = steady_window(len(d_x), rate_hz, frequency_hz, settle_s)
    P = int(round(rate_hz / frequency_hz))
    last = slice(window.stop - P, window.stop)
    return {
        "tracking": tracking(d_x, desired, window, P),
        "harmonics_db": harmonic_gains_db(d_x, desired, window, periods) if waveform == "triangle"
        else {"h21": None, "h23": None},  # a sine has no harmonics to amplify
        "hysteresis_width_pct": loop_width_pct(drive_x[last], d_x[last]),
        "saturated_samples": int(saturated_samples),
        "window": {"start_s": window.start / rate_hz, "periods": periods, "steady_state": steady},
    }
