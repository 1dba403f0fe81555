"""The record a graph run keeps of its loop's samples, in memory that does not grow with the scan.

:class:`Collector` takes the loop's messages by sample index, in any order (a drive, a measurement,
a zero drive of the plant, a reference block of the generator), and hands the samples, in order,
to the scan's metrics (:class:`piezo_scanner.scan.metrics_stream.ScanMetricsStream`) once
they can no longer change. A run of up to ``keep`` samples keeps every sample (the run's arrays,
for its plot and its ``.npz``); a longer one keeps the newest ``window`` samples by index, and of
the rest only the metrics' sums, the gaps and an envelope of the trace for the plot.

The figures are those of the samples up to the first one that no measurement came for (a sample
the plant drove zero counts with its zero drive), as the recording's reader gives them.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.scan.metrics_stream import ScanMetricsStream

# a run of up to this many samples keeps them all (52 s at 20 kHz: 77 MB)
KEEP_SAMPLES = 1 << 20
# a longer run keeps this many of the newest samples by index (6.5 s at 20 kHz: 9.4 MB); a message
# for a sample more than half of it behind the newest is counted as late and left out
WINDOW_SAMPLES = 1 << 17
# the envelope of a long run's trace: at most this many bins (min and max of d_x, desired, error)
ENVELOPE_BINS = 4000
# a trace of more samples than this is plotted as its envelope (one sample a pixel is long past)
PLOT_SAMPLES_MAX = 100_000

# a row: u_x, u_y, V_x, V_y, d_x, d_y; its drive part and its measurement part (native float64)
_ROW, _DRIVE, _MEASUREMENT = struct.Struct("=6d"), struct.Struct("=2d"), struct.Struct("=4d")


@dataclass
class RunResult:
    t: np.ndarray
    r: np.ndarray  # (N, 2)
    u: np.ndarray  # (N, 2) drive command
    V: np.ndarray  # (N, 2) V_x-, V_y-
    d: np.ndarray  # (N, 2) d_x, d_y, m
    desired_dx_m: np.ndarray
    raw_x: np.ndarray
    saturated_samples: int
    rejected_inputs: int
    method: str  # 'block' or 'stepped'
    meta: dict = field(default_factory=dict)


def runs_of(samples) -> list[list[int]]:
    """Sorted sample indices as [first, last] runs of consecutive ones ([3, 4, 5, 9] -> [[3, 5],
    [9, 9]])."""
    idx = np.asarray(samples, np.int64)
    if not idx.size:
        return []
    cut = np.flatnonzero(np.diff(idx) != 1) + 1
    return [[int(r[0]), int(r[-1])] for r in np.split(idx, cut)]


def restart_index(ks) -> int:
    """Where the messages of a scan started again from sample 0 (the plant's reset) begin in
    ``ks``, the sample indices of a topic's latest messages in the order they came: at the last 0
    that follows a higher index; ``len(ks)`` when none does (no message of the new scan yet, or
    only the first scan's own start)."""
    for i in range(len(ks) - 1, 0, -1):
        if ks[i] == 0 and ks[i - 1] > 0:
            return i
    return len(ks)


def _add_runs(runs: list[list[int]], new: list[list[int]]) -> None:
    """Append the runs ``new`` (after those of ``runs``), merging a run that continues the last."""
    for a, b in new:
        if runs and runs[-1][1] + 1 == a:
            runs[-1][1] = b
        else:
            runs.append([a, b])


class Envelope:
    """Min and max of d_x, the desired d_x and the error per bin of ``step`` samples (whole periods
    of the scan): a long run's trace, for its plot."""

    def __init__(self, n: int, bins: int = ENVELOPE_BINS, period: int = 1):
        # a bin of whole scan periods (``period`` samples), so that each holds the path's range
        self.step = max(1, -(-(-(-n // bins)) // period)) * period
        nb = -(-n // self.step)
        self.lo = np.full((nb, 3), np.inf)
        self.hi = np.full((nb, 3), -np.inf)
        self.n = 0

    def feed(self, start: int, d_x: np.ndarray, desired: np.ndarray) -> None:
        if not len(d_x):
            return
        v = np.column_stack([d_x, desired, d_x - desired])
        b = (np.arange(start, start + len(d_x)) // self.step).astype(np.int64)
        cut = np.flatnonzero(np.diff(b)) + 1
        first = np.concatenate([[0], cut])
        bins = b[first]
        np.minimum.at(self.lo, bins, np.minimum.reduceat(v, first, axis=0))
        np.maximum.at(self.hi, bins, np.maximum.reduceat(v, first, axis=0))
        self.n = start + len(d_x)

    def arrays(self, rate_hz: float) -> dict:
        """t (s, each bin's middle), and lo/hi (bins, 3) of d_x, desired, error (m), over the bins
        fed."""
        nb = -(-self.n // self.step)
        t = (np.arange(nb) * self.step + 0.5 * self.step) / rate_hz
        return {"t": t, "lo": self.lo[:nb], "hi": self.hi[:nb], "step": self.step}


def envelope_of(d_x: np.ndarray, desired: np.ndarray, rate_hz: float, period: int = 1) -> dict:
    """:class:`Envelope` arrays of a whole trace (``period``: the scan's, in samples)."""
    env = Envelope(len(d_x), period=period)
    env.feed(0, d_x, desired)
    return env.arrays(rate_hz)


class Collector:
    """Samples by index (see the module's docstring). ``reference``: the scan's own reference
    (reference.ReferenceGenerator), used where no block of the loop's generator came; ``stream``:
    the metrics fed in order (None: an excitation, no scan metrics)."""

    def __init__(
        self,
        n: int,
        reference=None,
        stream: ScanMetricsStream | None = None,
        keep: int | None = None,
        window: int | None = None,
    ):
        keep = KEEP_SAMPLES if keep is None else keep
        window = WINDOW_SAMPLES if window is None else window
        self.n = n
        self.W = W = n if n <= keep else min(n, window)
        self.keeps_all = W == n
        self.rows = np.full((W, 6), np.nan)  # u_x, u_y, V_x, V_y, d_x, d_y: one row a sample
        self.ref = np.full((W, 3), np.nan)  # r_x, r_y, desired d_x (m) as the generator sent them
        self._seen = bytearray(W)  # whether the sample's measurement came
        self._driven = bytearray(W)  # whether a drive of the sample came (the first is kept)
        self._zeroed = bytearray(W)  # whether the plant drove the sample zero
        self.reference, self.stream = reference, stream
        self.done = 0  # samples finalized: handed to the metrics, their slots free
        self.end = None  # the first sample no measurement came for, once finalized
        self.count = 0  # samples whose measurement came
        self.driven = 0  # samples whose drive (or the plant's zero drive) came
        self.late = 0  # messages for samples already finalized (left out)
        self.t_first = self.t_last = None  # wall time of the first and the newest new sample
        self._blocks: list = []  # reference blocks (start, rows) beyond the window, in order
        self._gaps = {"drive": [], "measurement": []}  # runs of the finalized samples
        self._zero_runs: list[list[int]] = []
        self._last_seen = -1
        period = stream.P if stream is not None else 1
        self.envelope = None if self.keeps_all else Envelope(n, period=period)

    # --- the samples as they come -------------------------------------------------------------

    def _slot(self, k: int) -> int | None:
        """The slot of sample k, room made for it; None when it is out of the run or finalized."""
        if not 0 <= k < self.n:
            return None
        if k < self.done:
            self.late += 1
            return None
        if not self.keeps_all and k >= self.done + self.W - self.W // 4:
            self._finalize(k - self.W // 2 + 1)
        return k % self.W

    def _new(self, k: int):
        self.count += 1
        self._last_seen = max(self._last_seen, k)
        now = time.monotonic()
        if self.t_first is None:
            self.t_first = now
        self.t_last = now

    def loop_rtf(self, rate_hz: float, paused_s: float = 0.0) -> float:
        """Real-time factor of the loop itself: from its first sample to its last (start-up left
        out), ``paused_s`` of wall time the loop was held paused left out too."""
        if self.t_first is None or self.t_last <= self.t_first:
            return 0.0
        busy = self.t_last - self.t_first - paused_s
        return (self.count - 1) / rate_hz / busy if busy > 0 else 0.0

    def on_sample(self, k, ux, uy, vx, vy, dx, dy):
        """A whole sample at once (composed: the plant's hook), as the plant applied it."""
        i = self._slot(k)
        if i is None:
            return
        if not self._seen[i]:
            self._seen[i] = 1
            self._new(k)
        if not self._driven[i]:
            self._driven[i] = 1
            self.driven += 1
        _ROW.pack_into(self.rows, _ROW.size * i, ux, uy, vx, vy, dx, dy)

    def on_drive(self, k, ux, uy):
        # the first copy of each sample is kept, as the recording's reader keeps it: a restarted
        # controller's drive from behind does not replace the one the loop used; a sample the plant
        # drove zero keeps its zero (on_zero_drive)
        i = self._slot(k)
        if i is not None and not self._driven[i]:
            self._driven[i] = 1
            self.driven += 1
            _DRIVE.pack_into(self.rows, _ROW.size * i, ux, uy)

    def on_zero_drive(self, k):
        """The plant drove sample k zero (no drive came in time): that is what it applied, whatever
        drive for k comes late."""
        i = self._slot(k)
        if i is None:
            return
        if not self._driven[i]:
            self._driven[i] = 1
            self.driven += 1
        self._zeroed[i] = 1
        _DRIVE.pack_into(self.rows, _ROW.size * i, 0.0, 0.0)

    def on_measurement(self, k, vx, vy, dx, dy):
        i = self._slot(k)
        if i is not None and not self._seen[i]:
            self._seen[i] = 1
            self._new(k)
            _MEASUREMENT.pack_into(self.rows, _ROW.size * i + _DRIVE.size, vx, vy, dx, dy)

    def on_block(self, start: int, x, y, desired) -> None:
        """A reference block of the loop's generator (a later block of the same samples: a
        run-time change, which the generator sends from its next block on, replaces it)."""
        if not 0 <= start < self.n:
            return
        m = min(len(x), self.n - start)
        rows = np.column_stack([x[:m], y[:m], desired[:m]])
        self._blocks.append((start, rows))
        self._place_blocks()

    def _place_blocks(self) -> None:
        """Write what the window holds of the pending blocks, in the order they came; keep the
        rest."""
        keep = []
        hi = self.done + self.W
        for start, rows in self._blocks:
            a, b = max(start, self.done), min(start + len(rows), hi)
            if a < b:
                idx = np.arange(a, b) % self.W
                self.ref[idx] = rows[a - start : b - start]
            if start + len(rows) > hi:
                cut = max(start, hi)
                keep.append((cut, rows[cut - start :]))
        self._blocks = keep

    def complete(self) -> bool:
        """Every sample's measurement and drive came."""
        return self.count >= self.n and self.driven >= self.n

    # --- finalizing -----------------------------------------------------------------------------

    def _finalize(self, upto: int) -> None:
        """Hand samples done .. upto - 1 to the metrics, note their gaps, free their slots: a window
        at a time (the samples past the window have no slot yet: none of theirs came)."""
        upto = min(upto, self.n)
        while self.done < upto:
            self._finalize_window(min(upto, self.done + self.W))

    def _finalize_window(self, upto: int) -> None:
        """_finalize of at most a window's samples."""
        a = self.done
        # the slots: a slice where they do not wrap around (every sample of a run kept whole)
        i0, i1 = a % self.W, (upto - 1) % self.W + 1
        idx = slice(i0, i1) if i1 > i0 else np.arange(a, upto) % self.W
        rows, ref = self.rows[idx], self.ref[idx]
        seen = np.frombuffer(self._seen, np.uint8)[idx].astype(bool)
        driven = np.frombuffer(self._driven, np.uint8)[idx].astype(bool)
        zeroed = np.frombuffer(self._zeroed, np.uint8)[idx]
        _add_runs(self._gaps["measurement"], runs_of(a + np.flatnonzero(~seen)))
        _add_runs(self._gaps["drive"], runs_of(a + np.flatnonzero(~driven)))
        _add_runs(self._zero_runs, runs_of(a + np.flatnonzero(zeroed)))
        if self.end is None:
            missing = np.flatnonzero(~seen)
            stop = int(missing[0]) if missing.size else upto - a
            if missing.size:
                self.end = a + stop
            self._feed(a, rows[:stop], ref[:stop])
        if not self.keeps_all:
            self.rows[idx] = np.nan
            self.ref[idx] = np.nan
            for flags in (self._seen, self._driven, self._zeroed):
                np.frombuffer(flags, np.uint8)[idx] = 0
        self.done = upto
        self._place_blocks()

    def _feed(self, start: int, rows: np.ndarray, ref: np.ndarray) -> None:
        if not len(rows):
            return
        desired = self._reference_where_none(start, ref)[2]
        if self.stream is not None:
            self.stream.feed(rows[:, 4], desired, rows[:, 0:2])
        if self.envelope is not None:
            self.envelope.feed(start, rows[:, 4], desired)

    def _reference_where_none(self, start: int, ref: np.ndarray):
        """(r_x, r_y, desired) of samples start .. start + len(ref) - 1: the blocks' values, the
        scan's own where no block came."""
        got = ~np.isnan(ref[:, 2])
        if got.all() or self.reference is None:
            return ref[:, 0], ref[:, 1], ref[:, 2]
        rx, ry, _, desired = self.reference.block(start, len(ref))
        return tuple(np.where(got, ref[:, i], v) for i, v in enumerate((rx, ry, desired)))

    def finish(self) -> int:
        """Finalize every sample; the number of samples the figures cover (up to the first one no
        measurement came for)."""
        self._finalize(self.n)
        return self.n if self.end is None else self.end

    # --- what the record says -----------------------------------------------------------------

    def gaps(self) -> dict:
        """{'drive': [[a, b], ...], 'measurement': [...]}: the runs of samples, up to the last
        measured one, that no message of that topic came for (neither a drive nor the plant's
        zero_drive)."""
        self._finalize(self.n)
        end = self._last_seen + 1
        return {
            topic: [[a, min(b, end - 1)] for a, b in runs if a < end]
            for topic, runs in self._gaps.items()
        }

    def zero_runs(self) -> list[list[int]]:
        """The runs of samples the plant drove zero."""
        self._finalize(self.n)
        return [list(r) for r in self._zero_runs]

    def missing_text(self) -> str:
        """What the collector still waits for, in words (the first indices of each)."""
        parts = []
        hi = min(self.n, self.done + self.W)
        k = np.arange(self.done, hi)
        for what, topic, flags in (
            ("the drives", "drive", self._driven),
            ("the measurements", "measurement", self._seen),
        ):
            miss = k[np.frombuffer(flags, np.uint8)[k % self.W] == 0]
            runs = self._gaps[topic] + runs_of(miss) + ([[hi, self.n - 1]] if hi < self.n else [])
            total = sum(b - a + 1 for a, b in runs)
            if total:
                first = [x for a, b in runs for x in range(a, min(b, a + 4) + 1)][:5]
                parts.append(
                    f"{what} of {total} sample(s) missing ({', '.join(map(str, first))}"
                    f"{', ...' if total > 5 else ''})"
                )
        return "; ".join(parts) or "nothing missing"

    def arrays(self, n_done: int, rate_hz: float):
        """(t, r (n, 2), u, V, d, desired, raw) of samples 0 .. n_done - 1: every sample of a run
        that keeps them all; else None."""
        if not self.keeps_all:
            return None
        rx, ry, desired = self._reference_where_none(0, self.ref[:n_done])
        raw = (
            self.reference.block(0, n_done)[2]
            if self.reference is not None
            else np.full(n_done, math.nan)
        )
        rows = self.rows[:n_done]
        t = np.arange(n_done) / rate_hz
        return t, np.column_stack([rx, ry]), rows[:, 0:2], rows[:, 2:4], rows[:, 4:6], desired, raw
