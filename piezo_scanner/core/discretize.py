"""Sampled-data versions of plant and controller at the loop rate (20 kHz on the paper's dSPACE board).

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
    from scipy.signal import cont2discrete  # here: scipy.signal takes 0.5 s to import, and the nodes never need it

    Ad, Bd, Cd, Dd, _ = cont2discrete((sys.A, sys.B, sys.C, sys.D), dt, method="bilinear")
    return StateSpace(Ad, Bd, Cd, Dd, dt)


def discretize(sys: StateSpace, dt: float, method: str) -> StateSpace:
    if method == "zoh":
        return zoh(sys, dt)
    if method == "tustin":
        return tustin(sys, dt)
    raise PiezoScannerError(f"parameter 'method': unknown value {method!r} (accepted: {' | '.join(METHODS)})")
