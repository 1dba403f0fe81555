"""The scan metrics on signals whose answer is known: where a scan line starts and ends, what the
central 80 % keeps, and that the start phase of the record does not matter."""

import math

import numpy as np
import pytest

from piezo_scanner.scan.metrics import (
    central_mask,
    scan_lines,
    scan_metrics,
    tracking,
    turnarounds,
)
from piezo_scanner.scan.raster import triangle

RATE, F = 20000.0, 40.0
P = int(RATE / F)  # 500 samples a period, 250 a line


def _desired(n, phase_samples=0, amplitude=1e-6, wave=triangle):
    t = (np.arange(n) + phase_samples) / RATE
    return wave(t, amplitude, F)


def _pos_from_phase(n, phase_samples):
    """Position along its line (0 at a turnaround, 1 at the next) of every sample, from the
    triangle's own formula, not from the code under test: the triangle turns at t = (2 j + 1) / (4
    F)."""
    t = (np.arange(n) + phase_samples) / RATE
    q = (t * F * 2.0 - 0.5) % 1.0  # 0 at a turnaround, growing to 1 at the next
    return q


def test_turnarounds_are_the_extrema_of_the_triangle():
    d = _desired(2000)
    assert turnarounds(d).tolist() == [125, 375, 625, 875, 1125, 1375, 1625, 1875]
    # a plateau (the peak between two samples) turns at its middle; a quarter period of 62.5 samples
    d2 = np.array([0, 1, 2, 3, 3, 2, 1, 0, -1, -1, -1, 0, 1], float)
    assert turnarounds(d2).tolist() == [3, 9]


@pytest.mark.parametrize("phase", [0, 125, 40, 333])
def test_error_only_at_the_turnarounds_gives_zero_rms(phase):
    n = 10 * P
    d = _desired(n, phase)
    pos = _pos_from_phase(n, phase)
    corner = (pos < 0.09) | (pos > 0.91)
    e = np.where(corner, 5e-8, 0.0)
    m = tracking(d + e, d)
    assert m["rms_central80_pct"] == 0.0
    assert m["peak_pct"] == pytest.approx(100 * 5e-8 / 2e-6)
    assert m["lines"] >= 18


@pytest.mark.parametrize("phase", [0, 125, 40, 333])
def test_error_only_mid_line_gives_the_full_value(phase):
    n = 10 * P
    d = _desired(n, phase)
    pos = _pos_from_phase(n, phase)
    mid = (pos > 0.11) & (pos < 0.89)
    e = np.where(mid, 3e-9, 0.0)
    m = tracking(d + e, d)
    # every kept sample but the two 0.1 / 0.9 boundary samples of a line carries the error
    keep = central_mask(n, scan_lines(d))
    frac = np.mean(mid[keep])
    assert frac > 0.97
    assert m["rms_central80_pct"] == pytest.approx(100 * 3e-9 / 2e-6 * math.sqrt(frac), rel=1e-12)


def test_start_phase_and_a_record_that_begins_mid_line_do_not_change_the_result():
    """The same periodic error read from records that start at any phase gives the same RMS."""
    rng = np.random.default_rng(1)
    shape = rng.standard_normal(P) * 1e-9  # an error that repeats every period
    out = []
    for phase in (0, P // 4, 77, P // 2 + 3):
        n = 8 * P
        d = _desired(n, phase)
        e = shape[(np.arange(n) + phase) % P]
        out.append(tracking(d + e, d)["rms_central80_pct"])
    assert np.ptp(out) < 1e-9 * max(out)


def test_a_sine_has_lines_too():
    n = 6 * P
    d = _desired(n, 0, wave=lambda t, a, f: a * np.sin(2 * np.pi * f * t))
    assert turnarounds(d).tolist() == [
        125,
        375,
        625,
        875,
        1125,
        1375,
        1625,
        1875,
        2125,
        2375,
        2625,
        2875,
    ]
    assert tracking(d, d)["rms_central80_pct"] == 0.0


def test_settle_leaves_out_the_lines_that_begin_before_it():
    n = 10 * P
    d = _desired(n)
    e = np.zeros(n)
    e[: 2 * P] = 1e-7  # a start transient in the first two periods only
    m = scan_metrics(d + e, d, d, RATE, F, 2 * P / RATE, 0)
    assert m["tracking"]["rms_central80_pct"] == 0.0 and m["tracking"]["peak_pct"] == 0.0
    m0 = scan_metrics(d + e, d, d, RATE, F, 0.0, 0)
    assert m0["tracking"]["rms_central80_pct"] > 0.0


def test_hysteresis_width_is_zero_without_a_gap_and_sees_a_loop():
    n = 4 * P
    u = _desired(n, wave=lambda t, a, f: a * np.sin(2 * np.pi * f * t), amplitude=30.0)
    lin = u * 1e-7
    m = scan_metrics(lin, lin, u, RATE, F, 0.0, 0, "sine", d_x_linear=lin)
    assert m["hysteresis_width_pct"] == 0.0
    # a loop of known width: d = lin + w * sign(du) / 2 (branches apart by w everywhere)
    w = 0.05 * np.ptp(lin)
    looped = lin + 0.5 * w * np.sign(np.gradient(u))
    m2 = scan_metrics(looped, lin, u, RATE, F, 0.0, 0, "sine", d_x_linear=lin)
    assert m2["hysteresis_width_pct"] == pytest.approx(100 * w / np.ptp(looped), rel=1e-6)
    assert scan_metrics(lin, lin, u, RATE, F, 0.0, 0, "sine")["hysteresis_width_pct"] is None
