"""The pixels of an emulated AFM image: :class:`AfmImage`, the grid samples are binned into
(:class:`Grid`) and a sample's mean height over its interval (:func:`interval_z`), shared by
:func:`piezo_scanner.app.afm_image.emulate` (a record's samples at once) and
:mod:`piezo_scanner.app.image_stream` (the samples as a simulation hands them on).

Pure numpy: no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.app.surfaces import Surface
from piezo_scanner.core.errors import refuse


@dataclass
class AfmImage:
    """An emulated image. Pixel (i, j) is at (``x_m[j]``, ``y_m[i]``); NaN where no sample fell.

    ``height_m``: what the instrument records; ``truth_m``: the surface at the pixel centres;
    ``error_m`` = height - truth; ``ideal_m``: what a perfect scanner would record (the same samples
    taken at the ideal positions), so that ``height_m - ideal_m`` is the scanner's part of the error
    alone.
    """

    height_m: np.ndarray
    truth_m: np.ndarray
    ideal_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    counts: np.ndarray
    line_speed_m_s: float  # ideal x speed along a trace line
    label: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def pixel_m(self) -> tuple[float, float]:
        """(pixel height in y, pixel width in x), m."""
        dy = float(self.y_m[1] - self.y_m[0]) if self.y_m.size > 1 else float("nan")
        dx = float(self.x_m[1] - self.x_m[0]) if self.x_m.size > 1 else float("nan")
        return dy, dx

    @property
    def error_m(self) -> np.ndarray:
        return self.height_m - self.truth_m

    @property
    def x_edges_m(self) -> tuple[float, float]:
        """The outer edges of the grid in x (left of the first column, right of the last), m."""
        dx = self.pixel_m[1]
        return float(self.x_m[0] - dx / 2), float(self.x_m[-1] + dx / 2)

    @property
    def rms_error_m(self) -> float:
        """RMS of ``error_m``: the scanner's error and the pixels' own (an edge pixel is neither
        level)."""
        return _rms(self.error_m)

    @property
    def rms_scanner_error_m(self) -> float:
        """RMS of ``height_m - ideal_m``: the scanner's part of the error alone."""
        return _rms(self.height_m - self.ideal_m)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


class Grid:
    """The pixel grid of an image (:func:`emulate`): ``cols`` columns over the lines' ideal x
    [x_min, x_max], ``rows`` rows one line pitch apart, centred on the first and last trace
    line's mean ideal y (``mean_y``, the first ``n_trace`` of them trace lines); ``y_ptp()``: the
    ideal y's range over the lines' samples (one row's height, with the x pixel's, for a single
    row)."""

    def __init__(self, x_min, x_max, mean_y, n_trace: int, rows: int, cols: int, y_ptp):
        if not x_max > x_min:
            refuse("ideal_xy_m", "an ideal x that does not move", "a scan with a range > 0 in x")
        self.rows, self.cols = rows, cols
        self.x0 = x_min
        self.dx = (x_max - x_min) / cols
        lo, hi = float(mean_y[:n_trace].min()), float(mean_y[:n_trace].max())
        if rows > 1:
            self.dy = (hi - lo) / (rows - 1)
            if not self.dy > 0:
                refuse("pixels", (rows, cols), "1 row for lines that all lie at one y")
        else:
            self.dy = max(hi - lo, y_ptp(), self.dx)
        self.y0 = lo - self.dy / 2

    def rows_of(self, mean_y: np.ndarray) -> np.ndarray:
        """The row of each line."""
        return np.floor((mean_y - self.y0) / self.dy + 1e-9).astype(int)

    def pixels_of(self, xi: np.ndarray, row: np.ndarray):
        """(flat pixel index of each sample kept, which samples are kept) of samples at ideal x
        ``xi`` on rows ``row``."""
        cols, x0, dx = self.cols, self.x0, self.dx
        col = np.floor((xi - x0) / dx).astype(int)
        # the last edge is inside
        col[(xi >= x0 + cols * dx) & (xi <= x0 + cols * dx * (1 + 1e-9))] = cols - 1
        keep = (col >= 0) & (col < cols) & (row >= 0) & (row < self.rows)
        return (row * cols + col)[keep], keep

    def image(self, surface, z_act_sum, z_ide_sum, cnt, speeds, label, meta) -> "AfmImage":
        """The image of the sums of the samples' heights per pixel (along the path, and at the
        ideal positions) and their counts."""
        rows, cols = self.rows, self.cols
        with np.errstate(invalid="ignore", divide="ignore"):
            height = (z_act_sum / cnt).reshape(rows, cols)
            ideal = (z_ide_sum / cnt).reshape(rows, cols)
        xc = self.x0 + (np.arange(cols) + 0.5) * self.dx
        yc = self.y0 + (np.arange(rows) + 0.5) * self.dy
        truth = surface(xc[None, :], yc[:, None])
        return AfmImage(
            height,
            truth,
            ideal,
            xc,
            yc,
            cnt.reshape(rows, cols),
            float(np.median(speeds)) if speeds else float("nan"),
            label,
            meta,
        )


def interval_z(surface: Surface, here, prev, nxt, m: int) -> np.ndarray:
    """The mean height over the sample intervals of the path points ``here`` (k, 2) between their
    neighbours ``prev`` and ``nxt``: ``m`` points, each half interval on the straight line to the
    neighbour."""
    if m == 1:
        return surface(here[:, 0], here[:, 1])
    zs = np.zeros(len(here))
    for u in (np.arange(m) + 0.5) / m - 0.5:
        p = here + u * (nxt - here) if u > 0 else here + u * (here - prev)
        zs += surface(p[:, 0], p[:, 1])
    return zs / m
