"""The emulated AFM image: the open-loop corrugation ripples a diagonal edge at its spatial
frequency, PVPF with feed-forward does not; a perfect scanner reproduces the surface; bad input
names its parameter."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_scanner.app import afm_image as A
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.scan.paths import path_models
from piezo_scanner.scan.raster import triangle
from piezo_scanner.scan.spec import ScanSpec

F0 = 40.0
# 2 * 48 samples of the edge across the line: Nyquist 24 cycles per line, the ripple has ~10.5.
ROWS = 48
STEP = A.Step(height_m=20e-9, point_m=(0.0, 0.0), angle_rad=math.pi / 4)


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("config/voltage.yaml")


@pytest.fixture(scope="module")
def step_images(voltage):
    range_m = 2 * 30.0 * path_models(voltage, "off", 2000.0)[2] * 1e-6  # 30 V in open loop: 3.8 um
    imgs = A.images_for_cases(
        voltage,
        A.Flat(0.0) + STEP,
        ScanSpec(amplitude=30.0, frequency_hz=F0),
        pixels=(ROWS, ROWS),
        range_m=range_m,
    )
    return {im.label: im for im in imgs}, range_m


def test_images_cover_the_same_square_area_with_one_line_per_row(voltage, step_images):
    imgs, range_m = step_images
    for im in imgs.values():
        dy, dx = im.pixel_m
        assert im.height_m.shape == (ROWS, ROWS)
        assert np.all(im.counts > 0) and np.all(np.isfinite(im.height_m))
        assert dx * ROWS == pytest.approx(range_m, rel=1e-6)  # the same area in every case
        assert dy == pytest.approx(dx, rel=0.03)  # square pixels: the y sweep covers the rows
        # one trace line per row, each of rate / (2 f) + 1 samples (both turning samples)
        assert np.all(im.counts.sum(axis=1) == voltage.rate_hz / (2 * F0) + 1)
        # the line speed: the range in half a period
        assert im.line_speed_m_s == pytest.approx(2 * F0 * range_m, rel=1e-9)
        assert im.meta["window_s"][0] >= 0.1  # after the start transient (tau = 33 ms in open loop)
        assert im.meta["saturated_samples"] == 0


def test_open_loop_corrugation_shows_as_an_edge_ripple_that_pvpf_with_feedforward_removes(
    voltage, step_images
):
    """Fig. 6 seen in a picture. The open-loop tip ripples at the 21st harmonic (840 Hz); a trace
    line maps it to 840 Hz / v along x, and every row crosses the diagonal edge at another x, so the
    edge shift per row samples that ripple. Its RMS is the 21st harmonic of the tracking error: a_21
    X |G(j w_21)| / G(0) / sqrt(2)."""
    imgs, range_m = step_images
    f_c = A.corrugation_hz(voltage, F0)
    assert f_c == 21 * F0
    ol, pv, ff = (
        A.ripple(imgs[k], STEP, f_c) for k in ("open loop", "PVPF", "PVPF + feed-forward")
    )
    # 10.5 cycles per line
    assert ol.expected_cycles_per_m == pytest.approx(f_c / (2 * F0 * range_m))
    assert ol.expected_cycles_per_m < ol.nyquist_cycles_per_m  # the rows resolve it
    # the spectral peak of the open-loop edge shift is the corrugation, within one resolution bin
    assert abs(ol.peak_cycles_per_m - ol.expected_cycles_per_m) <= ol.resolution_cycles_per_m
    # Its amplitude. The tip's corrugation: the 21st harmonic of the triangle, 8 X / (pi^2 21^2), at
    # the gain h21 of the simulator (+31 dB): 124 nm. It moves the tip back and forth faster than
    # the line moves (2 pi 840 Hz x 124 nm = 650 um/s against 305 um/s), so the tip crosses the edge
    # three times and the measured edge (by its area) moves less than the tip: the model x + a sin(2
    # pi k x) gives the ripple.
    h21 = imgs["open loop"].meta["metrics"]["harmonics_db"]["h21"]
    a = 8 * (range_m / 2) / (math.pi**2 * 21**2) * 10 ** (h21 / 20)
    assert 2 * math.pi * f_c * a > imgs["open loop"].line_speed_m_s
    want = _area_edge_ripple(a, ol.expected_cycles_per_m, range_m)
    assert want < 0.7 * a / math.sqrt(2)  # smeared: well below the tip's RMS
    assert 0.7 * want < ol.rms_m < 1.3 * want
    # PVPF damps the resonance (h21 cut by > 15 dB), the feed-forward takes the rest away
    assert ol.rms_m > 10 * ff.rms_m
    assert ff.rms_m < pv.rms_m < ol.rms_m / 3
    # The bound for PVPF + feed-forward. Its tip follows the triangle to < 0.01 % of the range (0.3
    # nm), so what is left is the resolution of locating a sharp edge: a sample averages the surface
    # over its 15 nm interval at 8 points, so the edge sits on a 15 nm / 8 grid, a ripple of (15 /
    # 8) / sqrt(12) = 0.55 nm. Three times that is 1.6 nm, 2 % of the 79 nm pixel: an edge straight
    # to the eye.
    spacing = imgs["PVPF + feed-forward"].line_speed_m_s / voltage.rate_hz
    floor = spacing / 8 / math.sqrt(12)
    assert ff.rms_m < 3 * floor < 0.05 * imgs["PVPF + feed-forward"].pixel_m[1]
    # and a perfect scanner (the same samples at the ideal positions) is at that floor too
    assert A.ripple(imgs["open loop"], STEP, f_c, field_name="ideal_m").rms_m < 2 * floor


def _area_edge_ripple(a, k, L, central=0.8):
    """The detrended RMS of the edge of a step found by its area, on lines [0, L] along which the
    tip is at x + a sin(2 pi k x): a line of the corrugated open-loop scan, reduced to its 21st
    harmonic."""
    x = np.linspace(0, L, 20001)
    tip = x + a * np.sin(2 * math.pi * k * x)
    edge = np.linspace((1 - central) / 2 * L, (1 + central) / 2 * L, 801)
    shift = np.array([L - np.mean(tip > e) * L - e for e in edge])
    shift -= np.polyval(np.polyfit(edge, shift, 2), edge)
    return float(np.sqrt(np.mean(shift**2)))


def _perfect_scan(rows=32, amplitude_m=2e-6, f=F0, rate=20000.0):
    """x: a triangle of +-amplitude_m; y: a ramp rising one line pitch per period; rows whole
    trace lines."""
    T = 1 / f
    # trace lines k T +- T/4, k = 1 .. rows
    t = np.arange(int(round((rows + 0.5) * T * rate)) + 1) / rate
    pitch = 2 * amplitude_m / rows
    xy = np.column_stack([triangle(t, amplitude_m, f), -amplitude_m + pitch * (t / T - 0.5)])
    return t, xy, rate


def _away_from_edges(img, half_x, half_y, vertical, horizontal, step):
    """Pixels whose sampled footprint (centre +- half_x, +- half_y) touches no edge of the
    surface."""
    X, Y = np.meshgrid(img.x_m, img.y_m)
    far = np.ones(X.shape, bool)
    for e in vertical:
        far &= np.abs(X - e) > half_x
    for e in horizontal:
        far &= np.abs(Y - e) > half_y
    s = (X - step.point_m[0]) * math.sin(step.angle_rad) - (Y - step.point_m[1]) * math.cos(
        step.angle_rad
    )
    far &= np.abs(s) > half_x * abs(math.sin(step.angle_rad)) + half_y * abs(
        math.cos(step.angle_rad)
    )
    return far


@pytest.mark.parametrize("trace_only", [True, False])
def test_a_perfect_scanner_reproduces_the_surface(trace_only):
    t, xy, rate = _perfect_scan()
    period = 1.1e-6
    grating = A.Grating(
        period_m=period, height_m=15e-9, duty=0.5, two_d=True, origin_m=(-2e-6, -2e-6)
    )
    step = A.Step(height_m=10e-9, point_m=(0.2e-6, -0.1e-6), angle_rad=math.radians(60))
    surface = A.Flat(1e-9) + grating + step
    img = A.emulate(t, xy, xy, surface, pixels=(32, 40), trace_only=trace_only)
    assert np.all(img.counts > 0)
    assert np.array_equal(img.height_m, img.ideal_m)  # actual == ideal: the scanner adds nothing
    dy, dx = img.pixel_m
    assert dy == pytest.approx(4e-6 / 32) and dx == pytest.approx(4e-6 / 40, rel=1e-6)
    # a sample covers its pixel, half a sample interval more in x, and the line's rise in y: a
    # quarter of the pitch each side of the row's centre for a trace line; the retrace that follows
    # it, half a pitch higher, reaches three quarters of the pitch above
    spacing = 4 * 2e-6 * F0 / rate
    half_x, half_y = dx / 2 + spacing, (dy / 4 if trace_only else 3 * dy / 4) * 1.01
    ks = np.arange(-5, 6)
    edges = np.concatenate([-2e-6 + ks * period, -2e-6 + (ks + 0.5) * period])
    far = _away_from_edges(img, half_x, half_y, edges, edges, step)
    assert far.mean() > 0.3
    assert np.max(np.abs(img.error_m[far])) < 1e-6 * 25e-9  # exact but for the rounding of the mean
    assert np.max(np.abs(img.error_m)) <= 25e-9 + 1e-15  # an edge pixel lies between the levels
    # the apparent edge of the step sits where the (slightly tilted) lines cross it; on a flat
    # sample (the measure counts the grating's edge pixels in, whose means are not the level at
    # their centres)
    img = A.emulate(t, xy, xy, A.Flat(1e-9) + step, pixels=(32, 40), trace_only=trace_only)
    shift = A.edge_shift_m(img, step)
    ok = np.isfinite(shift)
    assert ok.sum() > 16
    assert np.max(np.abs(shift[ok])) <= half_y / math.tan(step.angle_rad) + spacing


def test_a_perfect_scanner_blurs_a_smooth_surface_by_no_more_than_its_slope_times_the_footprint():
    t, xy, rate = _perfect_scan()
    h, sigma = 30e-9, 0.3e-6
    dots = A.Particles(centres_m=((-0.5e-6, 0.4e-6), (0.9e-6, -0.7e-6)), radius_m=sigma, height_m=h)
    img = A.emulate(t, xy, xy, dots, pixels=(32, 32))
    dy, dx = img.pixel_m
    reach = math.hypot(
        dx / 2 + 4 * 2e-6 * F0 / rate, dy / 4
    )  # the farthest sample from its pixel's centre
    slope = h / sigma * math.exp(-0.5)  # the steepest slope of a Gaussian bump
    assert np.max(np.abs(img.error_m)) <= slope * reach
    assert np.nanmax(img.height_m) == pytest.approx(h, rel=0.05)


def test_surfaces_add_and_keep_their_shapes():
    x = np.linspace(-1e-6, 1e-6, 201)
    X, Y = np.meshgrid(x, x)
    s = A.Flat(2e-9) + A.Step(5e-9)
    assert np.allclose(s(X, Y), 2e-9 + np.where(X > Y, 5e-9, 0.0))
    assert np.allclose(sum([A.Flat(1e-9), A.Flat(2e-9)])(X, Y), 3e-9)
    g = A.Grating(period_m=0.5e-6, height_m=10e-9, duty=0.25, two_d=True, angle_rad=0.3)
    px, py = np.random.default_rng(0).uniform(-1e-6, 1e-6, (2, 40000))
    assert g(px, py).mean() == pytest.approx(0.25**2 * 10e-9, rel=0.05)  # the pillars cover duty^2
    cap = A.Particles(centres_m=((0.0, 0.0),), radius_m=0.2e-6, height_m=8e-9, shape="cap")
    z = cap(X, Y)
    assert z.max() == pytest.approx(8e-9) and np.all(z[np.hypot(X, Y) >= 0.2e-6] == 0)
    sample = A.calibration_sample(4e-6)
    zc = sample(X * 2, Y * 2)
    assert 0 < zc.mean() and zc.max() <= 20e-9 + 30e-9 + 1e-15


def _parser():
    from piezo_scanner.app.cli import build_parser

    return build_parser()


@pytest.mark.parametrize(
    "argv, name, accepted",
    [
        (["--lines", "3"], "--lines", "[8, 512]"),
        (["--lines", "600"], "--lines", "[8, 512]"),
        (["--amplitude", "0"], "--amplitude", "(0, 2000]"),
        (["--frequency", "33"], "--frequency", "divides the loop rate"),
        (["--frequency", "0.5", "--lines", "512"], "--lines", "at most 1300 s"),
        (["--frequency", "0.5", "--lines", "512"], "--lines", "[8, 258] at --frequency 0.5 Hz"),
    ],
)
def test_bad_options_name_the_parameter_and_the_accepted_range(argv, name, accepted):
    args = _parser().parse_args(["image", *argv])
    with pytest.raises(PiezoScannerError) as e:
        args.func(args)
    assert f"parameter '{name}'" in str(e.value) and accepted in str(e.value)


def test_bad_arguments_of_the_api_name_the_parameter():
    t, xy, _ = _perfect_scan(rows=8)
    for kw, name in ((dict(pixels=(0, 4)), "pixels"), (dict(oversample=0), "oversample")):
        with pytest.raises(PiezoScannerError, match=f"parameter '{name}'"):
            A.emulate(t, xy, xy, A.Flat(), **kw)
    with pytest.raises(PiezoScannerError, match="parameter 'actual_xy_m'"):
        A.emulate(t, xy[:-1], xy, A.Flat())
    with pytest.raises(PiezoScannerError, match="parameter 'angle_rad'"):
        A.Step(angle_rad=0.0).edge_x_m(0.0)
    with pytest.raises(PiezoScannerError, match="parameter 'duty'"):
        A.Grating(duty=1.0)


def test_image_command_writes_the_png_and_the_table(tmp_path, capsys):
    out = tmp_path / "img.png"
    args = _parser().parse_args(["image", "--sample", "step", "--lines", "16", "--out", str(out)])
    assert args.func(args) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    for label, _, _ in A.DEFAULT_CASES:
        assert label in text
    assert str(out) in text
    with pytest.raises(
        PiezoScannerError, match="parameter '--out'"
    ):  # no overwrite without --force
        args.func(args)


def test_report_images_scan_once_and_give_numbers_for_each_case(voltage, tmp_path):
    calls = []

    def runner(spec, label):
        from piezo_scanner.loop.simulator import simulate

        calls.append(label)
        return simulate(voltage, spec)

    out = A.report_images(voltage, str(tmp_path / "afm.png"), lines=16, runner=runner)
    assert calls == [
        label for label, _, _ in A.DEFAULT_CASES
    ]  # both samples imaged on the same three scans
    assert list(out) == calls and (tmp_path / "afm.png").stat().st_size > 0
    json.dumps(out, allow_nan=False)  # the report keeps them in report.json
    ol, ff = out["open loop"], out["PVPF + feed-forward"]
    assert (
        ol["scanner_error_nm"] > ff["scanner_error_nm"]
        and ol["edge_ripple_nm"] > 10 * ff["edge_ripple_nm"]
    )


def test_a_frame_of_1_line_per_s_is_accepted():
    """256 lines at 1 line/s: a 643 s scan (refused by the 600 s of a plain scan), run by chunks."""
    from piezo_scanner.app.cli.lab import check_image_args

    args = _parser().parse_args(["image", "--frequency", "1", "--lines", "256", "--out", "x.png"])
    assert check_image_args(args, InstrumentConfig.load("config/voltage.yaml")) == (256, 256)


def test_images_by_chunks_are_those_of_the_whole_array_runs(voltage, tmp_path, monkeypatch):
    """The default runner (the offline simulation by chunks, its image's sweep alone kept) gives the
    images and the figures of the whole-array simulate, bit for bit; chunks of 4096 samples, so
    that this short frame has many."""
    from piezo_scanner.core.lti import BlockSimulator
    from piezo_scanner.loop import chunked
    from piezo_scanner.loop.simulator import simulate

    monkeypatch.setattr(BlockSimulator, "Z_ROWS", 64)
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 64)
    monkeypatch.setattr(chunked, "CHUNK", 4096)
    whole = A.image_cases(
        voltage,
        str(tmp_path / "a.png"),
        "calibration",
        16,
        runner=lambda s, _: simulate(voltage, s),
    )
    got = A.image_cases(voltage, str(tmp_path / "b.png"), "calibration", 16)
    assert json.dumps(got[0], sort_keys=True) == json.dumps(whole[0], sort_keys=True)
    assert got[2] == whole[2]
    for a, b in zip(whole[1], got[1]):
        for name in ("height_m", "truth_m", "ideal_m", "x_m", "y_m", "counts"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
        assert a.line_speed_m_s == b.line_speed_m_s
        assert json.dumps(a.meta["metrics"], sort_keys=True) == json.dumps(
            b.meta["metrics"], sort_keys=True
        )
        assert a.meta["method"] == b.meta["method"]


def test_trace_lines_fed_by_chunks_are_scan_lines_of_the_whole_record():
    """The rising runs found chunk by chunk (chunks of 1 to 700 samples, a run cut by every kind
    of boundary) are scan_lines's of the whole record, with their x ends and the mean of the
    ideal y over each, exactly; a record that ends rising ends its last run."""
    from piezo_scanner.app.image_stream import TraceLines

    rng = np.random.default_rng(3)
    t = np.arange(20_000) / 20_000.0
    x = triangle(t, 1.0, 37.0) + 0.02 * np.sin(2 * np.pi * 2100 * t)  # wiggles: short runs
    x[5000:5100] = x[5000]  # a flat stretch: no run
    y = np.cumsum(rng.standard_normal(t.size))
    for x_rec in (x, x[:15_250]):
        y_rec = y[: len(x_rec)]
        want = [(a, b) for a, b in A.scan_lines(x_rec, 1, complete=0.0)]
        f = TraceLines()
        k = 0
        while k < len(x_rec):
            m = int(rng.integers(1, 700))
            f.feed(k, x_rec[k : k + m], y_rec[k : k + m])
            k += m
        got = f.close()
        assert [(a, b) for a, b, *_ in got] == want
        assert len(want) > 100
        for a, b, x0, x1, mean_y, lo, hi in got:
            assert (x0, x1) == (x_rec[a], x_rec[b - 1])
            assert mean_y == y_rec[a:b].mean() and (lo, hi) == (y_rec[a:b].min(), y_rec[a:b].max())


def test_an_image_binned_as_the_samples_come_is_emulates_bit_for_bit(voltage, monkeypatch):
    """A 16-line frame at 20 Hz (the PVPF and feed-forward case, and the open loop): the image
    binned sample by sample as the simulation hands them on (first pass chunks of 1000 samples,
    the simulation's of 4096) against emulate on run_cases's samples of the same scan, for both
    surfaces: every pixel, count, centre and the line speed bit for bit."""
    from piezo_scanner.app import image_stream
    from piezo_scanner.core.lti import BlockSimulator
    from piezo_scanner.loop import chunked

    monkeypatch.setattr(BlockSimulator, "Z_ROWS", 64)
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 64)
    monkeypatch.setattr(chunked, "CHUNK", 4096)
    monkeypatch.setattr(image_stream, "LINES_CHUNK", 1000)
    base = ScanSpec(amplitude=30.0, frequency_hz=20.0)
    range_m = A.scan_range_m(voltage, 30.0, base.shift_rad_s)
    surfaces = [A.DIAGONAL_STEP, A.calibration_sample(range_m)]
    rows, cols = 16, A.columns_for(16, voltage.rate_hz, 20.0)
    for case in (A.DEFAULT_CASES[2], A.DEFAULT_CASES[0]):
        got = A.streamed_case_images(voltage, base, case, rows, cols, range_m, surfaces)
        runs = A.run_cases(voltage, base, (case,), rows=rows, range_m=range_m)
        for surface, g in zip(surfaces, got):
            w = A.images_from_runs(runs, surface, cols)[0]
            for name in ("height_m", "truth_m", "ideal_m", "x_m", "y_m", "counts"):
                assert np.array_equal(getattr(g, name), getattr(w, name), equal_nan=True), name
            assert g.line_speed_m_s == w.line_speed_m_s and g.meta["lines"] == rows
            assert g.meta["window_s"] == w.meta["window_s"]
            assert g.counts.sum() > 0.45 * len(runs[0].t)  # (the trace lines: half the samples)
            assert json.dumps(g.meta["metrics"], sort_keys=True) == json.dumps(
                w.meta["metrics"], sort_keys=True
            )


def test_an_image_binned_as_the_samples_come_holds_a_chunk_and_a_line(voltage, monkeypatch):
    """What the two passes hold between their chunks does not grow with the frame: a 32-line
    frame at 5 Hz (170,000 samples, lines of 2000), by chunks of 4096 samples: after each chunk
    the image's sink holds at most one sample of it beyond the chunk (the one whose next has not
    come), and the first pass at most the ideal y of one line; run_cases's runs hold 48 bytes a
    sample of the image's lines."""
    from piezo_scanner.app import image_stream
    from piezo_scanner.core.lti import BlockSimulator
    from piezo_scanner.loop import chunked

    monkeypatch.setattr(BlockSimulator, "Z_ROWS", 64)
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 64)
    monkeypatch.setattr(chunked, "CHUNK", 4096)
    monkeypatch.setattr(image_stream, "LINES_CHUNK", 4096)
    held, line_held = [], []
    feed, lines_feed = image_stream.ImageSink.feed, image_stream.TraceLines.feed

    def sink_feed(self, c):
        feed(self, c)
        held.append(len(self.g))

    def finder_feed(self, start, x, y):
        lines_feed(self, start, x, y)
        line_held.append(sum(len(p) for p in self._ys))

    monkeypatch.setattr(image_stream.ImageSink, "feed", sink_feed)
    monkeypatch.setattr(image_stream.TraceLines, "feed", finder_feed)
    base = ScanSpec(amplitude=30.0, frequency_hz=5.0)
    img = A.streamed_case_images(voltage, base, A.DEFAULT_CASES[1], 32, 16, None, [A.DIAGONAL_STEP])
    assert img[0].counts.sum() > 32 * 1900 and len(held) > 10 and len(line_held) > 10
    assert max(held) <= 4096 + 1, max(held)
    assert max(line_held) <= 20_000 / 5.0 / 2 + 1, max(line_held)  # (a trace line's samples)


def test_the_module_needs_no_ros():
    code = "import sys, piezo_scanner.app.afm_image; sys.exit('rclpy' in sys.modules)"
    assert (
        subprocess.run(
            [sys.executable, "-c", code], cwd=os.path.dirname(os.path.dirname(__file__))
        ).returncode
        == 0
    )
