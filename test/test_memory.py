"""Memory per sample of a scan's samples, measured with tracemalloc, no timing: the
graph's collector, a recording read back, the offline loop and the chunked block simulation hold
their samples' fields in arrays and nothing per sample beyond them; and the figures of these paths
are those of independent computations, bit for bit.

A cost per sample is the slope between two lengths (``n2`` and ``n1`` samples), so that what does
not grow with the scan (imports, caches, a chunk) drops out.
"""

import math
import random

import numpy as np
import pytest
from common import traced, write_scan

from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import linear_dx, linear_loop
from piezo_scanner.loop import wire
from piezo_scanner.loop.simulator import ClosedLoop, simulate
from piezo_scanner.recordings.mcap_reader import iter_raw
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.read import JOIN_SLACK, OVERLAP, load
from piezo_scanner.recordings.ros2_profile import qos_yaml
from piezo_scanner.ros import run_graph
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

F64 = 8  # bytes of a float64 (and of a uint64)


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


def per_sample(make, n1: int, n2: int) -> tuple[float, float]:
    """(held, peak) bytes per sample of ``make(n)``: the slope between n1 and n2 samples."""
    make(min(n1, 100))  # imports and caches first
    h1, p1, _ = traced(lambda: make(n1))
    h2, p2, _ = traced(lambda: make(n2))
    return (h2 - h1) / (n2 - n1), (p2 - p1) / (n2 - n1)


# --- the collector of `run` (composed: on_sample; --processes: on_drive, on_measurement) ---------

# u_x, u_y, V_x, V_y, d_x, d_y, the reference sent (r_x, r_y, desired d_x), and whether the
# measurement, a drive and a zero drive came
COLLECTOR_FIELDS = 9 * F64 + 3


def _fill(n: int, processes: bool, **window) -> run_graph.Collector:
    col = run_graph.Collector(n, **window)
    for k in range(n):
        v = [(k + 1) * 1e-3 * j for j in range(1, 7)]  # new floats a sample, as the loop's
        if processes:
            col.on_measurement(k, *v[2:])
            col.on_drive(k, *v[:2])
        else:
            col.on_sample(k, *v)
    return col


@pytest.mark.parametrize("processes", [False, True])
def test_the_collector_holds_nine_float64_and_three_bytes_a_sample(processes):
    """A run short enough to keep every sample (run_record.KEEP_SAMPLES)."""
    held, peak = per_sample(lambda n: _fill(n, processes), 20_000, 60_000)
    assert held <= COLLECTOR_FIELDS + 2, f"{held:.1f} bytes a sample held"
    assert peak <= COLLECTOR_FIELDS + 2, f"{peak:.1f} bytes a sample at the peak"


@pytest.mark.parametrize("processes", [False, True])
def test_a_collector_beyond_its_keep_holds_nothing_per_sample(processes):
    """A longer run keeps a window of samples and the metrics' sums (a few numbers a scan line):
    well under a byte a sample, held or at the peak."""
    window = {"keep": 1000, "window": 4096}
    held, peak = per_sample(lambda n: _fill(n, processes, **window), 40_000, 200_000)
    assert held < 1.0 and peak < 1.0, (held, peak)


def test_the_collector_keeps_each_sample_where_it_belongs():
    col = run_graph.Collector(4)
    col.on_drive(2, 1.0, 2.0)
    col.on_measurement(1, 3.0, 4.0, 5.0, 6.0)
    col.on_sample(3, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0)
    col.on_sample(9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)  # beyond the scan: not kept
    nan = math.nan
    want = [[nan] * 6, [nan, nan, 3, 4, 5, 6], [1, 2] + [nan] * 4, [7, 8, 9, 10, 11, 12]]
    assert np.array_equal(col.rows, np.array(want), equal_nan=True)
    assert col.count == 2 and not col.complete()


@pytest.mark.parametrize("processes", [False, True])
def test_the_graphs_figures_from_the_collector_are_the_offline_simulators(voltage, processes):
    """The samples of the offline loop handed to the collector as the graph hands them (in any
    order with one process per node), measured by `run`'s own path: the simulator's figures, to the
    last bit."""
    spec = ScanSpec(duration_s=0.2, controller="pvpf", feedforward="closed-loop", y_amplitude=10.0)
    res, want = simulate(voltage, spec, "stepped")
    rows = np.column_stack([res.u, res.V, res.d]).tolist()
    col = run_graph.collector(RunPlan.build(voltage, spec), len(rows))
    order = list(range(len(rows)))
    if processes:
        random.Random(1).shuffle(order)
    for k in order:
        if processes:
            col.on_drive(k, *rows[k][:2])
            col.on_measurement(k, *rows[k][2:])
        else:
            col.on_sample(k, *rows[k])
    got = run_graph.finish(voltage, spec, col, 1.0, False, {}, res.saturated_samples).metrics
    for key in ("tracking", "harmonics_db", "hysteresis_width_pct", "io_loop_width_pct"):
        assert got[key] == want[key], key
    assert got["saturated_samples"] == want["saturated_samples"]
    assert got["samples"] == len(rows)


# --- the offline loop and the block simulation ---------------------------------------------------


def test_the_offline_loop_by_reference_blocks_is_the_loop_stepped(voltage, monkeypatch):
    """ClosedLoop.run hands the references over block by block (here 256 samples): the samples
    of the loop stepped one reference at a time, bit for bit."""
    monkeypatch.setattr(ClosedLoop, "REF_BLOCK", 256)
    r = make_references(voltage, ScanSpec(duration_s=0.1, y_amplitude=10.0)).r
    got = ClosedLoop(voltage).run(r)
    stepped = ClosedLoop(voltage)
    want = np.array([stepped.step(rx, ry) for rx, ry in r.tolist()])
    assert np.array_equal(got, want)


def test_the_offline_loop_holds_its_rows_and_no_reference_per_sample(voltage, monkeypatch):
    """Its (N, 6) rows; the controller's buffer keeps the reference blocks the loop is in (at most
    4096 + REF_BLOCK samples, whatever the length: within the slack of 8 bytes a sample here)."""
    monkeypatch.setattr(ClosedLoop, "REF_BLOCK", 512)

    def run(n):
        r = make_references(voltage, ScanSpec(duration_s=n / voltage.rate_hz)).r
        return traced(lambda: ClosedLoop(voltage).run(r))

    run(100)
    _, p1, _ = run(6000)
    _, p2, _ = run(12_000)
    assert (p2 - p1) / 6000 <= 6 * F64 + 8


def test_chunked_block_outputs_are_the_whole_run_bit_for_bit(voltage, monkeypatch):
    """BlockSimulator.outputs, by chunks of 3 blocks (the last one overlapping), and in one
    product for a run shorter than a chunk: run's y, every column or some."""
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 3)
    sim = BlockSimulator(linear_loop(voltage, "pvpf", 2000.0), 64)
    rng = np.random.default_rng(7)
    for n in (1, 63, 64, 65, 192, 193, 64 * 7 + 5, 3000):
        u = rng.standard_normal((n, 2))
        y = sim.run(u)[0]
        assert np.array_equal(sim.outputs(u), y), n
        assert np.array_equal(sim.outputs(u, [2, 6]), y[:, [2, 6]]), n


def test_the_linear_reference_holds_the_drive_once_and_not_every_output(voltage):
    """linear_dx (the reference of the hysteresis width): at its peak the drive twice (without NaN,
    in blocks) and d_x, not the ten outputs of the linear loop."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal((60_000, 2))
    _, peak = per_sample(lambda n: linear_dx(voltage, u[:n]), 20_000, 60_000)
    assert peak <= 2 * 2 * F64 + F64 + 4


# --- a recording read back -----------------------------------------------------------------------


def write_recording(path, n: int, sender: int = 5, chunk_size: int = 1 << 16) -> str:
    """A recording of n samples, drive and measurement, one sender, in order."""
    w = McapWriter(str(path), "zstd", chunk_size, force=True)
    cd = w.add_topic("/drive", "piezo_scanner_msgs/msg/DriveCommand", qos_yaml(True, False, 10))
    cm = w.add_topic(
        "/measurement", "piezo_scanner_msgs/msg/Measurement", qos_yaml(True, False, 10)
    )
    for k in range(n):
        sec, ns = wire.stamp_of(k, 20_000.0)
        t = sec * 1_000_000_000 + ns
        w.write(cd, wire.pack_drive(k, sec, ns, 1e-3 * k, -1e-3 * k, sender), t, t, k)
        w.write(cm, wire.pack_measurement(k, sec, ns, 0.1, 0.2, 1e-9 * k, 0.0, sender), t, t, k)
    w.finish()
    return str(path)


N1, N2 = 4000, 12_000  # the two lengths of the recordings


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return {n: write_recording(d / f"r{n}.mcap", n) for n in (100, N1, N2)}


def test_iter_raw_holds_one_chunk_and_no_message_per_message(recordings):
    """Chunk after chunk: a few bytes a sample (the chunk index), not the 104 of its two
    messages' CDR, nor their Message records (mcap's own iter_messages keeps them all)."""

    def read(n):
        for _ in iter_raw(recordings[n]):
            pass

    _, peak = per_sample(read, N1, N2)
    assert peak <= 8, f"{peak:.1f} bytes a sample"


def _read(path):
    rec = load(path)
    rec.samples()  # (its arrays dropped: the peak of the join counts them)
    return rec


def test_a_recording_is_read_into_its_rows_and_no_more(recordings):
    """load holds rows of 3 and 5 float64 a sample (index and values; the arrays' slack of 1/16);
    at the peak of load and samples(), also the index columns, the joined u and m, and the indices
    as int64."""
    rows = (3 + 5) * F64
    held, peak = per_sample(lambda n: _read(recordings[n]), N1, N2)
    assert held <= rows * 17 / 16 + 2, f"{held:.1f} bytes a sample held"
    assert peak <= (rows + 2 * F64) * 17 / 16 + (2 + 4) * F64 + 2 * F64 + 4, f"{peak:.1f}"


def _join_by_dicts(copies: list) -> tuple[dict, object, int, int]:
    """The join of load's docstring, written with dicts and sets: ``copies`` the valid (sender,
    sample, values) of one topic in file order; (sample -> values, loop senders as load gives
    them, duplicates, foreign)."""
    stores, dups = {}, {}
    for pos, (s, k, v) in enumerate(copies):
        st = stores.setdefault(s, {})
        if k in st:
            dups[s] = dups.get(s, 0) + 1
        else:
            st[k] = (pos, v)
    chosen, covered = [], set()
    for s in sorted(stores, key=lambda s: len(stores[s]), reverse=True):
        fresh = set(stores[s]) - covered
        if not chosen or (
            len(stores[s]) - len(fresh) <= OVERLAP * len(stores[s])
            and min(fresh) <= max(covered) + 1 + JOIN_SLACK
            and max(fresh) - min(fresh) < 2 * len(fresh) + JOIN_SLACK
        ):
            chosen.append(s)
            covered |= set(stores[s])
    loop = sorted(chosen, key=lambda s: min(stores[s]))
    merged, extra = {}, 0
    for s in loop:
        for k, (pos, v) in stores[s].items():
            if k in merged:
                extra += 1
                merged[k] = min(merged[k], (pos, v))
            else:
                merged[k] = (pos, v)
    foreign = sum(len(stores[s]) + dups.get(s, 0) for s in stores if s not in loop)
    senders = (loop[0] if len(loop) == 1 else tuple(loop)) if loop else None
    return (
        {k: v for k, (_, v) in merged.items()},
        senders,
        sum(dups.get(s, 0) for s in loop) + extra,
        foreign,
    )


@pytest.mark.parametrize("seed", range(12))
def test_load_joins_the_copies_as_dicts_and_sets_do(tmp_path, seed):
    """Restarted senders, a rogue, a second node, retransmissions (some with other values), NaN,
    shuffled rows: load's arrays, senders, duplicates, rejected and foreign copies are those of the
    join written with dicts and sets."""
    rng = random.Random(seed)
    n = rng.randint(50, 1500)
    loop, new, rogue, second = (rng.getrandbits(64) for _ in range(4))
    restart = rng.randint(5, n) if seed % 2 else None
    msgs = []  # (topic, sender, k, values)
    for k in range(n):
        s = loop if restart is None or k < restart else new
        d = (rng.uniform(-1, 1), rng.uniform(-1, 1))
        m = tuple(rng.uniform(-1, 1) for _ in range(4))
        if rng.random() < 0.03:
            d = (math.nan, d[1])
        if rng.random() < 0.98:
            msgs.append(("drive", s, k, d))
        if rng.random() < 0.98:
            msgs.append(("measurement", s, k, m))
        if rng.random() < 0.05:
            msgs.append(("drive", s, k, (d[0] + rng.choice([0.0, 1e-3]), d[1])))
        if rng.random() < 0.1:
            msgs.append(("drive", rogue, k, (0.5, 0.5)))
            msgs.append(("measurement", rogue, k, (0.1, 0.1, 0.0, 0.0)))
    if restart is not None:
        msgs += [("drive", new, k, (0.25, 0.0)) for k in range(max(0, restart - 3), restart)]
    if seed % 3 == 0:
        rng.shuffle(msgs)
    if seed % 4 == 1:
        msgs += [("drive", second, k, (0.1, 0.2)) for k in range(n)]
    w = McapWriter(str(tmp_path / "r.mcap"), "zstd", 1 << 14)
    cid = {
        t: w.add_topic(f"/{t}", f"piezo_scanner_msgs/msg/{ty}", qos_yaml(True, False, 10))
        for t, ty in (("drive", "DriveCommand"), ("measurement", "Measurement"))
    }
    pack = {"drive": wire.pack_drive, "measurement": wire.pack_measurement}
    for i, (t, s, k, v) in enumerate(msgs):
        w.write(cid[t], pack[t](k, 0, 0, *v, s), 10**18 + i, i, i)
    w.finish()
    rec = load(str(tmp_path / "r.mcap"))
    for t, width in (("drive", 2), ("measurement", 4)):
        valid = [(s, k, v) for tt, s, k, v in msgs if tt == t and all(map(math.isfinite, v))]
        rows, senders, dups, foreign = _join_by_dicts(valid)
        want = np.array([(k, *rows[k]) for k in sorted(rows)], float).reshape(-1, 1 + width)
        got = getattr(rec, t)
        assert got.shape == want.shape and np.array_equal(got, want), t
        assert rec.senders[t] == senders, t
        assert rec.duplicates[t] == dups and rec.foreign[t] == foreign, t
        assert rec.rejected[t] == sum(1 for m in msgs if m[0] == t) - len(valid), t


# --- analyze of a recording, streamed ------------------------------------------------------------


SCAN1, SCAN2 = 100_000, 500_000  # the two lengths of the scans analyzed


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    return {n: write_scan(d / f"s{n}.mcap", n) for n in (20_000, SCAN1, SCAN2)}


def test_analyze_holds_nothing_per_sample(scans):
    """analyze reads a recording in two passes, chunk by chunk (recordings/stream_read.py): a
    window of samples, the metrics' sums (a few numbers a scan line) and runs of sample indices;
    well under a byte a sample, held or at the peak, against load's 100 and more (the test above).
    Its figures are those of the recording read whole."""
    from piezo_scanner.recordings.analysis import analyze, analyze_loaded

    assert analyze(scans[20_000]) == analyze_loaded(scans[20_000])  # (imports and caches too)
    h1, p1, m1 = traced(lambda: analyze(scans[SCAN1]))
    h2, p2, m2 = traced(lambda: analyze(scans[SCAN2]))
    held, peak = (h2 - h1) / (SCAN2 - SCAN1), (p2 - p1) / (SCAN2 - SCAN1)
    assert m2["samples"] == SCAN2 and m2["tracking"]["lines"] > 1000 and m2["skipped"] is None
    assert held < 1.0 and peak < 1.0, (held, peak)
