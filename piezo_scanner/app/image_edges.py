"""The edge metrics of an emulated AFM image (:mod:`piezo_scanner.app.afm_image`): the apparent
edge of a :class:`~piezo_scanner.app.surfaces.Step` per row (:func:`edge_shift_m`), its ripple at
the resonance's corrugation (:func:`ripple`, :func:`corrugation_hz`). Pure numpy: no ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.app.surfaces import Step
from piezo_scanner.core.errors import refuse


def edge_shift_m(img, step: Step, field_name: str = "height_m") -> np.ndarray:
    """The apparent x of the edge of ``step`` in each row of the image ``img`` (an ``AfmImage``),
    minus the true edge x at the row's y (m; NaN where the edge is not inside the row).

    Robust to a tip that crosses the edge several times: the high part of the row is measured by its
    area, sum over the row of (height - rest) / h times the length of line the pixel stands for,
    where ``rest`` = truth - step is the rest of the surface at the pixel centres; the edge is that
    far from the high end of the row. Each sample stands for the same length of line, so a pixel's
    length is its share of the row's samples (pixels of 3 and of 4 samples differ by a third); a row
    with empty pixels falls back to the pixel width, the empty ones filled from their neighbours.
    """
    if not isinstance(step, Step) or step.height_m == 0:
        refuse("step", step, "a Step of height != 0")
    x_e = step.edge_x_m(img.y_m)
    X, Y = np.meshgrid(img.x_m, img.y_m)
    rest = img.truth_m - step(X, Y)
    f = (getattr(img, field_name) - rest) / step.height_m
    dx = img.pixel_m[1]
    left, right = img.x_edges_m
    high_right = math.sin(step.angle_rad) > 0
    out = np.full(img.y_m.size, np.nan)
    j = np.arange(img.x_m.size)
    for i in range(img.y_m.size):
        ok = np.isfinite(f[i])
        if ok.sum() < 2 or not (left < x_e[i] < right):
            continue
        if ok.all():
            w = img.counts[i] * ((right - left) / img.counts[i].sum())
            area = float(np.dot(f[i], w))
        else:
            area = float(
                np.interp(j, j[ok], f[i, ok]).sum() * dx
            )  # fill empty pixels from their neighbours
        out[i] = (right - area if high_right else left + area) - x_e[i]
    return out


@dataclass
class Ripple:
    """The row-to-row ripple of an edge's apparent shift (see :func:`ripple`)."""

    rms_m: float  # detrended RMS of the edge shift
    peak_cycles_per_m: float  # spatial frequency of its spectral peak, along x
    expected_cycles_per_m: float  # corrugation_hz / line speed
    resolution_cycles_per_m: float  # one bin: 1 / (x span of the edge over the rows used)
    nyquist_cycles_per_m: float  # half the rows' sampling of the edge x
    rows_used: int
    edge_x_m: np.ndarray  # true edge x of the rows used
    shift_m: np.ndarray  # detrended shift of the rows used


def ripple(
    img,
    step: Step,
    corrugation_hz: float,
    central: float = 0.8,
    detrend_degree: int = 2,
    field_name: str = "height_m",
) -> Ripple:
    """The ripple of :func:`edge_shift_m` over the rows whose edge lies in the ``central`` part of
    the x range (the line's turnarounds left out, as in the metrics' central 80 %): the RMS after
    removing a polynomial of ``detrend_degree`` in the edge x (image skew and bow: the lag at the
    scan frequency, cross-coupling, the tilt of the lines), and the spectral peak against edge x
    (Hann window, zero-padded 16 x).

    A trace line maps time to x at the line speed v, so the corrugation of the tip at
    ``corrugation_hz`` shows at ``corrugation_hz / v`` cycles per m: the expected frequency.
    """
    if not (0 < central <= 1):
        refuse("central", central, "(0, 1]")
    if not (math.isfinite(corrugation_hz) and corrugation_hz > 0):
        refuse("corrugation_hz", corrugation_hz, "a frequency > 0 Hz")
    shift = edge_shift_m(img, step, field_name)
    x_e = step.edge_x_m(img.y_m)
    left, right = img.x_edges_m
    mid, half = (left + right) / 2, central * (right - left) / 2
    use = np.isfinite(shift) & (np.abs(x_e - mid) <= half)
    n = int(use.sum())
    if n < 2 * (detrend_degree + 2):
        refuse(
            "step",
            step,
            f"an edge that crosses at least {2 * (detrend_degree + 2)} rows inside the central "
            f"{central:g} of the x range (it crosses {n})",
        )
    xe, s = x_e[use], shift[use]
    s = s - np.polyval(np.polyfit(xe, s, detrend_degree), xe)
    rms = float(np.sqrt(np.mean(s**2)))
    order = np.argsort(xe)
    xe, s = xe[order], s[order]
    step_x = float(np.median(np.abs(np.diff(xe))))
    span = n * step_x
    nfft = 16 * int(2 ** math.ceil(math.log2(n)))
    S = np.abs(np.fft.rfft(s * np.hanning(n), nfft))
    k = np.fft.rfftfreq(nfft, step_x)
    search = k >= 1.0 / span  # above the detrended band
    peak = float(k[search][np.argmax(S[search])]) if search.any() else float("nan")
    return Ripple(
        rms, peak, float(corrugation_hz / img.line_speed_m_s), 1.0 / span, 0.5 / step_x, n, xe, s
    )


def corrugation_hz(cfg, frequency_hz: float) -> float:
    """The odd harmonic of the triangle nearest the tube's resonance (21 x 40 Hz = 840 Hz by 849
    Hz, Fig. 6)."""
    f_r = cfg.axis.omega * cfg.perturb / (2 * math.pi)
    k = max(1, 2 * int(round((f_r / frequency_hz - 1) / 2)) + 1)
    return k * frequency_hz
