"""The scan metrics of :mod:`piezo_scanner.scan.metrics`, computed as the samples come, in
memory that does not grow with the scan.

:class:`ScanMetricsStream` takes the samples in order, in chunks of any length, and keeps:

* per complete scan line (turnaround to turnaround, :func:`metrics.turnarounds`' rule applied to
  the samples as they come): the sum and count of the squared error over the line's central 80 %,
  the largest |error| and the desired path's range (five numbers a line, 40 bytes);
* per complete period of the steady window: the 21st and 23rd harmonics of d_x and of the desired
  path, as sums of one DFT bin over whole periods (the bin ``k * periods`` of the window's FFT is
  the sum over periods of the bin ``k`` of each period);
* the last complete period of the drive, d_x and the linear instrument's d_x (the loops'
  widths), and, until the run is one period past the settling time, every sample (a run too short
  to settle is measured on its last period, as :func:`metrics.scan_metrics` does).

Each line's and each period's sums are computed from that line's or period's samples alone, and
added up in order, so the figures do not depend on how the samples were chunked. They equal the
batch ones (:func:`metrics.scan_metrics`) to round-off (test/test_metrics_stream.py: 1e-12).
"""

from __future__ import annotations

import array
import math

import numpy as np

from piezo_scanner.instrument.hysteresis import loop_width_pct
from piezo_scanner.scan.metrics import (
    CENTRAL,
    NO_BIN,
    harmonic_gains_db,
    harmonics_db,
    period_samples,
    steady_window,
    tracking,
)

HARMONICS = (21, 23)


class _Lines:
    """The complete scan lines of a path fed in order, from sample ``start`` on: per line (a, b),
    the error's central sum of squares and count, its largest magnitude, and the path's min and
    max over a .. b."""

    def __init__(self, start: int):
        self.start = start
        self.n = 0
        self.prev = None  # the path's last sample
        self.last_nz = None  # index of the newest nonzero increment (x[i + 1] - x[i]), and its sign
        self.last_sign = 0.0
        self.open = None  # the turnaround that begins the line in progress
        self.buf0 = 0  # global index of the buffers' first sample
        self.e = np.zeros(0)
        self.x = np.zeros(0)
        # per line, in array columns (40 bytes a line): the central sum of squares and count, the
        # largest |error|, the path's min and max
        self.stats = tuple(array.array(t) for t in "dqddd")

    def feed(self, e: np.ndarray, x: np.ndarray) -> None:
        m = len(x)
        if not m:
            return
        n0 = self.n
        xx = x if self.prev is None else np.concatenate([[self.prev], x])
        base = n0 if self.prev is None else n0 - 1
        s = np.sign(np.diff(xx))
        nz = np.flatnonzero(s)
        idx, sg = nz + base, s[nz]
        if self.last_nz is not None:
            idx = np.concatenate([[self.last_nz], idx])
            sg = np.concatenate([[self.last_sign], sg])
        turns = []
        if idx.size >= 2:
            change = np.flatnonzero(sg[1:] != sg[:-1])
            turns = ((idx[change] + 1 + idx[change + 1]) // 2).tolist()
        if idx.size:
            self.last_nz, self.last_sign = int(idx[-1]), float(sg[-1])
        self.e = np.concatenate([self.e, e])
        self.x = np.concatenate([self.x, x])
        self.n = n0 + m
        self.prev = float(x[-1])
        lo, hi = (1.0 - CENTRAL) / 2.0, (1.0 + CENTRAL) / 2.0
        for t in turns:
            if t < self.start:
                continue
            a = self.open
            if a is not None and t > a:
                i, j = a - self.buf0, t - self.buf0 + 1
                el, xl = self.e[i:j], self.x[i:j]
                pos = (np.arange(a, t + 1) - a) / (t - a)
                c = el[(pos >= lo - 1e-12) & (pos <= hi + 1e-12)]
                for col, v in zip(
                    self.stats,
                    (
                        float(np.sum(c**2)),
                        int(c.size),
                        float(np.max(np.abs(el))),
                        float(np.min(xl)),
                        float(np.max(xl)),
                    ),
                ):
                    col.append(v)
            self.open = t
        # what a line still to close can need: from the open line's start; else from where the
        # next turnaround can be (after the newest nonzero increment, and not before ``start``)
        if self.open is not None:
            keep = self.open
        else:
            nxt = self.last_nz + 1 if self.last_nz is not None else self.n
            keep = min(self.n, max(self.start, nxt))
        if keep > self.buf0:
            self.e = self.e[keep - self.buf0 :].copy()
            self.x = self.x[keep - self.buf0 :].copy()
            self.buf0 = keep

    def tracking(self) -> dict:
        """:func:`metrics.tracking` of the lines (an even number of them, as scan_lines keeps)."""
        n = len(self.stats[0])
        squares, counts, peaks, lows, highs = (col[: max(1, n // 2 * 2)] for col in self.stats)
        lines = len(squares)

        def none(reason: str) -> dict:
            return {
                "rms_central80_pct": None,
                "peak_pct": None,
                "lines": lines,
                "reason": reason,
            }

        if not lines:
            return none(
                "no complete scan line: the desired x path does not turn (an x amplitude of 0, or "
                "a record shorter than a line)"
            )
        span = max(highs) - min(lows)
        if not span > 0:
            return none("the desired x path has no range (x amplitude 0): no % of range")
        sq, cnt = 0.0, 0
        for a, b in zip(squares, counts):
            sq += a
            cnt += b
        return {
            "rms_central80_pct": float(100.0 * math.sqrt(sq / cnt) / span) if cnt else math.nan,
            "peak_pct": float(100.0 * max(peaks) / span),
            "lines": lines,
        }


class ScanMetricsStream:
    """:func:`metrics.scan_metrics` of samples fed in order (see the module's docstring).

    ``linear``: the linear instrument's d_x, stepped along (linear.LinearDx: ``feed(u)`` and
    ``flush()`` give its outputs, possibly later than the samples); None: no
    ``hysteresis_width_pct``."""

    def __init__(
        self,
        rate_hz: float,
        frequency_hz: float,
        settle_s: float,
        waveform: str = "triangle",
        linear=None,
    ):
        self.rate_hz, self.frequency_hz, self.settle_s = rate_hz, frequency_hz, settle_s
        self.waveform = waveform
        self.P = P = period_samples(rate_hz, frequency_hz)
        self.S = int(math.ceil(settle_s * rate_hz / P)) * P  # the steady window's first sample
        self.lines = _Lines(int(math.ceil(settle_s * rate_hz - 1e-9)))
        self.n = 0
        j = np.arange(P)
        self.twiddle = {k: np.exp(-2j * np.pi * k * j / P) for k in HARMONICS}
        self.Y = {k: 0j for k in HARMONICS}
        self.F = {k: 0j for k in HARMONICS}
        self.periods = 0
        self.abs_sum = [0.0, 0.0]  # sums of |d_x| and |desired| over the window
        self._pd, self._pf, self._pu = [], [], []  # the period in progress, by chunk
        self._pn = 0
        self.last = None  # (u_x, d_x) of the last complete period
        # every sample, until one period past the settling time (a run too short to settle)
        self.head = ([], [], [])
        self.linear = linear
        self._lin = np.full(2 * P, np.nan)  # the newest 2 P outputs of ``linear``

    def feed(self, d_x: np.ndarray, desired: np.ndarray, u: np.ndarray) -> None:
        """The next samples: d_x (m), the desired d_x (m) and the drive u (m, 2), or its x column
        alone (m) without ``linear``."""
        d_x = np.asarray(d_x, float)
        desired = np.asarray(desired, float)
        u = np.asarray(u, float)
        m = len(d_x)
        if not m:
            return
        u_x = u[:, 0] if u.ndim == 2 else u
        n0 = self.n
        if self.head is not None:  # (only the samples before S + P can be needed)
            upto = max(0, self.S + self.P - n0)
            for lst, v in zip(self.head, (d_x, desired, u_x)):
                lst.append(v[:upto].copy())
        self.lines.feed(d_x - desired, desired)
        if self.linear is not None:
            self._linear_out(self.linear.feed(u.reshape(m, 2)))
        # the steady window: whole periods from S
        i = max(0, self.S - n0)
        while i < m:
            take = min(m - i, self.P - self._pn)
            # (copies: the caller may reuse its arrays)
            self._pd.append(d_x[i : i + take].copy())
            self._pf.append(desired[i : i + take].copy())
            self._pu.append(u_x[i : i + take].copy())
            self._pn += take
            i += take
            if self._pn == self.P:
                self._close_period()
        self.n = n0 + m
        if self.head is not None and self.n >= self.S + self.P:
            self.head = None  # steady: the window's figures are kept as they come

    def _close_period(self) -> None:
        d, f, u = (np.concatenate(x) for x in (self._pd, self._pf, self._pu))
        for k in HARMONICS:
            self.Y[k] += complex(np.dot(d, self.twiddle[k]))
            self.F[k] += complex(np.dot(f, self.twiddle[k]))
        self.abs_sum[0] += float(np.sum(np.abs(d)))
        self.abs_sum[1] += float(np.sum(np.abs(f)))
        self.periods += 1
        self.last = (u, d)
        self._pd, self._pf, self._pu, self._pn = [], [], [], 0

    def _linear_out(self, y: np.ndarray) -> None:
        """Outputs of ``linear``, in order: the newest 2 P are kept."""
        y = np.asarray(y, float)
        if y.size:
            self._lin = np.concatenate([self._lin, y[-self._lin.size :]])[-self._lin.size :]

    def result(self, saturated_samples: int) -> dict:
        """The metrics of the samples fed so far, as :func:`metrics.scan_metrics` gives them."""
        n, P, rate = self.n, self.P, self.rate_hz
        if self.linear is not None:
            self._linear_out(self.linear.flush())
        window, periods, steady = steady_window(n, rate, self.frequency_hz, self.settle_s)
        lin_last = self._lin[-P:] if self.linear is not None else None
        if not steady:  # shorter than the settling time and a period: the batch rule on it all
            d, f, ux = (np.concatenate(x) for x in self.head)
            last = slice(window.stop - P, window.stop)
            line_start = min(self.lines.start, window.start)
            trk = tracking(d, f, line_start)
            harm = harmonic_gains_db(d, f, window, periods)
            u_last, d_last = ux[last], d[last]
        else:
            trk = self.lines.tracking()
            harm = self._harmonics()
            u_last, d_last = self.last
            # the linear d_x of that period: the last P outputs before the samples after it
            tail = n - window.stop
            if lin_last is not None and tail:
                lin_last = self._lin[-P - tail : -tail]
        return {
            "tracking": trk,
            "harmonics_db": harm if self.waveform == "triangle" else {"h21": None, "h23": None},
            "hysteresis_width_pct": (
                loop_width_pct(lin_last, d_last) if lin_last is not None else None
            ),
            "io_loop_width_pct": loop_width_pct(u_last, d_last),
            "saturated_samples": int(saturated_samples),
            "window": {"start_s": window.start / rate, "periods": periods, "steady_state": steady},
        }

    def _harmonics(self) -> dict:
        """:func:`metrics.harmonic_gains_db` from the sums over whole periods."""
        size = self.periods * self.P // 2 + 1  # the window's rfft length
        bins = {
            k: (abs(self.Y[k]), abs(self.F[k])) if k * self.periods < size else None
            for k in HARMONICS
        }
        return harmonics_db(bins, *(NO_BIN * x for x in self.abs_sum))


def metrics_of(
    d_x: np.ndarray,
    desired: np.ndarray,
    u: np.ndarray,
    rate_hz: float,
    frequency_hz: float,
    settle_s: float,
    saturated_samples: int,
    waveform: str = "triangle",
    linear=None,
) -> dict:
    """The metrics of whole arrays through :class:`ScanMetricsStream` (the figures every command
    reports, so that a run, its recording and the offline simulation give the same ones for the
    same samples): ``u`` the drive (N, 2), or its x column without ``linear``."""
    st = ScanMetricsStream(rate_hz, frequency_hz, settle_s, waveform, linear)
    st.feed(d_x, desired, u)
    return st.result(saturated_samples)
