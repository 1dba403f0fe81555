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


class H1Sums:
    """The sums of the H1 spectra over records: ``S_uu``, ``S_yu`` and ``S_yy`` before their
    averaging, added a batch of records at a time (:meth:`add`), so that the records of a long
    experiment need not be held at once; :meth:`frf` is the estimate."""

    def __init__(self):
        self.Suu = self.Syu = self.Syy = None
        self.records = 0

    def add(self, U: np.ndarray, Y: np.ndarray) -> "H1Sums":
        """U: (records, F, n_in), Y: (records, F, n_out) spectra of a batch of records."""
        if not len(U):
            return self
        suu = np.einsum("rfi,rfj->fij", U, U.conj())
        syu = np.einsum("rfo,rfi->foi", Y, U.conj())
        syy = np.einsum("rfo,rfo->fo", Y, Y.conj()).real
        if self.Suu is None:
            self.Suu, self.Syu, self.Syy = suu, syu, syy
        else:
            self.Suu, self.Syu, self.Syy = self.Suu + suu, self.Syu + syu, self.Syy + syy
        self.records += len(U)
        return self

    def frf(self, f: np.ndarray, rel_power: float = 1e-6) -> FRF:
        """The FRF of the records added (at least one)."""
        records = self.records
        Suu, Syu, Syy = self.Suu / records, self.Syu / records, self.Syy / records
        n_in, n_out = Suu.shape[2], Syu.shape[1]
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


class _Fed:
    """Samples fed in order (u (m, n_in), y (m, n_out)), kept from ``keep_from`` on: the part of
    a record that has not come whole yet."""

    def __init__(self):
        self.fed = 0  # samples fed so far
        self.base = 0  # the sample index of the first one kept
        self.u = self.y = None

    def feed(self, u: np.ndarray, y: np.ndarray) -> None:
        u, y = np.atleast_2d(u.T).T, np.atleast_2d(y.T).T
        if self.u is None or not len(self.u):
            self.u, self.y = u, y
            self.base = self.fed
        else:
            self.u, self.y = np.concatenate([self.u, u]), np.concatenate([self.y, y])
        self.fed += len(u)

    def drop_before(self, k: int) -> None:
        """Let go of the samples before index ``k``."""
        if self.u is not None and k > self.base:
            cut = min(k - self.base, len(self.u))
            self.u, self.y = self.u[cut:], self.y[cut:]
            self.base += cut


class _RecordsH1:
    """What PeriodicH1 and WelchH1 share: the FRF of the records summed (:meth:`result`), refused
    in one line when none came whole."""

    def result(self) -> FRF:
        if self.sums.records < 1:
            raise PiezoScannerError(self._too_short())
        return self.sums.frf(self._lines_hz())


class PeriodicH1(_RecordsH1):
    """H1 over the whole periods after ``settle_samples`` (rounded up to a period), fed in order
    a chunk at a time (:meth:`feed`): each period is taken as soon as it is whole, so that no more
    than a period and a chunk are held. ``lines``: the rfft bins kept (default every bin but DC).
    A rectangular window: with periodic excitation, no leakage."""

    def __init__(self, rate_hz: float, period_samples: int, settle_samples: int, lines=None):
        self.rate_hz, self.P = float(rate_hz), int(period_samples)
        self.start = int(np.ceil(settle_samples / self.P)) * self.P
        self.lines = lines
        self.sums = H1Sums()
        self._in = _Fed()
        self._next = self.start  # the first sample of the next record

    def feed(self, u: np.ndarray, y: np.ndarray) -> "PeriodicH1":
        P, got = self.P, self._in
        got.feed(u, y)
        whole = (got.fed - self._next) // P
        if whole > 0:
            a = self._next - got.base
            seg = slice(a, a + whole * P)
            U = np.fft.rfft(got.u[seg].reshape(whole, P, -1), axis=1)
            Y = np.fft.rfft(got.y[seg].reshape(whole, P, -1), axis=1)
            keep = self.lines if self.lines is not None else slice(1, None)
            self.sums.add(U[:, keep], Y[:, keep])
            self._next += whole * P
        got.drop_before(self._next)
        return self

    def _too_short(self) -> str:
        return (
            f"parameter 'settle': no whole period of {self.P} samples after {self.start} "
            f"samples (record of {self._in.fed}; accepted: a record longer than the settling "
            "time plus one period)"
        )

    def _lines_hz(self) -> np.ndarray:
        f = np.fft.rfftfreq(self.P, 1.0 / self.rate_hz)
        return f[self.lines] if self.lines is not None else f[1:]


class WelchH1(_RecordsH1):
    """H1 from Hann-windowed, 50 %-overlapping segments of ``nperseg`` samples (for records that
    are not periodic; each segment's mean removed), from sample ``skip`` on, fed in order a chunk
    at a time (:meth:`feed`)."""

    def __init__(self, rate_hz: float, nperseg: int = 4096, skip: int = 0):
        from scipy.signal import get_window

        self.rate_hz, self.nperseg, self.step = float(rate_hz), int(nperseg), int(nperseg) // 2
        self.win = get_window("hann", self.nperseg)
        self.sums = H1Sums()
        self._in = _Fed()
        self._skip = int(skip)
        self._next = self._skip  # the first sample of the next segment

    def feed(self, u: np.ndarray, y: np.ndarray) -> "WelchH1":
        got, L = self._in, self.nperseg
        got.feed(u, y)
        starts = range(self._next, got.fed - L + 1, self.step)
        if len(starts):
            w = self.win[:, None]
            ua = [got.u[s - got.base : s - got.base + L] for s in starts]
            ya = [got.y[s - got.base : s - got.base + L] for s in starts]
            U = np.stack([np.fft.rfft(w * (x - x.mean(0)), axis=0) for x in ua])
            Y = np.stack([np.fft.rfft(w * (x - x.mean(0)), axis=0) for x in ya])
            self.sums.add(U[:, 1:], Y[:, 1:])
            self._next = starts[-1] + self.step
        got.drop_before(self._next)
        return self

    def _too_short(self) -> str:
        return (
            f"parameter 'nperseg': {self.nperseg} (accepted: at most the record length "
            f"{self._in.fed - self._skip})"
        )

    def _lines_hz(self) -> np.ndarray:
        return np.fft.rfftfreq(self.nperseg, 1.0 / self.rate_hz)[1:]


def h1_periodic(
    u: np.ndarray,
    y: np.ndarray,
    rate_hz: float,
    period_samples: int,
    settle_samples: int,
    lines: np.ndarray | None = None,
) -> FRF:
    """H1 over the whole periods after ``settle_samples``; u (N, n_in), y (N, n_out)
    (:class:`PeriodicH1` fed the whole record)."""
    return PeriodicH1(rate_hz, period_samples, settle_samples, lines).feed(u, y).result()


def h1_welch(u: np.ndarray, y: np.ndarray, rate_hz: float, nperseg: int = 4096) -> FRF:
    """H1 from Hann-windowed, 50 %-overlapping segments (for records that are not periodic;
    :class:`WelchH1` fed the whole record)."""
    return WelchH1(rate_hz, nperseg).feed(u, y).result()
