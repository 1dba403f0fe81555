"""Frequency-response functions from input and output records: the H1 estimator with coherence.

``H1(f) = S_yu(f) / S_uu(f)`` (cross-spectrum over input auto-spectrum, averaged over records),
which is unbiased by output noise; the coherence ``|S_yu|^2 / (S_uu S_yy)`` is 1 for a noise-free
linear path and falls where noise or nonlinearity dominate. This is what the paper's HP 35670A
computes from its two channels (Section II).

* :func:`h1_periodic` for periodic excitation (:mod:`piezo_scanner.scan.excitation`): the
  records are the whole periods after the settling time, with a rectangular window: no leakage.
* :func:`h1_welch` for any other record: Hann-windowed segments with 50 % overlap (scipy's csd).

Several inputs: each line is estimated from the inputs that carry power on it. With one such
input (a sweep on x, or a zippered multisine) it is the SISO H1 of that input; with several, the
MIMO ``H = S_yu S_uu^-1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError


@dataclass
class FRF:
    """H[f, out, in] (NaN where an input was not excited) and the coherence of the same shape."""

    f_hz: np.ndarray
    H: np.ndarray
    coherence: np.ndarray
    records: int
    inputs: tuple[str, ...] = ("x", "y")
    outputs: tuple[str, ...] = ("V_x-", "V_y-", "d_x", "d_y")
    warnings: list = field(default_factory=list)

    @property
    def w(self) -> np.ndarray:
        return 2 * np.pi * self.f_hz

    def term(self, out: int, inp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f_hz, H, coherence) of one term where it was measured."""
        h = self.H[:, out, inp]
        ok = np.isfinite(h)
        return self.f_hz[ok], h[ok], self.coherence[ok, out, inp]


def _estimate(
    U: np.ndarray, Y: np.ndarray, f: np.ndarray, records: int, rel_power: float = 1e-6
) -> FRF:
    """U: (records, F, n_in), Y: (records, F, n_out) spectra -> FRF."""
    Suu = np.einsum("rfi,rfj->fij", U, U.conj()) / records
    Syu = np.einsum("rfo,rfi->foi", Y, U.conj()) / records
    Syy = np.einsum("rfo,rfo->fo", Y, Y.conj()).real / records
    n_in, n_out = U.shape[2], Y.shape[2]
    pin = np.real(np.einsum("fii->fi", Suu))
    active = pin > rel_power * pin.max(axis=0, keepdims=True).clip(min=np.finfo(float).tiny)
    active &= pin > 0
    H = np.full((len(f), n_out, n_in), np.nan, complex)
    coh = np.full((len(f), n_out, n_in), np.nan)
    for i in range(len(f)):
        a = np.flatnonzero(active[i])
        if len(a) == 0:
            continue
        S = Suu[i][np.ix_(a, a)]
        if len(a) > 1 and np.linalg.cond(S) > 1e8:
            continue  # correlated inputs on this line: not separable
        Hi = Syu[i][:, a] @ np.linalg.inv(S)
        H[i][:, a] = Hi
        # multiple coherence of each output, shared by the terms of the line
        explained = np.real(np.einsum("oa,ab,ob->o", Hi, S, Hi.conj()))
        g = np.clip(explained / np.where(Syy[i] > 0, Syy[i], np.inf), 0.0, 1.0)
        coh[i][:, a] = g[:, None]
    return FRF(f, H, coh, records)


def h1_periodic(
    u: np.ndarray,
    y: np.ndarray,
    rate_hz: float,
    period_samples: int,
    settle_samples: int,
    lines: np.ndarray | None = None,
) -> FRF:
    """H1 over the whole periods after ``settle_samples``; u (N, n_in), y (N, n_out)."""
    u, y = np.atleast_2d(u.T).T, np.atleast_2d(y.T).T
    P = int(period_samples)
    start = int(np.ceil(settle_samples / P)) * P
    records = (len(u) - start) // P
    if records < 1:
        raise PiezoScannerError(
            f"parameter 'settle': no whole period of {P} samples after {start} samples "
            f"(record of {len(u)}; accepted: a record longer than the settling time plus "
            "one period)"
        )
    seg = slice(start, start + records * P)
    U = np.fft.rfft(u[seg].reshape(records, P, -1), axis=1)
    Y = np.fft.rfft(y[seg].reshape(records, P, -1), axis=1)
    f = np.fft.rfftfreq(P, 1.0 / rate_hz)
    if lines is not None:
        U, Y, f = U[:, lines], Y[:, lines], f[lines]
    else:
        U, Y, f = U[:, 1:], Y[:, 1:], f[1:]
    return _estimate(U, Y, f, records)


def h1_welch(u: np.ndarray, y: np.ndarray, rate_hz: float, nperseg: int = 4096) -> FRF:
    """H1 from Hann-windowed, 50 %-overlapping segments (for records that are not periodic)."""
    from scipy.signal import get_window

    u, y = np.atleast_2d(u.T).T, np.atleast_2d(y.T).T
    if len(u) < nperseg:
        raise PiezoScannerError(
            f"parameter 'nperseg': {nperseg} (accepted: at most the record length {len(u)})"
        )
    win = get_window("hann", nperseg)
    step = nperseg // 2
    starts = range(0, len(u) - nperseg + 1, step)
    U = np.stack(
        [
            np.fft.rfft(win[:, None] * (u[s : s + nperseg] - u[s : s + nperseg].mean(0)), axis=0)
            for s in starts
        ]
    )
    Y = np.stack(
        [
            np.fft.rfft(win[:, None] * (y[s : s + nperseg] - y[s : s + nperseg].mean(0)), axis=0)
            for s in starts
        ]
    )
    f = np.fft.rfftfreq(nperseg, 1.0 / rate_hz)
    return _estimate(U[:, 1:], Y[:, 1:], f[1:], len(starts))
