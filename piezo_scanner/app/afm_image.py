"""The image an AFM would record with the emulated scanner: corrugations and hysteresis seen in a
picture.

An instrument samples the height under the tip along the path the scanner really takes, but files
each sample under the position it asked for: the raster grid of the ideal path (the desired triangle
in x, the slow ramp in y, both at the DC gain of the path driven). Any tracking error of the tube
therefore moves the features of the picture. In open loop the 21st harmonic of a 40 Hz triangle (840
Hz) excites the lightly damped 849 Hz resonance (Fig. 6): the tip ripples along every trace line and
a straight edge crossed by the lines comes out wavy, the waviness at ``corrugation_hz / line speed``
cycles per m along x. PVPF damping with the closed-loop feed-forward (Figs. 14-16) takes it away.

* Surfaces (:mod:`piezo_scanner.app.surfaces`, re-exported here): :class:`Flat`, :class:`Step`,
  :class:`Grating`, :class:`Particles`; :func:`calibration_sample`.
* :func:`emulate`: samples -> :class:`AfmImage`. :func:`run_cases` scans the cases (open loop, PVPF,
  PVPF + feed-forward) framed for an image, :func:`images_from_runs` images a surface on those
  scans, :func:`images_for_cases` does both; :func:`report_images`: the figure and numbers of the
  report.
* :func:`edge_shift_m`, :func:`ripple`: the apparent edge of a :class:`Step` per row, and its
  ripple (:mod:`piezo_scanner.app.image_edges`, re-exported here).
* :func:`plot_images`: PNG (the `piezo-scanner image` subcommand is in
  :mod:`piezo_scanner.app.cli`).
* :mod:`piezo_scanner.app.image_stream`: the images of :func:`image_cases` binned as a simulation
  by chunks hands on its samples, :func:`emulate`'s bit for bit.

Every case scans the same area (its drive set from the DC gain of its path), so at the same
electrode voltage: above 37 V the hysteresis of ``config/voltage.yaml`` distorts all of them alike.

Pure numpy (and matplotlib, Agg, for the PNG): no ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from piezo_scanner.app.image_edges import (  # the edge metrics are re-exported (the API)
    Ripple,  # noqa: F401
    corrugation_hz,
    edge_shift_m,  # noqa: F401
    ripple,
)
from piezo_scanner.app.image_grid import AfmImage, Grid, interval_z  # (AfmImage: the API)
from piezo_scanner.app.surfaces import (  # the surfaces are re-exported (the API)
    DIAGONAL_STEP,
    Flat,  # noqa: F401
    Grating,  # noqa: F401
    Particles,  # noqa: F401
    Step,  # noqa: F401
    Sum,  # noqa: F401
    Surface,
    calibration_sample,
)
from piezo_scanner.core.errors import PiezoScannerError, refuse
from piezo_scanner.instrument.sensors import UM

DEFAULT_CASES = (
    ("open loop", "off", "none"),
    ("PVPF", "pvpf", "none"),
    ("PVPF + feed-forward", "pvpf", "closed-loop"),
)
LINES_RANGE = (8, 512)


# ---------------------------------------------------------------------------------------- the image


def scan_lines(ideal_x_m: np.ndarray, direction: int = 1, complete: float = 0.9) -> list[tuple]:
    """The scan lines of the ideal x: [(start, stop), ...] sample slices of monotonic runs of
    ``direction`` (+1 trace, rising x; -1 retrace), read from the increments of x, both turning
    samples included. Runs that cover less than ``complete`` of the longest run's x span (cut by the
    ends of the record) are left out."""
    x = np.asarray(ideal_x_m, float)
    sgn = np.sign(np.diff(x))
    on = np.concatenate([[False], sgn == direction, [False]])
    edges = np.flatnonzero(np.diff(on.astype(np.int8)))
    runs = [
        (int(a), int(b) + 1) for a, b in zip(edges[::2], edges[1::2])
    ]  # increments k..m-1: samples k..m
    if not runs:
        return []
    spans = np.array([np.ptp(x[a:b]) for a, b in runs])
    return [r for r, s in zip(runs, spans) if s >= complete * spans.max() and s > 0]


def emulate(
    t,
    actual_xy_m,
    ideal_xy_m,
    surface: Surface,
    pixels=(64, 64),
    trace_only: bool = True,
    oversample: int = 8,
    label: str = "",
) -> AfmImage:
    """The image of ``surface`` recorded along the tip path ``actual_xy_m`` (N, 2), each sample
    filed at its ideal position ``ideal_xy_m`` (N, 2), as the instrument assumes the tip is where it
    was told to be.

    Lines are the monotonic runs of the ideal x (:func:`scan_lines`): trace (rising x) only by
    default, or trace and retrace. A trace line goes to the row of its mean ideal y, a retrace line
    to the row of the trace line before it, a sample to the column of its ideal x; a pixel is the
    mean of its samples. The grid spans the lines' ideal x and, in y, one row per line pitch centred
    on the first and last trace line (``pixels[0]`` trace lines give one per row).

    A sample is the mean height over its sample interval (an integrating converter; at 30 V and 40
    Hz the tip moves 15 nm per sample), taken at ``oversample`` points on the path interpolated half
    way to each neighbour; ``oversample=1``: the height at the sample point. Point samples locate a
    sharp edge only to the sample spacing, a ripple of spacing / sqrt(12) in the edge that the
    scanner has nothing to do with.
    """
    t = np.asarray(t, float)
    act = np.asarray(actual_xy_m, float)
    ide = np.asarray(ideal_xy_m, float)
    n = t.size
    if t.ndim != 1 or n < 2:
        refuse("t", f"shape {t.shape}", "a 1-D array of at least 2 sample times")
    for name, a in (("actual_xy_m", act), ("ideal_xy_m", ide)):
        if a.shape != (n, 2):
            refuse(name, f"shape {a.shape}", f"({n}, 2): x and y of each sample time, m")
        if not np.all(np.isfinite(a)):
            refuse(name, "non-finite values", "finite positions, m")
    try:
        rows, cols = (int(p) for p in pixels)
        ok = rows >= 1 and cols >= 1 and (rows, cols) == tuple(pixels)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        refuse("pixels", pixels, "(rows, cols), integers >= 1")
    if not (isinstance(oversample, (int, np.integer)) and 1 <= oversample <= 64):
        refuse("oversample", oversample, "an integer in [1, 64]")

    lines = scan_lines(ide[:, 0], 1)
    n_trace = len(lines)
    if not n_trace:
        refuse(
            "ideal_xy_m",
            "no complete trace line",
            "an ideal x that rises over at least one whole line",
        )
    if not trace_only:
        lines += scan_lines(ide[:, 0], -1)
    idx = np.concatenate([np.arange(a, b) for a, b in lines])
    line_of = np.concatenate([np.full(b - a, k) for k, (a, b) in enumerate(lines)])
    xi, yi = ide[idx, 0], ide[idx, 1]
    mean_y = np.array([ide[a:b, 1].mean() for a, b in lines])
    # a retrace line shares the row of the trace line before it (the first one: the one after it)
    starts = np.array([a for a, _ in lines[:n_trace]])
    pair = [
        k if k < n_trace else max(int(np.searchsorted(starts, lines[k][0])) - 1, 0)
        for k in range(len(lines))
    ]

    grid = Grid(
        float(xi.min()), float(xi.max()), mean_y, n_trace, rows, cols, lambda: float(np.ptp(yi))
    )
    row_of_line = grid.rows_of(mean_y)[pair]
    flat, keep = grid.pixels_of(xi, row_of_line[line_of])
    k = idx[keep]
    z_act = _interval_mean(surface, act, k, oversample)
    z_ide = _interval_mean(surface, ide, k, oversample)
    cnt = np.bincount(flat, minlength=rows * cols)
    speeds = [
        abs(ide[b - 1, 0] - ide[a, 0]) / (t[b - 1] - t[a]) for a, b in lines if t[b - 1] > t[a]
    ]
    return grid.image(
        surface,
        np.bincount(flat, z_act, rows * cols),
        np.bincount(flat, z_ide, rows * cols),
        cnt,
        speeds,
        label,
        {"lines": len(lines), "trace_only": bool(trace_only)},
    )


def _interval_mean(surface: Surface, xy: np.ndarray, k: np.ndarray, m: int) -> np.ndarray:
    """The mean height of ``surface`` over the sample intervals of samples ``k`` of the path ``xy``
    (N, 2): ``m`` points, each half interval on the straight line to the neighbouring sample."""
    if m == 1:
        return surface(xy[k, 0], xy[k, 1])
    z = np.empty(k.size)
    # by slices of INTERVAL_SLICE samples (each sample's value alone: the same values, without
    # m points of every sample of a long frame held at once)
    for a in range(0, k.size, INTERVAL_SLICE):
        ks = k[a : a + INTERVAL_SLICE]
        here = xy[ks]
        prev, nxt = xy[np.maximum(ks - 1, 0)], xy[np.minimum(ks + 1, len(xy) - 1)]
        z[a : a + ks.size] = interval_z(surface, here, prev, nxt, m)
    return z


INTERVAL_SLICE = 1 << 16  # samples of _interval_mean at a time


# --------------------------------------------------------------------------------------------- runs


def image_spec(base_spec, rows: int, transient_s: float = 0.1):
    """(spec, (t0, t1)) of a scan that images ``rows`` trace lines on one upward sweep of the y
    ramp.

    :func:`piezo_scanner.scan.raster.ramp` goes 0 -> +A -> -A -> +A ..., one sweep each way
    per half frame; its upward sweeps run over [(m + 3/4) F, (m + 5/4) F]. The frame F = 2 (rows +
    1) / f gives each sweep rows + 1 periods, so rows whole trace lines fit in it; the first upward
    sweep that starts after ``transient_s`` is used (the open-loop resonance decays with tau = 33
    ms). Unless ``base_spec`` sets a y amplitude, it is the x amplitude times (rows + 1) / rows: the
    rows span the x range (square pixels).
    """
    f = base_spec.frequency_hz
    F = 2.0 * (rows + 1) / f
    m = max(0, math.ceil(transient_s / F - 0.75))
    t0, t1 = (m + 0.75) * F, (m + 1.25) * F
    y_amp = base_spec.y_amplitude or base_spec.amplitude * (rows + 1) / rows
    spec = replace(base_spec, duration_s=t1 + 1.0 / f / 4, frame_s=F, y_amplitude=y_amp)
    return spec, (t0, t1)


@dataclass
class CaseRun:
    """One scan of :func:`run_cases`, cut to the trace lines of its image: the samples
    :func:`emulate` needs."""

    label: str
    spec: object  # the ScanSpec run
    t: np.ndarray
    actual_xy_m: np.ndarray  # (N, 2) d_x, d_y
    ideal_xy_m: np.ndarray  # (N, 2) desired d_x, y reference at the DC gain of the y path
    rows: int
    metrics: dict
    meta: dict = field(default_factory=dict)


def run_cases(
    cfg,
    base_spec,
    cases=DEFAULT_CASES,
    rows: int = 64,
    transient_s: float = 0.1,
    range_m: float | None = None,
    runner=None,
    method: str = "auto",
) -> list[CaseRun]:
    """Scan ``base_spec`` for each case (label, controller, feedforward), framed for ``rows`` trace
    lines on one upward y sweep after the start transient (:func:`image_spec`), and keep those
    lines.

    ``range_m``: the x range (peak to peak) of every case, the drive amplitude of each set from the
    DC gain of its path (PVPF's differs from the open loop's), so that all image the same area, at
    the same electrode voltage; None: ``base_spec.amplitude`` for all. ``runner(spec, label) ->
    (RunResult, metrics)`` runs a scan (e.g. through the ROS graph); default the offline
    simulation by chunks, which keeps the samples of the image's sweep alone (the samples and the
    figures of :func:`piezo_scanner.loop.simulator.simulate`, in memory that grows with the frame,
    not with the run). Ideal x: the run's desired d_x; ideal y: the y reference (the unshaped
    ramp) at the DC gain of the y path.
    """
    from piezo_scanner.scan.paths import path_models

    rows = int(rows)
    if rows < 1:
        refuse("rows", rows, "an integer >= 1")
    if range_m is not None and not (math.isfinite(range_m) and range_m > 0):
        refuse("range_m", range_m, "a scan range > 0 m")
    if runner is None:

        def runner(spec, label):
            return _window_run(cfg, spec, method, window_of[label])

    out = []
    window_of = {}  # label -> (t0, t1) of its image, s (what the default runner keeps)
    for label, controller, feedforward in cases:
        spec, (t0, t1) = case_spec(
            cfg, base_spec, controller, feedforward, rows, transient_s, range_m
        )
        window_of[label] = (t0, t1)
        res, metrics = runner(spec, label)
        dc_y = path_models(cfg, spec.controller, spec.shift_rad_s)[2]  # um per drive unit
        ideal = np.column_stack([res.desired_dx_m, dc_y * res.r[:, 1] * UM])
        win = np.flatnonzero((res.t >= t0) & (res.t <= t1))
        lines = scan_lines(ideal[win, 0]) if win.size > 1 else []
        if (
            len(lines) < rows
        ):  # a run cut short (the graph interrupted); image_spec's frame fits the rows
            refuse("rows", rows, f"at most {len(lines)} for the samples of the {label} run")
        k0 = (len(lines) - rows) // 2
        sl = slice(win[lines[k0][0]], win[lines[k0 + rows - 1][1] - 1] + 1)
        out.append(
            CaseRun(
                label,
                spec,
                res.t[sl],
                res.d[sl],
                ideal[sl],
                rows,
                metrics,
                {
                    "controller": controller,
                    "feedforward": feedforward,
                    "window_s": (float(res.t[sl.start]), float(res.t[sl.stop - 1])),
                    "method": getattr(res, "method", ""),
                    "saturated_samples": int(getattr(res, "saturated_samples", 0)),
                },
            )
        )
    return out


def case_spec(cfg, base_spec, controller, feedforward, rows, transient_s, range_m):
    """(spec, (t0, t1)) of a case of :func:`run_cases`: ``base_spec`` with the case's controller
    and feed-forward, its drive amplitude set for the x range ``range_m`` (m, peak to peak; None:
    the base amplitude) from the DC gain of its path, framed for ``rows`` lines
    (:func:`image_spec`)."""
    from piezo_scanner.scan.reference import ReferenceGenerator

    spec = replace(base_spec, controller=controller, feedforward=feedforward)
    if range_m is not None:
        dc = abs(ReferenceGenerator(cfg, spec).dc)  # um per drive unit
        amp = range_m / 2 / (dc * UM)
        spec = replace(
            spec,
            amplitude=amp,
            y_amplitude=spec.y_amplitude * amp / base_spec.amplitude
            if base_spec.y_amplitude and base_spec.amplitude
            else 0.0,
        )
    return image_spec(spec, rows, transient_s)


# the longest scan an image takes, s: 512 lines at 1 line/s (a frame of 2 x 513 periods of 1 s, its
# upward sweep ending at 1.25 frames: 1283 s), run by chunks
IMAGE_MAX_DURATION_S = 1300.0


def _window_run(cfg, spec, method: str, window_s: tuple[float, float]):
    """(RunResult, metrics) of the offline simulation of ``spec``, by chunks
    (:func:`piezo_scanner.loop.chunked.simulate_chunked`), the RunResult holding the samples of
    ``window_s`` (s, one sample more at either end) alone: t, r, d and the desired d_x (u, V and
    the raw waveform None). Its figures are those of
    :func:`piezo_scanner.loop.simulator.simulate`."""
    from piezo_scanner.loop.chunked import Window, simulate_chunked
    from piezo_scanner.loop.run_record import RunResult

    dt = 1.0 / cfg.rate_hz
    t0, t1 = window_s
    run = simulate_chunked(
        cfg,
        spec,
        method,
        lambda n: [Window(cfg.rate_hz, t0 - dt, t1 + dt)],
        max_duration_s=IMAGE_MAX_DURATION_S,
    )
    w = run.sinks[0].trimmed()
    res = RunResult(
        w.t,
        w.r,
        None,
        None,
        w.d,
        w.desired_dx_m,
        None,
        run.saturated_samples,
        run.rejected_inputs,
        run.method,
        run.meta,
    )
    return res, run.metrics


def streamed_case_images(
    cfg,
    base_spec,
    case: tuple,
    rows: int,
    cols: int,
    range_m,
    surfaces: list,
    oversample: int = 8,
    transient_s: float = 0.1,
    method: str = "auto",
) -> list:
    """The images of ``surfaces`` on the scan of ``case`` (label, controller, feedforward) framed
    as :func:`run_cases` frames it (:func:`case_spec`), simulated by chunks and each sample binned
    as it comes (:func:`piezo_scanner.app.image_stream.images`): what :func:`images_from_runs`
    gives on :func:`run_cases`'s runs, bit for bit, in memory that grows with neither the scan nor
    the frame."""
    from piezo_scanner.app.image_stream import images

    _, controller, feedforward = case
    spec, window = case_spec(cfg, base_spec, controller, feedforward, rows, transient_s, range_m)
    return images(
        cfg, spec, window, case, rows, cols, surfaces, oversample, method, IMAGE_MAX_DURATION_S
    )


def images_from_runs(
    runs: list[CaseRun], surface: Surface, cols: int | None = None, oversample: int = 8
) -> list[AfmImage]:
    """The image of ``surface`` on each run of :func:`run_cases` (rows x cols; cols default: rows).
    The scans are the expensive part: image several samples on the same runs."""
    out = []
    for run in runs:
        img = emulate(
            run.t,
            run.actual_xy_m,
            run.ideal_xy_m,
            surface,
            (run.rows, cols or run.rows),
            oversample=oversample,
            label=run.label,
        )
        img.meta.update({**run.meta, "spec": run.spec, "metrics": run.metrics})
        out.append(img)
    return out


def images_for_cases(
    cfg,
    surface: Surface,
    base_spec,
    cases=DEFAULT_CASES,
    pixels=(64, 64),
    transient_s: float = 0.1,
    method: str = "auto",
    oversample: int = 8,
    range_m: float | None = None,
    runner=None,
) -> list[AfmImage]:
    """Simulate ``base_spec`` for each case (label, controller, feedforward) and image ``surface``:
    the ``pixels[0]`` trace lines of one upward y sweep after the start transient
    (:func:`run_cases`, :func:`images_from_runs`). Each image's ``meta`` has the case, the spec and
    the scan's metrics.
    """
    try:
        rows, cols = (int(p) for p in pixels)
    except (TypeError, ValueError):
        refuse("pixels", pixels, "(rows, cols), integers >= 1")
    runs = run_cases(cfg, base_spec, cases, rows, transient_s, range_m, runner, method)
    return images_from_runs(runs, surface, cols, oversample)


def columns_for(rows: int, rate_hz: float, frequency_hz: float) -> int:
    """Pixels per line: as many as rows (square pixels), but at least 2 samples per pixel."""
    return max(1, min(int(rows), int(round(rate_hz / frequency_hz / 2)) // 2))


def case_summary(
    images: list[AfmImage],
    step_images: list[AfmImage] | None = None,
    corrugation: float | None = None,
) -> dict:
    """{label: numbers} of the images: drive amplitude, RMS errors (nm), and with the images of
    :data:`DIAGONAL_STEP` on the same runs, the edge ripple (nm) and its spectral peak (cycles per
    um)."""
    out = {}
    for k, im in enumerate(images):
        d = {
            "drive": float(im.meta["spec"].amplitude) if "spec" in im.meta else None,
            "rms_error_nm": im.rms_error_m * 1e9,
            "scanner_error_nm": im.rms_scanner_error_m * 1e9,
            "edge_ripple_nm": None,
            "ripple_peak_per_um": None,
            "corrugation_per_um": None,
            "tracking_rms_pct": im.meta.get("metrics", {})
            .get("tracking", {})
            .get("rms_central80_pct"),
        }
        if step_images is not None and corrugation:
            try:
                r = ripple(step_images[k], DIAGONAL_STEP, corrugation)
                d.update(
                    edge_ripple_nm=r.rms_m * 1e9,
                    ripple_peak_per_um=r.peak_cycles_per_m * 1e-6,
                    corrugation_per_um=r.expected_cycles_per_m * 1e-6,
                )
            except PiezoScannerError:
                pass  # too few rows across the edge
        out[im.label] = d
    return out


def scan_range_m(cfg, amplitude: float, shift_rad_s: float) -> float:
    """The scan range (full width, m) of ``amplitude`` (V, uC under charge drive) in open loop."""
    from piezo_scanner.scan.paths import path_models

    return 2 * amplitude * abs(path_models(cfg, "off", shift_rad_s)[2]) * UM


def image_cases(
    cfg,
    path: str,
    sample: str = "calibration",
    lines: int = 64,
    amplitude: float = 30.0,
    frequency_hz: float = 40.0,
    runner=None,
) -> tuple[dict, list[AfmImage], float]:
    """``sample`` (calibration: :func:`calibration_sample`; step: :data:`DIAGONAL_STEP`) scanned
    over the range of ``amplitude`` in open loop, in each case of :data:`DEFAULT_CASES`, every case
    driven to scan that same area; the PNG at ``path``. Returns the numbers of :func:`case_summary`
    (the edge ripple from the diagonal step imaged on the same scans), the images and the range, m.
    ``runner``: as in :func:`run_cases`; None: each case simulated by chunks and its samples
    binned as they come (:func:`piezo_scanner.app.image_stream.streamed_images`: the same images,
    in memory that grows with neither the scan nor the frame)."""
    from piezo_scanner.scan.spec import ScanSpec

    base = ScanSpec(amplitude=amplitude, frequency_hz=frequency_hz)
    range_m = scan_range_m(cfg, amplitude, base.shift_rad_s)
    cols = columns_for(lines, cfg.rate_hz, frequency_hz)
    steps, images = [], []
    surfaces = [DIAGONAL_STEP] if sample == "step" else [DIAGONAL_STEP, calibration_sample(range_m)]
    for case in DEFAULT_CASES:  # one case at a time
        if runner is None:  # simulated by chunks, each sample binned as it comes
            got = streamed_case_images(cfg, base, case, lines, cols, range_m, surfaces)
        else:  # the runner's samples of the image's lines, imaged, then let go
            runs = run_cases(cfg, base, (case,), rows=lines, range_m=range_m, runner=runner)
            got = [images_from_runs(runs, s, cols)[0] for s in surfaces]
            del runs
        steps.append(got[0])
        images.append(got[-1])
    plot_images(
        images,
        path,
        f"{sample} sample, {range_m * 1e6:.2f} um at {frequency_hz:g} Hz ({cfg.drive} drive)",
    )
    return case_summary(images, steps, corrugation_hz(cfg, frequency_hz)), images, range_m


def report_images(
    cfg,
    path: str,
    lines: int = 64,
    amplitude_V: float = 30.0,
    frequency_hz: float = 40.0,
    runner=None,
) -> dict:
    """The images of the report: :func:`image_cases` of the calibration sample; its numbers."""
    return image_cases(cfg, path, "calibration", lines, amplitude_V, frequency_hz, runner)[0]


# --------------------------------------------------------------------------------------------- plot


def plot_images(images: list[AfmImage], path: str, title: str = "") -> str:
    """One PNG: per case, the image and its error map side by side (a shared height scale for the
    images, one symmetric scale for the errors; axes in um; the RMS error in nm in the titles)."""
    from piezo_scanner.app.plots import plt, save_figure

    if not images:
        refuse("images", images, "at least one AfmImage")
    h = np.concatenate([np.ravel(a) for im in images for a in (im.height_m, im.truth_m)])
    h = h[np.isfinite(h)]
    vmin, vmax = (float(h.min()) * 1e9, float(h.max()) * 1e9) if h.size else (0.0, 1.0)
    if vmax <= vmin:
        vmax = vmin + 1.0
    e = np.concatenate([np.ravel(im.error_m) for im in images])
    e = e[np.isfinite(e)]
    emax = float(np.abs(e).max()) * 1e9 if e.size and np.abs(e).max() > 0 else 1.0
    fig, axes = plt.subplots(len(images), 2, figsize=(9.5, 4.0 * len(images)), squeeze=False)
    for (a1, a2), im in zip(axes, images):
        dy, dx = im.pixel_m
        dy = dy if math.isfinite(dy) else dx
        ext = [v * 1e6 for v in (*im.x_edges_m, im.y_m[0] - dy / 2, im.y_m[-1] + dy / 2)]
        p1 = a1.imshow(
            im.height_m * 1e9,
            origin="lower",
            extent=ext,
            vmin=vmin,
            vmax=vmax,
            cmap="afmhot",
            interpolation="nearest",
            aspect="equal",
        )
        a1.set_title(f"{im.label or 'image'}: height", fontsize=9)
        fig.colorbar(p1, ax=a1, label="height (nm)", shrink=0.85)
        p2 = a2.imshow(
            im.error_m * 1e9,
            origin="lower",
            extent=ext,
            vmin=-emax,
            vmax=emax,
            cmap="RdBu_r",
            interpolation="nearest",
            aspect="equal",
        )
        a2.set_title(f"{im.label or 'image'}: error, RMS {im.rms_error_m * 1e9:.2f} nm", fontsize=9)
        fig.colorbar(p2, ax=a2, label="error (nm)", shrink=0.85)
        for a in (a1, a2):
            a.set_xlabel("x (um)")
            a.set_ylabel("y (um)")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------- CLI
