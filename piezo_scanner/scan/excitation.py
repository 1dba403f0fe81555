"""Excitation for frequency-response experiments: the swept sine and the multisine (Section II,
Figs. 4-5, 22-23).

The paper measured its FRFs with swept sines from an HP 35670A analyser. Here both signals are
*periodic* with a period of ``period_samples`` samples, so that, once the start transient has died
out, every period of the response is the same and the DFT of one period is free of leakage: the FRF
at the excited lines is exact for a linear noise-free plant, and averaging periods (H1,
:mod:`piezo_scanner.ident.frf`) takes out the noise. The line spacing is ``rate_hz /
period_samples``.

* ``sweep``: a logarithmic swept sine from ``band_low_hz`` to ``band_high_hz`` over one period,
  its rate of sweep rounded so that the phase advances by whole turns per period (the signal
  repeats without a jump);
* ``multisine``: equal-amplitude sines on every line of the band, with Schroeder phases (a low
  crest factor). With ``excite = xy`` the lines alternate between x and y ("zippered"), so one
  run measures all four terms G_xx, G_yx, G_xy, G_yy: each line has one input only.

Amplitudes are peak values, in the drive's unit (V, or uC under charge drive).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.errors import refuse

KINDS = ("sweep", "multisine")
AXES = ("x", "y", "xy")


@dataclass(frozen=True)
class Excitation:
    kind: str = "sweep"
    amplitude: float = 1.0  # peak, V (uC)
    band_low_hz: float = 100.0
    band_high_hz: float = 5000.0
    period_samples: int = 8192
    excite: str = "x"
    rate_hz: float = 20000.0

    def check(self) -> None:

        if self.kind not in KINDS:
            refuse("waveform", self.kind, " | ".join(KINDS))
        if self.excite not in AXES:
            refuse("excite", self.excite, " | ".join(AXES))
        if not (isinstance(self.period_samples, int) and 64 <= self.period_samples <= 2**22):
            refuse("period_samples", self.period_samples, "an integer in [64, 4194304]")
        df = self.rate_hz / self.period_samples
        nyq = self.rate_hz / 2
        if not (math.isfinite(self.band_low_hz) and df <= self.band_low_hz < nyq):
            refuse(
                "band_low_hz",
                self.band_low_hz,
                f"[{df:g}, {nyq:g}) Hz: one line spacing to Nyquist",
            )
        if not (math.isfinite(self.band_high_hz) and self.band_low_hz < self.band_high_hz <= nyq):
            refuse("band_high_hz", self.band_high_hz, f"({self.band_low_hz:g}, {nyq:g}] Hz")
        if self.kind == "sweep" and self.excite == "xy":
            refuse(
                "excite",
                self.excite,
                "x | y with a sweep (every period of a periodic sweep is the same, so two "
                "inputs cannot be told apart); 'xy' needs the multisine",
            )
        if len(self.lines()) < (2 if self.excite == "xy" else 1):
            refuse(
                "band_high_hz",
                self.band_high_hz,
                "a band holding at least one line of the period's DFT",
            )

    @property
    def line_spacing_hz(self) -> float:
        return self.rate_hz / self.period_samples

    def lines(self) -> np.ndarray:
        """DFT line indices inside the band (the multisine's lines; the sweep covers them too)."""
        P = self.period_samples
        k = np.arange(1, P // 2)
        f = k * self.rate_hz / P
        return k[(f >= self.band_low_hz) & (f <= self.band_high_hz)]

    def lines_of(self, axis: int) -> np.ndarray:
        """The lines that excite input ``axis`` (0: x, 1: y)."""
        k = self.lines()
        if self.excite == "xy":
            return k[axis::2]
        return k if self.excite == "xy"[axis] else k[:0]

    def period(self) -> np.ndarray:
        """One period, (period_samples, 2): x and y drives (computed once per excitation; do not
        modify)."""
        return _period(self)

    def _compute_period(self) -> np.ndarray:
        P = self.period_samples
        out = np.zeros((P, 2))
        for axis in (0, 1):
            k = self.lines_of(axis)
            if len(k):
                out[:, axis] = (swept_sine if self.kind == "sweep" else multisine)(self, k)
        return out

    def block(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) drives of the absolute samples start .. start + n - 1 (the signal repeats each
        period)."""
        per = self.period()
        idx = np.arange(start, start + n) % self.period_samples
        return per[idx, 0], per[idx, 1]


@functools.lru_cache(maxsize=8)
def _period(ex: Excitation) -> np.ndarray:
    return ex._compute_period()


def multisine(ex: Excitation, lines: np.ndarray) -> np.ndarray:
    """Sum of equal cosines on ``lines`` with Schroeder phases -pi k (k+1) / K, scaled to the
    peak amplitude."""
    P = ex.period_samples
    K = len(lines)
    spec = np.zeros(P // 2 + 1, complex)
    i = np.arange(K)
    spec[lines] = np.exp(-1j * math.pi * i * (i + 1) / K)
    x = np.fft.irfft(spec, P)
    return ex.amplitude * x / np.max(np.abs(x))


def swept_sine(ex: Excitation, lines: np.ndarray) -> np.ndarray:
    """A logarithmic sweep over one period from the lowest to the highest line, whole turns per
    period."""
    P = ex.period_samples
    f1, f2 = lines[0] * ex.line_spacing_hz, lines[-1] * ex.line_spacing_hz
    T = P / ex.rate_hz
    t = np.arange(P) / ex.rate_hz
    L = T / math.log(f2 / f1)
    phase_end = 2 * math.pi * f1 * L * (math.exp(T / L) - 1.0)
    # whole turns: no jump at the period
    scale = round(phase_end / (2 * math.pi)) * 2 * math.pi / phase_end
    phase = 2 * math.pi * f1 * L * (np.exp(t / L) - 1.0) * scale
    return ex.amplitude * np.sin(phase)
