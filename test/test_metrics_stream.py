"""The scan metrics computed as the samples come (metrics_stream) against the batch ones
(metrics.scan_metrics) on the whole arrays: equal to 1e-12, whatever the chunks; and the linear
instrument's d_x stepped along a run (linear.LinearDx) against the whole run's block products."""

import math

import numpy as np
import pytest

from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx, linear_dx, linear_loop
from piezo_scanner.instrument.sensors import UM
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.metrics import scan_metrics
from piezo_scanner.scan.metrics_stream import ScanMetricsStream
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.raster import triangle
from piezo_scanner.scan.spec import ScanSpec

RATE = 20000.0


def _close(a, b, path="") -> None:
    """a and b (the metrics dicts) equal: the same keys, None and strings alike, numbers to 1e-12
    (relative to the number, or absolute under 1)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12) or (
            math.isnan(a) and math.isnan(b)
        ), (path, a, b)
    else:
        assert a == b, (path, a, b)


def _chunks(n: int, how) -> list[tuple[int, int]]:
    if how == "whole":
        return [(0, n)]
    if isinstance(how, int):
        return [(i, min(n, i + how)) for i in range(0, n, how)]
    rng = np.random.default_rng(how[1])
    cuts = np.unique(rng.integers(1, n, size=n // 500 + 3))
    edges = [0, *cuts.tolist(), n]
    return list(zip(edges[:-1], edges[1:]))


def _stream(d, desired, u, settle_s, how, waveform="triangle", cfg=None, f=40.0):
    st = ScanMetricsStream(RATE, f, settle_s, waveform, LinearDx(cfg) if cfg is not None else None)
    for a, b in _chunks(len(d), how):
        st.feed(d[a:b], desired[a:b], u[a:b])
    return st.result(7)


def _batch(d, desired, u, settle_s, waveform="triangle", cfg=None, f=40.0):
    lin = linear_dx(cfg, u) if cfg is not None else None
    return scan_metrics(d, desired, u[:, 0], RATE, f, settle_s, 7, waveform, lin)


CHUNKINGS = ["whole", 1, 63, 4096, 16384, ("random", 1), ("random", 2)]


@pytest.fixture(scope="module")
def runs():
    """Offline runs of the main job's kinds: PVPF with closed-loop feed-forward and the y ramp
    (cross-coupling), open loop at 150 V (hysteresis), a sine, and a charge-driven run."""
    out = {}
    for name, config, spec in [
        (
            "pvpf",
            "voltage",
            ScanSpec(
                duration_s=0.6, controller="pvpf", feedforward="closed-loop", y_amplitude=10.0
            ),
        ),
        ("open150", "voltage", ScanSpec(duration_s=0.4, amplitude=150.0, controller="off")),
        ("sine", "voltage", ScanSpec(duration_s=0.4, controller="pvpf", waveform="sine")),
        ("charge", "charge", ScanSpec(duration_s=0.6, controller="pvpf")),
    ]:
        cfg = InstrumentConfig.load(config)
        res, _ = simulate(cfg, spec)
        out[name] = (cfg, spec, res)
    return out


@pytest.mark.parametrize("how", CHUNKINGS, ids=str)
@pytest.mark.parametrize("name", ["pvpf", "open150", "sine", "charge"])
def test_streamed_metrics_equal_the_batch_ones(runs, name, how):
    cfg, spec, res = runs[name]
    settle = settle_time_s(cfg, spec)
    d, des, u = res.d[:, 0], res.desired_dx_m, res.u
    wave = spec.waveform
    want = _batch(d, des, u, settle, wave, cfg)
    got = _stream(d, des, u, settle, how, wave, cfg)
    _close(got, want)
    assert want["window"]["steady_state"] and want["tracking"]["lines"] > 10
    if name == "open150":
        assert want["hysteresis_width_pct"] > 1.0  # a run whose hysteresis the figure sees


@pytest.mark.parametrize("name", ["pvpf", "charge"])
def test_streamed_metrics_do_not_depend_on_the_chunks(runs, name):
    """Every chunking gives the same figures bit for bit (each line's and each period's sums come
    from that line's or period's samples alone)."""
    cfg, spec, res = runs[name]
    settle = settle_time_s(cfg, spec)
    d, des, u = res.d[:, 0], res.desired_dx_m, res.u
    ref = _stream(d, des, u, settle, "whole", "triangle", cfg)
    for how in CHUNKINGS[1:]:
        assert _stream(d, des, u, settle, how, "triangle", cfg) == ref, how


@pytest.mark.parametrize("n", [500, 900, 3400, 3799, 3800, 3801, 4300])
@pytest.mark.parametrize("how", ["whole", 1, 64, ("random", 3)], ids=str)
def test_short_records_and_the_edge_of_the_steady_window(runs, n, how):
    """Runs shorter than the settling time and a period (measured on their last period), and
    runs just past it: the same as the batch figures (settling 0.166 s: the window from sample
    3500, steady from 4000 samples on)."""
    cfg, spec, res = runs["pvpf"]
    settle = 3300 / RATE
    d, des, u = res.d[:n, 0], res.desired_dx_m[:n], res.u[:n]
    _close(_stream(d, des, u, settle, how, "triangle", cfg), _batch(d, des, u, settle, cfg=cfg))


def test_a_record_shorter_than_a_period_is_refused_alike():
    d = np.zeros(300)
    with pytest.raises(ValueError, match="duration"):
        _batch(d, d, np.zeros((300, 2)), 0.0)
    with pytest.raises(ValueError, match="duration"):
        _stream(d, d, np.zeros((300, 2)), 0.0, 64)


@pytest.mark.parametrize("how", ["whole", 1, 37, ("random", 4)], ids=str)
def test_paths_with_plateaus_no_turns_and_no_range(how):
    """Plateaus at the turnarounds (a path held for some samples: the turn at their middle), a path
    that never turns (x amplitude 0), a path that stops turning mid-record, a path whose lines have
    no range: the same figures, reasons included, as the batch ones."""
    n = 20000
    t = np.arange(n) / RATE
    tri = triangle(t, 1e-6, 40.0)
    held = np.clip(tri, -0.9e-6, 0.9e-6)  # flat tops: 25 samples at each turnaround
    stopped = np.where(np.arange(n) < 12000, tri, tri[12000])
    rng = np.random.default_rng(5)
    for des in (held, np.zeros(n), stopped, np.full(n, 2e-7), tri):
        d = des + 1e-9 * rng.standard_normal(n) + 3e-9
        u = np.column_stack([des * 1e7, np.zeros(n)])
        for settle in (0.0, 0.05, 0.4):
            _close(_stream(d, des, u, settle, how), _batch(d, des, u, settle))


def test_a_constant_offset_error_gives_its_known_rms_and_peak():
    """A desired triangle of 2 um peak to peak, d_x offset by 10 nm: RMS and peak 0.5 % of range
    (computed by hand), over an even number of complete lines."""
    n = 40000
    des = triangle(np.arange(n) / RATE, 1e-6, 40.0)
    st = ScanMetricsStream(RATE, 40.0, 0.0)
    for a in range(0, n, 999):
        st.feed(des[a : a + 999] + 1e-8, des[a : a + 999], np.zeros((len(des[a : a + 999]), 2)))
    trk = st.result(0)["tracking"]
    assert trk["rms_central80_pct"] == pytest.approx(0.5, rel=1e-9)
    assert trk["peak_pct"] == pytest.approx(0.5, rel=1e-9)
    assert trk["lines"] % 2 == 0 and trk["lines"] == 158  # 160 turnarounds: 159 lines, 158 kept


def test_the_harmonics_are_those_of_a_known_distortion():
    """d_x = desired + a cosine at the 21st harmonic: h21 is |T + c P / 2| / |T| in dB, with T the
    triangle's own bin (8 A / (pi^2 21^2) P / 2 in magnitude for a triangle of amplitude A, to the
    sampling's aliasing) and c P / 2 the bin of a cosine of amplitude c; h23 is 0 dB."""
    n, A, P = 40000, 1e-6, 500
    t = np.arange(n) / RATE
    des = triangle(t, A, 40.0)
    # the triangle's 21st harmonic: its phase from the FFT of one period, its amplitude by hand
    tri21 = 8 * A / (math.pi**2 * 21**2)
    extra = 0.5 * tri21 * np.cos(2 * np.pi * 21 * 40.0 * t)
    st = ScanMetricsStream(RATE, 40.0, 0.0)
    for a in range(0, n, 1234):
        st.feed(
            des[a : a + 1234] + extra[a : a + 1234],
            des[a : a + 1234],
            np.zeros((1234, 2))[: len(des[a : a + 1234])],
        )
    h = st.result(0)["harmonics_db"]
    one = np.fft.rfft(des[:P])[21]
    want = abs(one + 0.5 * tri21 * P / 2) / abs(one)
    # the sampled triangle's harmonic is the continuous one's to its aliasing (0.6 %)
    assert abs(abs(one) - tri21 * P / 2) < 1e-2 * abs(one)
    assert h["h21"] == pytest.approx(20 * math.log10(want), abs=1e-9)
    assert h["h23"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("config", ["voltage", "charge", "realistic"])
def test_linear_dx_stepped_along_equals_the_whole_runs_block_products(config):
    """LinearDx in chunks of any length equals the block products over the whole drive
    (BlockSimulator.outputs, then the sensor's gain and lag), to round-off; NaN drives count as
    0."""
    cfg = InstrumentConfig.load(config)
    rng = np.random.default_rng(9)
    n = 50000
    u = np.cumsum(rng.standard_normal((n, 2)), axis=0) * 0.05
    u[1234] = np.nan
    d_um = BlockSimulator(linear_loop(cfg, "off", 0.0), 64).outputs(np.nan_to_num(u), [2])[:, 0]
    y = cfg.sensor_gain * d_um * UM
    if cfg.sensor_bandwidth_hz:
        from scipy.signal import lfilter

        from piezo_scanner.core.discretize import lag_pole

        a = lag_pole(cfg.sensor_bandwidth_hz, cfg.dt)
        y = lfilter([1 - a], [1, -a], y)
    for sizes in ([n], [1] * 70 + [n - 70], [777] * (n // 777) + [n % 777]):
        lin, out, i = LinearDx(cfg), [], 0
        for s in sizes:
            out.append(lin.feed(u[i : i + s]))
            i += s
        out.append(lin.flush())
        got = np.concatenate(out)
        assert got.shape == (n,)
        assert np.allclose(got, y, rtol=1e-12, atol=1e-12 * np.abs(y).max())
    assert np.array_equal(linear_dx(cfg, u), got)
