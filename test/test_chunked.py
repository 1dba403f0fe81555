"""The offline simulation by chunks (piezo_scanner.loop.chunked): the samples and the figures of
the whole-array simulate, bit for bit, on the block path and the stepped one; and `simulate` of a
long scan in bounded memory (peak RSS of a process of its own)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import chunked
from piezo_scanner.loop.chunked import EnvelopeSink, Keep, Window, simulate_chunked
from piezo_scanner.loop.run_record import envelope_of
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.spec import ScanSpec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARRAYS = ("t", "r", "u", "V", "d", "desired_dx_m", "raw_x")


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 4096 samples (64 blocks of 64), the block products of 64 rows, so that a short run
    has many chunks."""
    monkeypatch.setattr(BlockSimulator, "Z_ROWS", 64)
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 64)
    monkeypatch.setattr(chunked, "CHUNK", 4096)
    return 4096


def same_run(cfg, spec, method="auto", chunk=4096):
    """(simulate's RunResult and metrics, the chunked run, its kept samples)."""
    res, m = simulate(cfg, spec, method)
    run = simulate_chunked(cfg, spec, method, lambda n: [Keep(n)], chunk=chunk)
    return res, m, run, run.sinks[0]


def assert_bit_for_bit(res, m, run, kept):
    for name in ARRAYS:
        assert np.array_equal(getattr(res, name), getattr(kept, name), equal_nan=True), name
    assert json.dumps(run.metrics, sort_keys=True) == json.dumps(m, sort_keys=True)
    assert run.meta == res.meta
    assert (run.saturated_samples, run.rejected_inputs, run.method) == (
        res.saturated_samples,
        res.rejected_inputs,
        res.method,
    )


@pytest.mark.parametrize(
    "config, spec, method",
    [
        ("voltage", ScanSpec(duration_s=1.3, y_amplitude=10.0), "block"),
        ("realistic", ScanSpec(duration_s=1.3, y_amplitude=10.0), "block"),  # lag and noise
        ("charge", ScanSpec(duration_s=1.3, controller="off"), "block"),
        ("voltage", ScanSpec(duration_s=1.3, feedforward="closed-loop"), "block"),
        # hysteresis: 45 V crosses the 37 V threshold, the block path gives way to the stepped one
        ("config/voltage.yaml", ScanSpec(duration_s=0.7, amplitude=45.0), "stepped"),
        ("voltage", ScanSpec(duration_s=0.7, amplitude=45.0, y_amplitude=10.0), "stepped"),
        ("voltage", ScanSpec(duration_s=0.7, waveform="multisine", amplitude=10.0), "block"),
    ],
)
def test_the_chunked_simulation_is_the_whole_array_one_bit_for_bit(
    small_chunks, config, spec, method
):
    cfg = InstrumentConfig.load(os.path.join(ROOT, config) if "/" in config else config)
    res, m, run, kept = same_run(cfg, spec)
    assert m["method"] == method
    assert len(res.t) > 3 * small_chunks  # several chunks, the last a longer one
    assert_bit_for_bit(res, m, run, kept)


def test_a_stepped_run_asked_for_is_stepped_by_chunks(small_chunks):
    cfg = InstrumentConfig.load("voltage")
    spec = ScanSpec(duration_s=0.6, y_amplitude=10.0)
    assert_bit_for_bit(*same_run(cfg, spec, "stepped"))


def test_injected_imperfections_are_stepped_by_chunks(small_chunks):
    """A rig's imperfections (noise, a lost measurement sent again): the stepped path."""
    cfg = InstrumentConfig.load(
        "voltage", inject={"inject.dropout_rate": 0.01, "inject.delay_samples": 2}
    )
    spec = ScanSpec(duration_s=0.5)
    res, m, run, kept = same_run(cfg, spec)
    assert m["method"] == "stepped"
    assert_bit_for_bit(res, m, run, kept)


def test_chunks_of_the_default_length_give_the_whole_run_bit_for_bit():
    """Two chunks (65,536 samples, and the rest joined to the last), the products unpatched."""
    cfg = InstrumentConfig.load("realistic")
    spec = ScanSpec(duration_s=7.5, y_amplitude=10.0)
    res, m, run, kept = same_run(cfg, spec, chunk=chunked.CHUNK)
    assert m["method"] == "block"
    assert_bit_for_bit(res, m, run, kept)


def test_block_refused_outside_the_linear_range_as_simulate_refuses_it(small_chunks):
    cfg = InstrumentConfig.load(os.path.join(ROOT, "config/voltage.yaml"))
    spec = ScanSpec(duration_s=0.3, amplitude=45.0)
    with pytest.raises(PiezoScannerError, match="'block' needs"):
        simulate_chunked(cfg, spec, "block")
    with pytest.raises(PiezoScannerError, match="parameter 'chunk'"):
        simulate_chunked(cfg, spec, chunk=1000)


def test_the_envelope_and_the_window_are_those_of_the_whole_arrays(small_chunks):
    cfg = InstrumentConfig.load("voltage")
    spec = ScanSpec(duration_s=1.0, y_amplitude=10.0)
    res, _ = simulate(cfg, spec)
    period = int(cfg.rate_hz / spec.frequency_hz)
    run = simulate_chunked(
        cfg,
        spec,
        sinks=lambda n: [EnvelopeSink(n, period), Window(cfg.rate_hz, 0.3, 0.55)],
    )
    env, win = run.sinks[0].arrays(cfg.rate_hz), run.sinks[1].trimmed()
    want = envelope_of(res.d[:, 0], res.desired_dx_m, cfg.rate_hz, period)
    for k in ("t", "lo", "hi"):
        assert np.array_equal(env[k], want[k]), k
    sl = slice(6000, 11001)
    for name in ("t", "r", "d", "desired_dx_m"):
        assert np.array_equal(getattr(win, name), getattr(res, name)[sl]), name


PEAK = """
import json, resource, sys
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.chunked import EnvelopeSink, simulate_chunked
from piezo_scanner.scan.spec import ScanSpec
cfg = InstrumentConfig.load(sys.argv[1])
spec = ScanSpec(duration_s=float(sys.argv[2]), y_amplitude=10.0, amplitude=float(sys.argv[3]))
run = simulate_chunked(cfg, spec, sinks=lambda n: [EnvelopeSink(n, 500)])
print(json.dumps(run.metrics))
print("PEAK_RSS_MB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, file=sys.stderr)
"""


def peak_rss_mb(code: str, *args) -> tuple[float, str]:
    """(peak RSS in MB, stdout) of ``code`` run with ARGS in a process of its own (one BLAS
    thread)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    p = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    line = [x for x in p.stderr.splitlines() if x.startswith("PEAK_RSS_MB")][-1]
    return float(line.split()[1]), p.stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    "config, seconds, amplitude, method, bound_mb",
    [
        # 3 million samples; the whole-array path held about 700 MB for them
        ("realistic", 150.0, 30.0, "block", 300),
        # hysteresis (45 V over the 37 V threshold): stepped, 600,000 samples
        ("config/voltage.yaml", 30.0, 45.0, "stepped", 300),
    ],
)
def test_a_long_simulation_runs_in_bounded_memory(config, seconds, amplitude, method, bound_mb):
    """The chunked simulation of a long scan with the envelope of its trace: a peak RSS that does
    not grow with the scan (about 150 MB, most of it the interpreter and its libraries)."""
    peak, out = peak_rss_mb(PEAK, config, str(seconds), str(amplitude))
    print(f"simulate_chunked {seconds:g} s ({method} path): peak RSS {peak:.0f} MB")
    m = json.loads(out)
    assert m["samples"] == int(seconds * 20000) and m["method"] == method
    assert m["tracking"]["lines"] >= 2 * 40 * seconds - 4
    assert peak < bound_mb, peak
