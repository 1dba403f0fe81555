"""The images of a case scanned by chunks, each sample binned into its pixel as the simulation
hands it on: :func:`piezo_scanner.app.afm_image.emulate`'s images of the same scan, in memory that
grows with neither the scan nor the frame (a 256-line frame at one line a second is 5 M samples).

Two passes over the image's sweep:

1. **the lines** (:class:`TraceLines`): the reference alone (the generator's blocks, no plant)
   gives the ideal path, hence the trace lines (:func:`~piezo_scanner.app.afm_image.scan_lines`'s
   rising runs of the ideal x, found chunk by chunk), the lines imaged and the pixel grid;
2. **the samples** (:class:`ImageSink`, a sink of
   :func:`piezo_scanner.loop.chunked.simulate_chunked`): each sample of those lines, its mean
   height over its interval on the tip's path and on the ideal one (its neighbours on either
   side: one sample held back until the next comes), added to its pixel's sums in sample order,
   as :func:`emulate`'s ``bincount`` adds them.

Pure numpy: no ROS.
"""

from __future__ import annotations

import numpy as np

from piezo_scanner.app.image_grid import Grid, interval_z
from piezo_scanner.core.errors import refuse
from piezo_scanner.instrument.sensors import UM

LINES_CHUNK = 1 << 16  # samples of the reference a time in the first pass


class TraceLines:
    """The rising runs of the ideal x of samples fed in order (:meth:`feed`), as
    :func:`~piezo_scanner.app.afm_image.scan_lines` finds them in the whole record: ``runs``,
    (start, stop, x at start, x at stop - 1, mean, min and max of the ideal y) of each, samples
    start .. stop - 1 (global indices), the increment between every two of them > 0. The open
    run's ideal y is held until it ends (a line's samples, not the frame's)."""

    def __init__(self):
        self.runs: list = []
        self._prev = None  # (index, x, y) of the last sample fed
        self._open = None  # (start, x at start) of the run not ended yet
        self._ys: list = []  # the open run's ideal y so far

    def feed(self, start: int, x: np.ndarray, y: np.ndarray) -> None:
        if not len(x):
            return
        if self._prev is not None:
            base = self._prev[0]
            x = np.concatenate([[self._prev[1]], x])
            y = np.concatenate([[self._prev[2]], y])
        else:
            base = start
        on = np.diff(x) > 0  # increment j: samples base + j -> base + j + 1
        was_open = self._open is not None
        edges = np.diff(np.concatenate([[was_open], on]).astype(np.int8))
        seg = 1 if was_open else 0  # the open run's samples before local index ``seg`` are held
        for j in np.flatnonzero(edges):
            j = int(j)
            if edges[j] > 0:  # a run starts at local sample j
                self._open, self._ys, seg = (base + j, float(x[j])), [], j
            else:  # the run ends at local sample j
                self._ys.append(y[seg : j + 1])
                a, x_first = self._open
                self.runs.append((a, base + j + 1, x_first, float(x[j]), *_stats(self._ys)))
                self._open, self._ys = None, []
        if self._open is not None:
            self._ys.append(y[seg:])
        self._prev = (base + len(x) - 1, float(x[-1]), float(y[-1]))

    def close(self) -> list:
        """The runs, the one open at the end of the record ended there."""
        if self._open is not None:
            a, x_first = self._open
            self.runs.append((a, self._prev[0] + 1, x_first, self._prev[1], *_stats(self._ys)))
            self._open, self._ys = None, []
        return self.runs


def _stats(parts: list) -> tuple[float, float, float]:
    ys = np.concatenate(parts)
    return float(ys.mean()), float(ys.min()), float(ys.max())


def complete_lines(runs: list, complete: float = 0.9) -> list:
    """The runs that cover at least ``complete`` of the longest one's x span (scan_lines's
    rule)."""
    if not runs:
        return []
    spans = [r[3] - r[2] for r in runs]
    top = max(spans)
    return [r for r, s in zip(runs, spans) if s >= complete * top and s > 0]


def imaged_lines(cfg, gen, dc_y: float, window_s, rows: int, label: str) -> list:
    """The ``rows`` trace lines imaged of the scan of reference generator ``gen`` (``dc_y``: the
    DC gain of its y path, um per drive unit): the
    middle ``rows`` of the complete trace lines of the samples in ``window_s`` (s), as
    :func:`~piezo_scanner.app.afm_image.run_cases` picks them; then the complete lines among
    those (emulate's own look at them)."""
    rate = cfg.rate_hz
    t0, t1 = window_s
    a = max(0, int(np.ceil(t0 * rate - 1e-9)) - 1)
    b = int(np.floor(t1 * rate + 1e-9)) + 2
    finder = TraceLines()
    for lo in range(a, b, LINES_CHUNK):
        m = min(LINES_CHUNK, b - lo)
        t = np.arange(lo, lo + m) / rate
        inside = np.flatnonzero((t >= t0) & (t <= t1))
        if not inside.size:
            continue
        _, ry, _, desired = gen.block(lo, m)
        finder.feed(lo + int(inside[0]), desired[inside], dc_y * ry[inside] * UM)
    lines = complete_lines(finder.close())
    if len(lines) < rows:
        refuse("rows", rows, f"at most {len(lines)} for the samples of the {label} run")
    k0 = (len(lines) - rows) // 2
    first, last = lines[k0][0], lines[k0 + rows - 1][1]
    inside = [r for r in finder.runs if r[0] >= first and r[1] <= last]
    return complete_lines(inside)


class ImageSink:
    """A sink of :func:`~piezo_scanner.loop.chunked.simulate_chunked`: the samples of ``lines``
    (from :func:`imaged_lines`), binned into ``grid`` (image_grid.Grid) for each surface, their
    interval means taken over ``oversample`` points (image_grid.interval_z), the neighbours
    clamped at the first and the last sample of the lines as emulate clamps them at the ends of
    its record."""

    def __init__(self, lines: list, grid, row_of_line, surfaces, oversample: int, dc_y: float):
        self.S, self.E = lines[0][0], lines[-1][1]
        self.starts = np.array([r[0] for r in lines], np.int64)
        self.stops = np.array([r[1] for r in lines], np.int64)
        self.row_of_line = row_of_line
        self.grid, self.surfaces, self.m, self.dc_y = grid, surfaces, oversample, dc_y
        n = grid.rows * grid.cols
        self.sums = [(np.zeros(n), np.zeros(n)) for _ in surfaces]
        self.cnt = np.zeros(n, np.int64)
        self.g = np.empty(0, np.int64)  # the samples held: the last one binned, and those after
        self.act = np.empty((0, 2))
        self.ide = np.empty((0, 2))
        self.next = self.S  # the first sample not binned yet

    def feed(self, c) -> None:
        lo, hi = max(self.S, c.start), min(self.E, c.start + len(c))
        if lo >= hi:
            return
        i, j = lo - c.start, hi - c.start
        ide = np.column_stack([c.desired_dx_m[i:j], self.dc_y * c.r[i:j, 1] * UM])
        self.g = np.concatenate([self.g, np.arange(lo, hi)])
        self.act = np.concatenate([self.act, c.d[i:j]])
        self.ide = np.concatenate([self.ide, ide])
        self._bin()

    def _bin(self) -> None:
        g, S, E = self.g, self.S, self.E
        p0 = int(self.next - g[0])
        last = len(g) - 1 if g[-1] == E - 1 else len(g) - 2  # (a sample needs its next one)
        if last < p0:
            return
        p = np.arange(p0, last + 1)
        gp = g[p]
        prev = np.where(gp > S, p - 1, p)
        nxt = np.where(gp < E - 1, p + 1, p)
        li = np.searchsorted(self.starts, gp, "right") - 1
        on = (li >= 0) & (gp < self.stops[np.maximum(li, 0)])
        p, prev, nxt, li = p[on], prev[on], nxt[on], li[on]
        flat, keep = self.grid.pixels_of(self.ide[p, 0], self.row_of_line[li])
        p, prev, nxt = p[keep], prev[keep], nxt[keep]
        for surface, (s_act, s_ide) in zip(self.surfaces, self.sums):
            z_act = interval_z(surface, self.act[p], self.act[prev], self.act[nxt], self.m)
            z_ide = interval_z(surface, self.ide[p], self.ide[prev], self.ide[nxt], self.m)
            np.add.at(s_act, flat, z_act)
            np.add.at(s_ide, flat, z_ide)
        np.add.at(self.cnt, flat, 1)
        self.next = int(g[last]) + 1
        # held on: the last one binned (the previous sample of the next) and those after it
        self.g, self.act, self.ide = g[last:], self.act[last:], self.ide[last:]

    @property
    def complete(self) -> bool:
        return self.next == self.E


def images(
    cfg,
    spec,
    window_s,
    case: tuple,
    rows: int,
    cols: int,
    surfaces: list,
    oversample: int = 8,
    method: str = "auto",
    max_duration_s: float | None = None,
) -> list:
    """The images of ``surfaces`` on the scan ``spec`` of ``case`` (label, controller,
    feedforward), its image's lines in ``window_s`` (as
    :func:`~piezo_scanner.app.afm_image.case_spec` frames it), simulated by chunks and binned as
    the samples come: the AfmImages :func:`~piezo_scanner.app.afm_image.images_from_runs` makes of
    :func:`~piezo_scanner.app.afm_image.run_cases`'s runs (trace lines, ``rows`` x ``cols``), with
    their meta."""
    from piezo_scanner.loop.chunked import simulate_chunked
    from piezo_scanner.scan.paths import path_models
    from piezo_scanner.scan.plan import RunPlan
    from piezo_scanner.scan.reference import ReferenceGenerator

    label, controller, feedforward = case
    spec.check(cfg.rate_hz, cfg.rail_V, max_duration_s)
    gen = ReferenceGenerator(cfg, spec, path=RunPlan.build(cfg, spec).path)
    dc_y = path_models(cfg, spec.controller, spec.shift_rad_s)[2]  # um per drive unit
    lines = imaged_lines(cfg, gen, dc_y, window_s, rows, label)
    mean_y = np.array([r[4] for r in lines])
    grid = Grid(
        min(r[2] for r in lines),
        max(r[3] for r in lines),
        mean_y,
        len(lines),
        rows,
        cols,
        lambda: max(r[6] for r in lines) - min(r[5] for r in lines),
    )
    row_of_line = grid.rows_of(mean_y)

    def sinks(n):
        return [ImageSink(lines, grid, row_of_line, surfaces, oversample, dc_y)]

    run = simulate_chunked(cfg, spec, method, sinks, max_duration_s=max_duration_s)
    sink = run.sinks[0]
    if not sink.complete:
        refuse("rows", rows, f"at most the lines the {label} run reached")
    rate = cfg.rate_hz
    speeds = [
        abs(x1 - x0) / ((b - 1) / rate - a / rate)
        for a, b, x0, x1, *_ in lines
        if (b - 1) / rate > a / rate
    ]
    meta = {
        "controller": controller,
        "feedforward": feedforward,
        "window_s": (sink.S / rate, (sink.E - 1) / rate),
        "method": run.method,
        "saturated_samples": int(run.saturated_samples),
        "spec": spec,
        "metrics": run.metrics,
    }
    out = []
    for surface, (s_act, s_ide) in zip(surfaces, sink.sums):
        img = grid.image(
            surface,
            s_act,
            s_ide,
            sink.cnt,
            speeds,
            label,
            {"lines": len(lines), "trace_only": True},
        )
        img.meta.update(meta)
        out.append(img)
    return out
