"""Raster scan signals: triangle in x, slow ramp in y, and model-inverse input shaping (eqs. 7-9,
54, 68).

The desired x output is a triangle ``f_d(t) = sum_k a_k sin(w_k t)`` (8), odd harmonics
``a_k = 8 A (-1)^((k-1)/2) / (pi^2 k^2)``. The shaped input (7) / (54) / (68) is

    r(t) = sum_k a_k g0 / |G(j w_k)| sin(w_k t - phi_k),  phi_k = arg G(j w_k),

so that the path G gives ``g0 f_d(t)``: the triangle at the path's DC gain ``g0 = G(0)``.
``G`` is the model's response at the harmonics: the continuous G(jw) as in the paper, or the
ZOH-sampled model ``G(e^{jwT})``, which is exact for the emulated loop. Harmonics go up to
below the Nyquist frequency.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError


def triangle(t: np.ndarray, amplitude: float, frequency_hz: float) -> np.ndarray:
    """A triangle of peak ``amplitude`` starting at 0 going up (the sine's phase)."""
    return amplitude * (2.0 / math.pi) * np.arcsin(np.sin(2.0 * math.pi * frequency_hz * t))


def sine(t: np.ndarray, amplitude: float, frequency_hz: float) -> np.ndarray:
    return amplitude * np.sin(2.0 * math.pi * frequency_hz * t)


def ramp(t: np.ndarray, amplitude: float, frame_s: float) -> np.ndarray:
    """The slow y axis: ramps between -amplitude and +amplitude, up then down, one frame each way
    per ``frame_s`` seconds. It starts at 0 (where the tube rests) and never jumps, so it excites no
    ringing."""
    if amplitude == 0.0:
        return np.zeros_like(t)
    return triangle(t, amplitude, 1.0 / frame_s)


def triangle_harmonics(
    amplitude: float, frequency_hz: float, max_hz: float, harmonics: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(k, a_k) of the triangle's Fourier sine series (8) for odd k with k f < max_hz; with
    ``harmonics`` > 0, only the first that many terms (k = 1, 3, ..., 2 harmonics - 1): the finite
    sum of eq. (7)."""
    kmax = int(math.floor(max_hz / frequency_hz - 1e-9))
    if harmonics > 0:
        kmax = min(kmax, 2 * int(harmonics) - 1)
    k = np.arange(1, kmax + 1, 2)
    a = 8.0 * amplitude * np.where(((k - 1) // 2) % 2 == 0, 1.0, -1.0) / (math.pi**2 * k**2)
    return k, a


def shaped_triangle(
    t: np.ndarray,
    amplitude: float,
    frequency_hz: float,
    response: Callable[[np.ndarray], np.ndarray],
    dc_gain: float,
    max_hz: float,
    harmonics: int = 0,
) -> np.ndarray:
    """The input (7) that makes a path of frequency response ``response(w)`` (w in rad/s) give
    ``dc_gain * triangle``. Evaluated as a sum of sines at the times ``t``, over the harmonics below
    ``max_hz`` (the first ``harmonics`` of them when > 0)."""
    k, a = triangle_harmonics(amplitude, frequency_hz, max_hz, harmonics)
    w = 2.0 * math.pi * frequency_hz * k
    G = np.asarray(response(w), complex)
    if np.any(np.abs(G) == 0) or not np.all(np.isfinite(G)):
        raise PiezoScannerError("feed-forward: the model has a zero on a harmonic of the triangle")
    coef = a * dc_gain / np.abs(G)
    phi = np.angle(G)
    out = np.zeros(len(t))
    step = max(1, 2_000_000 // max(1, len(k)))  # keep the (samples x harmonics) block near 16 MB
    for s in range(0, len(t), step):
        tt = t[s : s + step]
        # a row-wise sum (not a matrix product): each sample's value is the same whatever the block,
        # so the generator's blocks and a whole-run array agree bit for bit
        out[s : s + step] = (np.sin(np.outer(tt, w) - phi) * coef).sum(axis=1)
    return out
