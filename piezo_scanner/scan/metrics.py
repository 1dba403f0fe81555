"""Scan metrics, the same for the offline simulator, the graph and recordings.

* ``tracking``: the error of d_x against the desired path (the triangle at the DC gain of the
  path driven), in % of the desired peak-to-peak range. A scan line runs from one turnaround of
  the desired path to the next (:func:`scan_lines`), wherever the record starts.
  ``rms_central80_pct``: RMS over the central 80 % of the complete lines after ``settle_s`` (an
  even number of them: as many traces as retraces)
  (the turnarounds, 10 % of a line at each end, left out, as an AFM image crops them);
  ``peak_pct``: the largest error over the same lines, turnarounds included; ``lines``: how many.
  Both are None, with a ``reason``, when there is no complete line or the desired path has no
  range (an x amplitude of 0).
* ``harmonics_db``: ``h21``, ``h23``: the 21st and 23rd harmonics of d_x against those of the
  desired output, dB, over whole periods after ``settle_s``. The desired output has the DC gain
  of the path, so this is the gain of the harmonic relative to DC (+31 dB for h21 in the
  open-loop 40 Hz scan: the corrugations of Fig. 6, docs/paper.md).
* ``hysteresis_width_pct``: the hysteresis itself:
  :func:`piezo_scanner.instrument.hysteresis.loop_width_pct` of d_x against ``d_x_linear``, the
  displacement the linear instrument (no hysteresis, no rails) gives for the same drive, over the
  last period. It is 0 for a linear run.
* ``io_loop_width_pct``: the loop of d_x against the drive command u_x (the plot of Fig. 18). It
  counts every gap between the branches: the hysteresis, and also the phase lag of G_dv at the
  scan frequency (about 1.6 % at 40 Hz under voltage drive) and any ripple of the resonance.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_scanner.instrument.hysteresis import loop_width_pct

CENTRAL = 0.8  # the share of each scan line that rms_central80_pct keeps
# harmonics_db: a DFT bin below NO_BIN times the sum of the signal's |samples| is taken for none
# (the round-off of a path without the harmonic, e.g. a constant one, is not a harmonic)
NO_BIN = 1e-12


def period_samples(rate_hz: float, frequency_hz: float) -> int:
    """Samples per period of the scan; a ValueError naming 'frequency' unless a whole number."""
    per = rate_hz / frequency_hz
    P = int(round(per))
    if abs(per - P) > 1e-9 * per:
        raise ValueError(
            f"parameter 'frequency': {rate_hz:g} Hz / {frequency_hz:g} Hz is not an integer number "
            "of samples per period (accepted: frequencies that divide the loop rate)"
        )
    return P


def steady_window(
    n: int, rate_hz: float, frequency_hz: float, settle_s: float
) -> tuple[slice, int, bool]:
    """(slice of whole periods after settle_s, number of periods, whether a full period fits after
    settle_s).

    Needs an integer number of samples per period. When the run is too short, the last period is
    used.
    """
    P = period_samples(rate_hz, frequency_hz)
    start = int(math.ceil(settle_s * rate_hz / P)) * P
    periods = (n - start) // P
    steady = periods >= 1
    if not steady:
        periods = max(1, n // P)
        start = n - periods * P
        if start < 0:
            raise ValueError("parameter 'duration': shorter than one period of the scan")
    return slice(start, start + periods * P), periods, steady


def turnarounds(desired: np.ndarray) -> np.ndarray:
    """Sample indices where the desired path turns (its local extrema), in order.

    A turn is where the sign of the path's increment changes; a flat stretch (a plateau) turns at
    its middle sample."""
    x = np.asarray(desired, float)
    if x.size < 3:
        return np.zeros(0, int)
    s = np.sign(np.diff(x))
    nz = np.flatnonzero(s)
    if nz.size < 2:
        return np.zeros(0, int)
    change = np.flatnonzero(s[nz[1:]] != s[nz[:-1]])
    # increments nz[c] and nz[c + 1] have opposite signs: the path turns between samples nz[c] + 1
    # and nz[c + 1]
    return ((nz[change] + 1 + nz[change + 1]) // 2).astype(int)


def scan_lines(desired: np.ndarray, start: int = 0, pairs: bool = True) -> list[tuple[int, int]]:
    """The complete scan lines of the desired path that begin at or after sample ``start``: [(a, b),
    ...] with a and b consecutive turnarounds (samples a .. b, both ends included). With ``pairs``
    an even number (trace and retrace alike: whole periods of the path), so that the metrics of a
    periodic error do not depend on where the record starts; a record with one complete line keeps
    it."""
    t = turnarounds(desired)
    t = t[t >= start]
    lines = [(int(a), int(b)) for a, b in zip(t[:-1], t[1:]) if b > a]
    return lines[: max(1, len(lines) // 2 * 2)] if pairs else lines


def central_mask(n: int, lines: list[tuple[int, int]], central: float = CENTRAL) -> np.ndarray:
    """The samples in the central ``central`` share of each line: position (k - a)/(b - a) in
    [(1 - central)/2, (1 + central)/2]."""
    keep = np.zeros(n, bool)
    lo, hi = (1.0 - central) / 2.0, (1.0 + central) / 2.0
    for a, b in lines:
        k = np.arange(a, b + 1)
        pos = (k - a) / (b - a)
        keep[k[(pos >= lo - 1e-12) & (pos <= hi + 1e-12)]] = True
    return keep


def tracking(d: np.ndarray, desired: np.ndarray, start: int = 0) -> dict:
    """``rms_central80_pct``, ``peak_pct`` and ``lines`` of d against the desired path, over the
    complete scan lines from sample ``start`` on (see the module's docstring)."""
    d = np.asarray(d, float)
    desired = np.asarray(desired, float)
    lines = scan_lines(desired, start)

    def none(reason: str) -> dict:
        return {"rms_central80_pct": None, "peak_pct": None, "lines": len(lines), "reason": reason}

    if not lines:
        return none(
            "no complete scan line: the desired x path does not turn (an x amplitude of 0, or a "
            "record shorter than a line)"
        )
    whole = np.zeros(len(d), bool)
    for a, b in lines:
        whole[a : b + 1] = True
    span = np.ptp(desired[whole])
    if not span > 0:
        return none("the desired x path has no range (x amplitude 0): no % of range")
    e = d - desired
    c = central_mask(len(d), lines)
    return {
        "rms_central80_pct": float(100.0 * np.sqrt(np.mean(e[c] ** 2)) / span),
        "peak_pct": float(100.0 * np.max(np.abs(e[whole])) / span),
        "lines": len(lines),
    }


def harmonic_gains_db(
    d: np.ndarray, desired: np.ndarray, window: slice, periods: int, harmonics=(21, 23)
) -> dict:
    """``h21``, ``h23`` (dB, see the module's docstring); None, with a ``reason``, where the desired
    output has no such harmonic (a zero amplitude) or the record is too short for it."""
    Y = np.fft.rfft(d[window])
    F = np.fft.rfft(desired[window])
    # a bin under this share of the signal's sum of |samples| (which bounds every bin) is round-off
    y_floor, f_floor = (NO_BIN * float(np.sum(np.abs(x[window]))) for x in (d, desired))
    bins = {
        k: (abs(Y[k * periods]), abs(F[k * periods])) if k * periods < F.size else None
        for k in harmonics
    }
    return harmonics_db(bins, y_floor, f_floor)


def harmonics_db(bins: dict, y_floor: float, f_floor: float) -> dict:
    """``h<k>`` (dB) from each harmonic's bin magnitudes ``bins[k]`` = (|Y|, |F|) of d_x and the
    desired output (None: the record is too short for it), None with a ``reason`` where a bin is
    at or under its round-off floor."""
    out, why = {}, None
    for k, yf in bins.items():
        ok = yf is not None and yf[1] > f_floor and yf[0] > y_floor
        out[f"h{k}"] = float(20.0 * np.log10(yf[0] / yf[1])) if ok else None
        if not ok:
            why = (
                "the record is too short for the harmonic"
                if yf is None
                else "the desired x path has no such harmonic (x amplitude 0)"
                if not yf[1] > f_floor
                else "d_x has none of the harmonic (-inf dB)"
            )
    return out if why is None else {**out, "reason": why}


def scan_metrics(
    d_x: np.ndarray,
    desired: np.ndarray,
    drive_x: np.ndarray,
    rate_hz: float,
    frequency_hz: float,
    settle_s: float,
    saturated_samples: int,
    waveform: str = "triangle",
    d_x_linear: np.ndarray | None = None,
) -> dict:
    """The metrics of one scan (see the module's docstring). ``d_x_linear``: the linear instrument's
    d_x for the same drive (:func:`piezo_scanner.instrument.linear.linear_dx`); without it
    ``hysteresis_width_pct`` is None."""
    window, periods, steady = steady_window(len(d_x), rate_hz, frequency_hz, settle_s)
    P = int(round(rate_hz / frequency_hz))
    last = slice(window.stop - P, window.stop)
    # scan lines that begin after settle_s (or in the last period, when the run is too short to
    # settle)
    line_start = min(int(math.ceil(settle_s * rate_hz - 1e-9)), window.start)
    return {
        "tracking": tracking(d_x, desired, line_start),
        "harmonics_db": harmonic_gains_db(d_x, desired, window, periods)
        if waveform == "triangle"
        else {"h21": None, "h23": None},  # a sine has no harmonics to amplify
        "hysteresis_width_pct": (
            loop_width_pct(d_x_linear[last], d_x[last]) if d_x_linear is not None else None
        ),
        "io_loop_width_pct": loop_width_pct(drive_x[last], d_x[last]),
        "saturated_samples": int(saturated_samples),
        "window": {"start_s": window.start / rate_hz, "periods": periods, "steady_state": steady},
    }
