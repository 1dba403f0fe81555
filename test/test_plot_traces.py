"""`plot` of a long recording in bounded memory (recordings/traces.py): read chunk by chunk, its
envelope, full window and sampled x-y path are those computed from the recording read whole, and
it holds nothing per sample."""

import numpy as np
import pytest
from common import simulate_out, traced, write_scan

from piezo_scanner.loop.run_record import envelope_of
from piezo_scanner.recordings import traces
from piezo_scanner.recordings.read import load
from piezo_scanner.recordings.traces import FULL_PERIODS, recording_traces

RATE, PERIOD = 20000.0, 500  # the scan of config/voltage.yaml: 40 Hz


def _simulated(path, seconds):
    return simulate_out(
        path, "--config", "voltage", "--y-amplitude", "10", "--duration", str(seconds)
    )


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("traces")
    return {s: _simulated(d / f"s{s}.mcap", s) for s in (2, 6)}


def test_a_long_recordings_traces_are_those_of_it_read_whole(scans, monkeypatch):
    monkeypatch.setattr(traces, "XY_POINTS", 1000)
    path = scans[2]
    smp = load(path).samples()
    n = smp.n
    tr = recording_traces(path, settle_s=0.1, keep=10_000)  # 40,000 samples: read as a long one
    assert tr.envelope is not None and tr.n == n and tr.stretch == (0, n)
    whole = envelope_of(smp.m[:, 2], smp.desired_dx, RATE, period=PERIOD)
    for key in ("t", "lo", "hi"):
        assert np.array_equal(tr.envelope[key], whole[key]), key
    assert tr.envelope["step"] == whole["step"] and tr.envelope["step"] % PERIOD == 0
    start = int(0.1 * RATE)
    assert tr.steady_from == start
    assert np.array_equal(tr.d_x, smp.m[start : start + FULL_PERIODS * PERIOD, 2])
    assert np.array_equal(tr.desired, smp.desired_dx[start : start + FULL_PERIODS * PERIOD])
    assert np.array_equal(tr.t_s, np.arange(start, start + FULL_PERIODS * PERIOD) / RATE)
    every = -(-n // 1000)
    assert tr.xy_every == every
    assert np.array_equal(tr.xy[0], smp.m[::every, 2]) and np.array_equal(
        tr.xy[1], smp.m[::every, 3]
    )
    # read whole below the threshold: every sample, and no envelope
    short = recording_traces(path, settle_s=0.1)
    assert short.envelope is None and np.array_equal(short.d_x, smp.m[:, 2])
    assert short.steady_from == start


def test_a_long_recordings_traces_hold_nothing_per_sample(tmp_path, monkeypatch):
    """The peak between a 100,000 and a 300,000-sample recording (laid out as the recorder lays
    it out) grows by well under a byte a sample: the envelope's bins, the full window and the
    sampled path are fixed in size; read whole, a recording costs 100 bytes a sample and more
    (test_memory.py)."""
    monkeypatch.setattr(traces, "XY_POINTS", 1000)
    n1, n2 = 100_000, 300_000
    paths = {n: write_scan(tmp_path / f"w{n}.mcap", n) for n in (20_000, n1, n2)}
    recording_traces(paths[20_000], keep=10_000)  # (imports and caches)
    _, p1, _ = traced(lambda: recording_traces(paths[n1], keep=10_000))
    _, p2, _ = traced(lambda: recording_traces(paths[n2], keep=10_000))
    per_sample = (p2 - p1) / (n2 - n1)
    assert per_sample < 1.0, f"{per_sample:.2f} bytes a sample"


def test_plot_of_a_long_recording_draws_its_envelope_and_steady_state(scans, tmp_path, monkeypatch):
    from piezo_scanner.app.plots import plot_recording

    monkeypatch.setattr(traces, "PLOT_KEEP", 10_000)
    files = plot_recording(scans[2], str(tmp_path))
    names = sorted(f.rsplit("/", 1)[-1] for f in files)
    assert names == ["s2_dx.png", "s2_dx_steady.png", "s2_xy.png"]
    for f in files:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
