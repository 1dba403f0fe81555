"""Sampled-data versions of plant and controller at the loop rate (20 kHz on the paper's dSPACE
board).

* ZOH: exact, by the matrix exponential of the augmented matrix ``[[A, B], [0, 0]] T``.
* Tustin: the bilinear map ``s = (2/T)(z - 1)/(z + 1)``, through :func:`scipy.signal.cont2discrete`.

The plant is always ZOH-discretized: a DAC holds the drive between samples.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.plant import StateSpace

METHODS = ("zoh", "tustin")
RATE_RANGE_HZ = (1000.0, 1.0e6)


def check_rate(rate_hz: float, name: str = "rate") -> float:
    lo, hi = RATE_RANGE_HZ
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and lo <= rate_hz <= hi):
        raise PiezoScannerError(f"parameter '{name}': {rate_hz} (accepted: [{lo:g}, {hi:g}] Hz)")
    return float(rate_hz)


def zoh(sys: StateSpace, dt: float) -> StateSpace:
    n, m = sys.B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = sys.A
    M[:n, n:] = sys.B
    E = expm(M * dt)
    return StateSpace(E[:n, :n], E[:n, n:], sys.C.copy(), sys.D.copy(), dt)


def tustin(sys: StateSpace, dt: float) -> StateSpace:
    from scipy.signal import (
        cont2discrete,
    )  # here: scipy.signal takes 0.5 s to import, and the nodes never need it

    Ad, Bd, Cd, Dd, _ = cont2discrete((sys.A, sys.B, sys.C, sys.D), dt, method="bilinear")
    return StateSpace(Ad, Bd, Cd, Dd, dt)


def discretize(sys: StateSpace, dt: float, method: str) -> StateSpace:
    if method == "zoh":
        return zoh(sys, dt)
    if method == "tustin":
        return tustin(sys, dt)
    raise PiezoScannerError(
        f"parameter 'method': unknown value {method!r} (accepted: {' | '.join(METHODS)})"
    )


# --- the first-order lag of the amplifiers and the sensors
# ----------------------------------------------------


def lag_pole(bandwidth_hz: float, dt: float) -> float:
    """The pole a = exp(-2 pi f dt) of a first-order low-pass of ``bandwidth_hz`` (Hz) held over a
    sample of ``dt`` (s), exactly: y[k] = a y[k-1] + (1 - a) u[k], i.e. (1 - a) / (1 - a z^-1). 0
    (no lag) for 0 Hz."""
    return math.exp(-2 * math.pi * bandwidth_hz * dt) if bandwidth_hz > 0 else 0.0


def lag_state_space(bandwidth_hz: float, dt: float, gain: float = 1.0, n: int = 1) -> StateSpace:
    """``gain`` times the lag of :func:`lag_pole` on ``n`` channels, as a discrete state space
    (no state at 0 Hz)."""
    a = lag_pole(bandwidth_hz, dt)
    eye = np.eye(n)
    if not a:
        return StateSpace(np.zeros((0, 0)), np.zeros((0, n)), np.zeros((n, 0)), gain * eye, dt)
    return StateSpace(a * eye, (1 - a) * gain * eye, a * eye, (1 - a) * gain * eye, dt)


def lag_response(bandwidth_hz: float, w: np.ndarray, dt: float) -> np.ndarray:
    """The lag of :func:`lag_pole` at the frequencies ``w`` (rad/s)."""
    a = lag_pole(bandwidth_hz, dt)
    w = np.asarray(w, float)
    return (1 - a) / (1 - a * np.exp(-1j * w * dt)) if a else np.ones_like(w, complex)
