"""What `piezo-scanner plot` draws of a recording, in memory that does not grow with it.

A recording of up to ``keep`` samples (PLOT_KEEP: 52 s at 20 kHz, as `run --keep-samples`) is read
whole and drawn sample by sample. A longer one is read chunk by chunk (:mod:`.stream_read`, as
`analyze` reads it) over its longest stretch without gaps, and gives:

* the envelope: the min and the max of d_x, of the desired d_x and of the error per bin of whole
  scan periods (:class:`~piezo_scanner.loop.run_record.Envelope`, what `run` plots of a long scan);
* FULL_PERIODS scan periods sample by sample from the start of the steady-state window;
* the x-y path, every ``xy_every``-th sample (at most XY_POINTS points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_scanner.loop.run_record import Envelope
from piezo_scanner.recordings.read import load, recorded_setup
from piezo_scanner.recordings.stream_read import Fallback, census
from piezo_scanner.scan.params import spec_from_params

PLOT_KEEP = 1 << 20  # samples drawn one by one (52 s at 20 kHz)
XY_POINTS = 200_000  # points of the x-y path of a longer recording
FULL_PERIODS = 4  # scan periods drawn in full from the steady-state window of a longer recording


@dataclass
class Traces:
    """A recording's traces for its plots (see the module's docstring); displacements in m."""

    rate_hz: float
    n: int  # samples the recording holds (drive and measurement both), gaps included
    t_s: np.ndarray  # the samples drawn one by one: their times, s
    d_x: np.ndarray
    desired: np.ndarray
    xy: tuple[np.ndarray, np.ndarray]  # d_x, d_y of the x-y path
    xy_every: int = 1  # the path holds every this-many-th sample
    envelope: dict | None = None  # Envelope.arrays, bins without samples dropped; None: short
    # [first, stop) of the samples the traces cover
    stretch: tuple[int, int] = (0, 0)
    steady_from: int = 0  # the first sample of the steady-state window


class _Tap:
    """A tap of :meth:`.stream_read.Census.feed`: the envelope, the full window and the sampled
    x-y path of the samples ``a`` .. ``b`` - 1 as they come."""

    takes_dy = True  # (the stream's window hands on d_y too)

    def __init__(self, a: int, b: int, period: int, full: tuple[int, int], every: int):
        self.pos = a
        self.env = Envelope(b, period=period)
        self.full = full
        self.every = every
        self.parts: dict[str, list] = {"d_x": [], "desired": [], "x": [], "y": []}

    def feed(self, d_x, desired, u, d_y) -> None:
        p, m = self.pos, len(d_x)
        self.env.feed(p, d_x, desired)
        lo, hi = max(self.full[0], p), min(self.full[1], p + m)
        if lo < hi:
            self.parts["d_x"].append(d_x[lo - p : hi - p].copy())
            self.parts["desired"].append(desired[lo - p : hi - p].copy())
        first = (-p) % self.every
        self.parts["x"].append(d_x[first :: self.every].copy())
        self.parts["y"].append(d_y[first :: self.every].copy())
        self.pos = p + m

    def joined(self, key: str) -> np.ndarray:
        return np.concatenate(self.parts[key]) if self.parts[key] else np.zeros(0)


def recording_traces(
    path: str, settle_s: float = 0.0, first: int = 0, keep: int | None = None
) -> Traces:
    """The traces of the recording at ``path`` (errors as :func:`.read.load`'s). The steady-state
    window starts ``settle_s`` (s of simulated time) after sample ``first`` (the metrics' window:
    a longer recording's full window starts there). ``keep``: PLOT_KEEP unless given."""
    c = census(path)
    if c.n <= (PLOT_KEEP if keep is None else keep) or not c.exact:
        return _loaded(path, settle_s, first)
    rec = c.recording()
    cfg, ov, _ = recorded_setup(rec, path)
    spec = spec_from_params(ov)
    rate = cfg.rate_hz
    period = max(1, int(round(rate / spec.frequency_hz)))
    a, b = c.longest_run()
    start = min(max(a, first + int(round(settle_s * rate))), b)
    full = (start, min(b, start + FULL_PERIODS * period))
    every = max(1, -(-(b - a) // XY_POINTS))
    tap = _Tap(a, b, period, full, every)
    try:
        c.feed(a, b, [(a, b, tap, False)])
    except Fallback:
        return _loaded(path, settle_s, first)
    env = tap.env.arrays(rate)
    keep_bins = np.isfinite(env["lo"][:, 0])
    env = {k: (v[keep_bins] if k != "step" else v) for k, v in env.items()}
    return Traces(
        rate_hz=rate,
        n=c.n,
        t_s=np.arange(full[0], full[1]) / rate,
        d_x=tap.joined("d_x"),
        desired=tap.joined("desired"),
        xy=(tap.joined("x"), tap.joined("y")),
        xy_every=every,
        envelope=env,
        stretch=(a, b),
        steady_from=start,
    )


def _loaded(path: str, settle_s: float, first: int) -> Traces:
    """Every sample, read whole (NaN where a topic misses one)."""
    rec = load(path)
    smp = rec.samples()
    return Traces(
        rate_hz=rec.rate_hz,
        n=smp.n,
        t_s=np.arange(smp.n) / rec.rate_hz,
        d_x=smp.m[:, 2],
        desired=smp.desired_dx,
        xy=(smp.m[:, 2], smp.m[:, 3]),
        stretch=(0, smp.n),
        steady_from=first + int(round(settle_s * rec.rate_hz)),
    )
