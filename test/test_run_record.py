"""The run's record (run_record.Collector) keeping a window of samples against keeping them all:
the messages of an offline run handed over out of order, with the plant's zero drives, a restarted
controller's late copies and a sample no measurement came for; the figures, gaps and zero-driven
runs of a record that keeps a window equal those of one that keeps every sample, and those equal
the batch metrics of the samples themselves."""

import math

import numpy as np
import pytest

from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx, linear_dx
from piezo_scanner.loop.run_record import Collector, Envelope, runs_of
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.metrics import scan_metrics
from piezo_scanner.scan.metrics_stream import ScanMetricsStream
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import ScanSpec


@pytest.fixture(scope="module")
def run():
    cfg = InstrumentConfig.load("voltage")
    spec = ScanSpec(duration_s=1.0, controller="pvpf", feedforward="closed-loop", y_amplitude=10.0)
    res, _ = simulate(cfg, spec)
    return cfg, spec, res


def _collector(cfg, spec, n, **kw):
    stream = ScanMetricsStream(
        cfg.rate_hz, spec.frequency_hz, settle_time_s(cfg, spec), spec.waveform, LinearDx(cfg)
    )
    return Collector(n, ReferenceGenerator(cfg, spec), stream, **kw)


def _messages(res, zero=(), lost=(), seed=0, block=500):
    """The run's messages as a graph's collector gets them: reference blocks ahead of the loop,
    drives and measurements interleaved with a jitter of up to 300 samples between the topics,
    the plant's zero drives (and the controller's late drives of those samples), no measurement
    for the samples ``lost``."""
    n = len(res.t)
    rng = np.random.default_rng(seed)
    msgs = []
    for a in range(0, n, block):
        b = min(n, a + block)
        msgs.append((a - 2000, "block", a, (res.r[a:b, 0], res.r[a:b, 1], res.desired_dx_m[a:b])))
    for k in range(n):
        if k in zero:
            msgs.append((k, "zero", k, None))
            msgs.append((k + 900, "drive", k, (7.0, 7.0)))  # too late: the plant drove zero
        else:
            msgs.append((k + rng.integers(0, 300), "drive", k, tuple(res.u[k])))
        if k not in lost:
            msgs.append((k + rng.integers(0, 300), "meas", k, (*res.V[k], *res.d[k])))
    msgs.sort(key=lambda m: m[0])
    return msgs


def _feed(col, msgs):
    for _, kind, k, v in msgs:
        if kind == "block":
            col.on_block(k, *v)
        elif kind == "drive":
            col.on_drive(k, *v)
        elif kind == "zero":
            col.on_zero_drive(k)
        else:
            col.on_measurement(k, *v)


@pytest.mark.parametrize("window", [4096, 1 << 14])
def test_a_window_gives_what_keeping_every_sample_gives(run, window):
    cfg, spec, res = run
    n = len(res.t)
    zero = set(range(7000, 7003))
    msgs = _messages(res, zero=zero)
    whole, part = _collector(cfg, spec, n), _collector(cfg, spec, n, keep=1000, window=window)
    for col in (whole, part):
        _feed(col, msgs)
        assert col.complete()
    assert whole.keeps_all and not part.keeps_all
    assert part.finish() == whole.finish() == n
    a, b = whole.stream.result(0), part.stream.result(0)
    assert a == b  # bit for bit: the same samples, in the same order, whatever the window
    assert part.late == 0 and whole.late == 0
    assert part.zero_runs() == whole.zero_runs() == [[7000, 7002]]
    assert part.gaps() == whole.gaps() == {"drive": [], "measurement": []}
    # the figures are the batch ones of the samples (the zero drives as applied: 0 V)
    u = res.u.copy()
    u[sorted(zero)] = 0.0
    want = scan_metrics(
        res.d[:, 0],
        res.desired_dx_m,
        u[:, 0],
        cfg.rate_hz,
        spec.frequency_hz,
        settle_time_s(cfg, spec),
        0,
        spec.waveform,
        linear_dx(cfg, u),
    )
    for key in ("rms_central80_pct", "peak_pct"):
        assert math.isclose(a["tracking"][key], want["tracking"][key], rel_tol=1e-12)
    assert a["tracking"]["lines"] == want["tracking"]["lines"]
    for key in ("h21", "h23"):
        assert math.isclose(a["harmonics_db"][key], want["harmonics_db"][key], rel_tol=1e-9)
    for key in ("hysteresis_width_pct", "io_loop_width_pct"):
        assert math.isclose(a[key], want[key], rel_tol=1e-12, abs_tol=1e-12)
    # the run's arrays: kept whole by one, an envelope of the trace by the other
    t, r, uu, V, d, desired, raw = whole.arrays(n, cfg.rate_hz)
    assert np.array_equal(uu, u) and np.array_equal(d, res.d) and np.array_equal(V, res.V)
    assert part.arrays(n, cfg.rate_hz) is None
    env = part.envelope.arrays(cfg.rate_hz)
    step = env["step"]
    err = res.d[:, 0] - res.desired_dx_m
    assert np.array_equal(env["hi"][:, 2], [err[i : i + step].max() for i in range(0, n, step)])
    assert np.array_equal(
        env["lo"][:, 0], [res.d[i : i + step, 0].min() for i in range(0, n, step)]
    )


def test_the_figures_stop_at_the_first_sample_no_measurement_came_for(run):
    """A sample without a measurement (a gap) ends the figures there, in a window as when every
    sample is kept, and the gap is named."""
    cfg, spec, res = run
    n = len(res.t)
    lost = set(range(12000, 12010))
    msgs = _messages(res, lost=lost, seed=1)
    whole, part = _collector(cfg, spec, n), _collector(cfg, spec, n, keep=1000, window=4096)
    for col in (whole, part):
        _feed(col, msgs)
        assert not col.complete()
        assert col.finish() == 12000
        assert col.gaps() == {"drive": [], "measurement": [[12000, 12009]]}
        assert "the measurements of 10 sample(s) missing (12000, 12001" in col.missing_text()
    assert whole.stream.result(0) == part.stream.result(0)
    want = scan_metrics(
        res.d[:12000, 0],
        res.desired_dx_m[:12000],
        res.u[:12000, 0],
        cfg.rate_hz,
        spec.frequency_hz,
        settle_time_s(cfg, spec),
        0,
    )
    got = part.stream.result(0)["tracking"]
    assert math.isclose(
        got["rms_central80_pct"], want["tracking"]["rms_central80_pct"], rel_tol=1e-12
    )


def test_messages_behind_the_window_are_counted_late_and_left_out(run):
    cfg, spec, res = run
    n = len(res.t)
    col = _collector(cfg, spec, n, keep=1000, window=4096)
    for k in range(10000):
        col.on_drive(k, *res.u[k])
        col.on_measurement(k, *res.V[k], *res.d[k])
    col.on_drive(10, 1.0, 1.0)  # finalized long ago
    col.on_measurement(20, 0.0, 0.0, 0.0, 0.0)
    assert col.late == 2 and col.done > 20


def test_a_block_beyond_the_window_waits_and_a_later_block_replaces_an_earlier_one(run):
    """Reference blocks far ahead of the loop are kept until the window reaches them; a later
    block of the same samples (a run-time change) wins, as it does when every sample is kept."""
    cfg, spec, res = run
    n = len(res.t)
    for kw in ({}, {"keep": 1000, "window": 4096}):
        col = _collector(cfg, spec, n, **kw)
        ones = np.ones(3000)
        col.on_block(9000, ones, ones, ones * 1e-6)
        col.on_block(10000, ones, ones, ones * 2e-6)  # replaces 10000 .. 11999
        seen = []
        col.stream = None
        col._feed = lambda start, rows, ref: seen.append((start, ref[:, 2].copy()))
        for k in range(n):
            col.on_drive(k, 0.0, 0.0)
            col.on_measurement(k, 0.0, 0.0, 0.0, 0.0)
        col.finish()
        ref = np.concatenate([r for _, r in sorted(seen, key=lambda x: x[0])])
        assert np.all(ref[9000:10000] == 1e-6) and np.all(ref[10000:13000] == 2e-6)
        assert np.isnan(ref[:9000]).all() and np.isnan(ref[13000:]).all()


def test_runs_and_envelope_on_known_input():
    assert runs_of([3, 4, 5, 9]) == [[3, 5], [9, 9]] and runs_of([]) == []
    env = Envelope(10, bins=3)  # bins of 4 samples
    x = np.arange(10.0)
    env.feed(0, x[:3], np.zeros(3))
    env.feed(3, x[3:], np.zeros(7))
    a = env.arrays(1.0)
    assert (
        a["step"] == 4
        and a["lo"][:, 0].tolist() == [0, 4, 8]
        and a["hi"][:, 0].tolist() == [3, 7, 9]
    )
    assert a["t"].tolist() == [2.0, 6.0, 10.0]


def test_a_run_cut_short_ends_its_figures_at_its_last_sample_whatever_the_window(run):
    """An interrupted run (samples 0 .. 7167 came of 20000): finishing it finalizes more samples
    than its window holds, and every one past the last that came is missing, not a slot's earlier
    occupant: the figures cover samples 0 .. 7167, as when every sample is kept."""
    cfg, spec, res = run
    n = len(res.t)
    whole, part = _collector(cfg, spec, n), _collector(cfg, spec, n, keep=1000, window=4096)
    msgs = [m for m in _messages(res, seed=2) if m[1] == "block" or m[2] < 7168]
    for col in (whole, part):
        _feed(col, msgs)
        assert col.finish() == 7168
        assert col.gaps() == {"drive": [], "measurement": []}  # (up to the last measured sample)
    assert whole.stream.result(0) == part.stream.result(0)
    assert "the measurements of 12832 sample(s) missing (7168," in part.missing_text()
