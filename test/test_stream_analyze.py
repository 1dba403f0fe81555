"""`analyze` reads a recording chunk by chunk (recordings/stream_read.py) and gives what reading it
whole gives (analysis.analyze_loaded: read.load, then the metrics over its arrays), to the bit and
to the count: on the example bags, a split recording, recordings with gaps (with and without
--allow-gaps), zero drives, foreign and malformed messages, damaged chunks, a run-time change of
the scan and of the controller (several regimes), a killed writer's file, the offline simulator's
layout, and copies of a bag with its messages dropped, copied, altered, reordered and resent by
other senders at random. The vectorized reading of a chunk's records (mcap_reader.chunk_runs) is
checked against the record-by-record one, and the runs of sample indices (sample_runs) against
numpy's set operations."""

import glob
import json
import math
import random
import struct

import numpy as np
import pytest
from common import KINDS, copy_recording, mcap_contents, resplit, rogue_edit

from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import reference_block_cdr, unpack_reference_block
from piezo_scanner.recordings import mcap_reader, ros2_profile
from piezo_scanner.recordings.analysis import analyze, analyze_loaded
from piezo_scanner.recordings.bagset import recording_files
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.read import JOIN_SLACK, OVERLAP, loop_senders
from piezo_scanner.recordings.sample_runs import SampleRuns

BAG = "bags/pvpf.mcap"  # 5000 samples, 0.25 s simulated, PVPF with closed-loop feed-forward


def outcome(fn, path, **kw):
    """``fn(path, **kw)``, or ('refused', exception type, its text)."""
    try:
        return fn(str(path), **kw)
    except Exception as exc:  # noqa: BLE001 - the two paths refuse alike
        return ("refused", type(exc).__name__, str(exc))


def same(path, **kw):
    """The streamed analyze of ``path`` is the whole-array one, figures, counts and refusals; it is
    returned."""
    got, want = outcome(analyze, path, **kw), outcome(analyze_loaded, path, **kw)
    assert got == want, _difference(got, want)
    return got


def _difference(got, want) -> str:
    if isinstance(got, dict) and isinstance(want, dict):
        keys = [k for k in {**want, **got} if got.get(k, "?") != want.get(k, "?")]
        return "; ".join(f"{k}: {got.get(k, '?')} != {want.get(k, '?')}" for k in keys)[:3000]
    return f"{got} != {want}"[:3000]


def _sample(data: bytes) -> int:
    return struct.unpack_from("<Q", data, 4)[0]


def write(dst, rows, meta, types: dict, chunk_size: int = 1 << 20) -> str:
    """A recording of ``rows`` (topic, data, log, publish) in this order, with the metadata records
    ``meta`` [(name, record)] and the topics' types ``types`` (topic -> type name)."""
    w = McapWriter(str(dst), chunk_size=chunk_size, force=True)
    qos = ros2_profile.qos_yaml(True, False, 10)
    cids = {}
    for i, (topic, data, log, pub) in enumerate(rows):
        if topic not in cids:
            cids[topic] = w.add_topic(topic, types[topic], qos)
        w.write(cids[topic], data, log, pub, i)
    for name, m in meta:
        if name != "rosbag2":
            w.metadata(name, m)
    w.finish()
    return str(dst)


@pytest.fixture(scope="module")
def bag():
    """(rows (topic, data, log, publish), metadata records, topic types) of BAG."""
    summary, rows, meta = mcap_contents(BAG)
    types = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    types["/zero_drive"] = "piezo_scanner_msgs/msg/DriveCommand"
    return [r[:4] for r in rows], meta, types


def _senders(rows) -> dict:
    """topic -> the sender of its first per-sample message."""
    out = {}
    for topic, data, _, _ in rows:
        if topic in ("/drive", "/measurement") and topic not in out:
            out[topic] = struct.unpack_from("<Q", data, len(data) - 8)[0]
    return out


# --- recordings of every kind ---------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(glob.glob("bags/*.mcap")))
def test_the_example_bags(path):
    m = same(path)
    assert isinstance(m, dict) and m["damaged"] == []


def test_another_scan_frequency():
    same(BAG, frequency_hz=20.0)
    same(BAG, frequency_hz=7.0)  # (refused: it does not divide the loop rate)


def test_a_split_recording(tmp_path):
    w = resplit(BAG, str(tmp_path / "s.mcap"), chunk_size=1 << 14, max_bag_duration_s=0.06)
    assert same(w.path) == analyze_loaded(BAG)


@pytest.mark.parametrize("keep", [300, 2 / 3])
def test_a_split_recording_whose_writer_was_killed(tmp_path, keep):
    """Its last file cut short: before its first complete chunk (it adds nothing), or after some
    (read up to its last complete chunk)."""
    w = resplit(BAG, str(tmp_path / "k.mcap"), chunk_size=1 << 13, max_bag_duration_s=0.1)
    last = recording_files(w.path)[-1]
    with open(last, "rb") as fh:
        data = fh.read()
    with open(last, "wb") as fh:
        fh.write(data[: keep if isinstance(keep, int) else int(len(data) * keep)])
    same(w.path)
    m = same(w.path, allow_gaps=True)
    assert m["recovered"] is True


def test_a_recording_of_the_layout_without_sender_id_is_refused_alike(tmp_path):
    path = str(tmp_path / "old.mcap")
    copy_recording(BAG, path, lambda t, d: [d[:-8]] if t == "/drive" else [d])
    refused = same(path)
    assert refused[0] == "refused" and "regenerate it" in refused[2]
    copy_recording(BAG, path, lambda t, d: [d, d[:-8]] if t == "/drive" else [d])
    assert same(path)["malformed"]["drive"] == 5000  # fewer than the readable ones: malformed


@pytest.mark.parametrize("topic", ["/measurement", "/drive", "/reference", "both"])
def test_gaps_refused_and_allowed(tmp_path, bag, topic):
    rows, meta, types = bag

    def dropped(t, data):
        if topic == "/reference":
            return t == topic and _sample(data) in (2000, 4000)
        if t not in (("/drive", "/measurement") if topic == "both" else (topic,)):
            return False
        k = _sample(data)
        return 1500 <= k < 1700 or (t == "/drive" and 3333 <= k < 3340)

    path = write(tmp_path / "gap.mcap", [r for r in rows if not dropped(*r[:2])], meta, types)
    refused = same(path)
    assert refused[0] == "refused" and "--allow-gaps" in refused[2]
    m = same(path, allow_gaps=True)
    assert m["skipped"] is not None and "tracking" in m


def test_zero_drives(tmp_path, bag):
    """The plant drove samples 1200-1260 and 4100 zero (its controller's drives came late, or never
    for some): the drives are zero there."""
    rows, meta, types = bag
    plant = _senders(rows)["/measurement"]
    out = []
    for topic, data, log, pub in rows:
        k = _sample(data) if topic in ("/drive", "/measurement") else None
        if topic == "/drive" and (1200 <= k <= 1260 or k == 4100):
            out.append(("/zero_drive", wire.pack_drive(k, 0, 0, 0.0, 0.0, plant), log, pub))
            if k % 3 == 0:
                continue  # the controller's drive never came
        out.append((topic, data, log, pub))
    path = write(tmp_path / "zero.mcap", out, meta, types)
    m = same(path)
    assert m["zero_driven"] == [[1200, 1260], [4100, 4100]]
    assert m["hysteresis_width_pct"] != analyze_loaded(BAG)["hysteresis_width_pct"]


def test_foreign_and_malformed_messages(tmp_path):
    path = str(tmp_path / "rogue.mcap")
    copy_recording(BAG, path, rogue_edit(list(KINDS), {}))
    m = same(path)
    assert m["foreign"]["drive"] and m["malformed"]["reference"]


def test_damaged_chunks(tmp_path):
    """Byte flips inside the chunks of a copy in small chunks: each gives what load gives (the
    chunk skipped and named, or the file refused), with and without --allow-gaps."""
    path = tmp_path / "chunked.mcap"
    copy_recording(BAG, str(path), chunk_size=1 << 14)
    data = path.read_bytes()
    with open(path, "rb") as fh:
        from mcap.reader import make_reader

        chunks = make_reader(fh).get_summary().chunk_indexes
    rng = np.random.default_rng(25)
    named = 0
    for i in range(16):
        c = chunks[int(rng.integers(len(chunks)))]
        bad = bytearray(data)
        bad[int(c.chunk_start_offset + rng.integers(0, c.chunk_length))] ^= int(
            rng.integers(1, 256)
        )
        flipped = tmp_path / f"flip{i}.mcap"
        flipped.write_bytes(bytes(bad))
        same(flipped)
        m = same(flipped, allow_gaps=True)
        named += isinstance(m, dict) and bool(m["damaged"])
    assert named >= 8


def test_a_killed_writers_file(tmp_path):
    path = tmp_path / "full.mcap"
    copy_recording(BAG, str(path), chunk_size=1 << 14)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    m = same(cut, allow_gaps=True)
    assert m["recovered"] is True


def test_the_offline_simulators_layout(tmp_path):
    """`simulate --out x.mcap` writes every reference block first, then the samples."""
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.write import save_run
    from piezo_scanner.scan.spec import ScanSpec

    spec = ScanSpec(duration_s=0.3, controller="pvpf", feedforward="closed-loop")
    res, m = simulate(InstrumentConfig.load("voltage"), spec, "stepped")
    path = save_run(str(tmp_path / "off.mcap"), res, {"spec": spec.__dict__, "metrics": m})
    got = same(path)
    assert got["tracking"] == m["tracking"] and got["samples"] == len(res.t)


def test_a_scan_change_and_a_controller_switch_make_three_regimes(tmp_path, bag):
    """The amplitude changed from 30 to 20 V from block 2000 on (the event's hint a block late) and
    the controller switched off at sample 3456 (its status says so): three regimes, each with its
    figures."""
    import piezo_scanner_msgs.msg as msgs
    from rclpy.serialization import serialize_message

    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.recordings.read import load, run_info_of
    from piezo_scanner.scan.params import spec_from_params
    from piezo_scanner.scan.reference import ReferenceGenerator

    rows, meta, types = bag
    rec = load(BAG)
    ov = run_info_of(rec.metadata)["overrides"]
    old = spec_from_params(ov)
    new = spec_from_params({**ov, "scan.amplitude": 20.0})
    new.frame_s, new.controller = old.frame_s, old.controller
    gen = ReferenceGenerator(InstrumentConfig.load("voltage"), new)
    out = []
    for topic, data, log, pub in rows:
        if topic == "/reference":
            b = unpack_reference_block(data)
            if b.start_sample >= 2000:
                rx, ry, _, d = gen.block(b.start_sample, len(b.x))
                data = reference_block_cdr(
                    b.start_sample, b.rate_hz, b.feedforward, b.last, rx, ry, d, b.sender_id
                )
        out.append((topic, data, log, pub))
    status = msgs.ScannerStatus(
        node="pvpf_controller",
        mode="running",
        sample=3500,
        controller_enabled=False,
        controller_switch_sample=3456,
    )
    out.append(("/status", serialize_message(status), out[-1][2] + 1, out[-1][3]))
    events = [
        {
            "node": "/raster_generator",
            "changed": {"scan.amplitude": 20.0},
            "sample_seen": 2900,
            "first_block_after": 3000,
        },
        {"node": "/pvpf_controller", "changed": {"controller.enabled": False}, "sample_seen": 3600},
    ]
    graph = dict(dict(meta)["piezo_scanner.graph"], parameter_events=json.dumps(events))
    meta = [(n, graph if n == "piezo_scanner.graph" else m) for n, m in meta]
    path = write(tmp_path / "regimes.mcap", out, meta, types)
    m = same(path)
    assert [(r["first_sample"], r["last_sample"]) for r in m["regimes"]] == [
        (0, 1999),
        (2000, 3455),
        (3456, 4999),
    ]
    assert "tracking" in m["regimes"][2] and "mixes 3 regimes" in m["warning"]
    same(path, allow_gaps=True, frequency_hz=40.0)


# --- copies of the bag altered at random -----------------------------------------------------


def _altered(rows, seed: int):
    """The bag's rows with, at random: samples dropped, copies resent (some altered, some NaN,
    some beyond the limits), a rogue and a second node sending the loop's samples, a controller
    restarted under a new id (resending from behind), the reference resent by a rogue generator,
    duplicate and overlapping blocks, zero drives, and the order shuffled locally or throughout."""
    rng = random.Random(seed)
    ids = _senders(rows)
    rogue, second, restarted = (rng.getrandbits(63) or 1 for _ in range(3))
    restart = rng.randint(500, 4500) if seed % 2 else None
    out = []
    for topic, data, log, pub in rows:
        if topic not in ("/drive", "/measurement", "/reference"):
            out.append((topic, data, log, pub))
            continue
        if topic == "/reference":
            b = unpack_reference_block(data)
            out.append((topic, data, log, pub))
            if rng.random() < 0.3:  # a copy, or a block overlapping it from a later start
                shift = rng.choice([0, 0, 250])
                part = slice(shift, len(b.x))
                d = b.desired_dx[part].copy()
                if rng.random() < 0.1:
                    d[3] = math.nan
                cdr = reference_block_cdr(
                    b.start_sample + shift,
                    b.rate_hz,
                    "none",
                    False,
                    b.x[part],
                    b.y[part],
                    d,
                    b.sender_id,
                )
                out.append((topic, cdr, log + 1, pub))
            if rng.random() < 0.2:
                cdr = reference_block_cdr(
                    b.start_sample, b.rate_hz, "none", False, b.x, b.y, b.desired_dx * 2, rogue
                )
                out.append((topic, cdr, log + 2, pub))
            continue
        k = _sample(data)
        drive = topic == "/drive"
        if drive and restart is not None and k >= restart:
            k0, sec, ns, x, y, _ = wire.unpack_drive(data)
            data = wire.pack_drive(k0, sec, ns, x, y, restarted)
            if k == restart:  # the new node's first drive, from behind
                out.append((topic, wire.pack_drive(k - 2, sec, ns, 0.1, 0.0, restarted), log, pub))
        r = rng.random()
        if seed % 4 == 3 and r < 0.0006:
            continue  # lost
        if r < 0.01:  # a NaN copy ahead of the real one
            bad = bytearray(data)
            struct.pack_into("<d", bad, 20, math.nan)
            out.append((topic, bytes(bad), log, pub))
        elif r < 0.015:  # a copy beyond the limits ahead of the real one
            bad = bytearray(data)
            struct.pack_into("<d", bad, 20, 1e9)
            out.append((topic, bytes(bad), log, pub))
        out.append((topic, data, log, pub))
        if rng.random() < 0.02:  # retransmitted, its value altered
            again = bytearray(data)
            struct.pack_into("<d", again, 20, struct.unpack_from("<d", again, 20)[0] + 1e-3)
            out.append((topic, bytes(again), log + 1, pub))
        if rng.random() < 0.05:  # a rogue's copy
            again = bytearray(data)
            struct.pack_into("<Q", again, len(again) - 8, rogue)
            struct.pack_into("<d", again, 20, 0.5)
            out.append((topic, bytes(again), log + 1, pub))
        if seed % 4 == 1 and drive:  # a second node sending every drive
            again = bytearray(data)
            struct.pack_into("<Q", again, len(again) - 8, second)
            out.append((topic, bytes(again), log + 1, pub))
        if drive and rng.random() < 0.004:  # the plant drove it zero
            plant = ids["/measurement"]
            out.append(("/zero_drive", wire.pack_drive(k, 0, 0, 0.0, 0.0, plant), log, pub))
    if seed % 3 == 0:
        rng.shuffle(out)
    elif seed % 3 == 1:  # shuffled within stretches of 700 messages
        parts = [out[i : i + 700] for i in range(0, len(out), 700)]
        out = [x for part in parts for x in rng.sample(part, len(part))]
    return out


@pytest.mark.parametrize(
    "seed, window", [(s, 1024) for s in range(12)] + [(s, None) for s in range(4)]
)
def test_copies_altered_at_random(tmp_path, bag, seed, window, monkeypatch):
    """(window: the second pass's first window, small enough to wrap around and to grow when the
    messages of a sample lie far apart)"""
    from piezo_scanner.recordings import stream_read

    if window is not None:
        monkeypatch.setattr(stream_read, "WINDOW", window)
    rows, meta, types = bag
    rows = _altered(rows, seed)
    if seed % 5 == 2:  # no senders named: the loop's senders chosen by their samples
        meta = [(n, _unnamed(m)) for n, m in meta]
    path = write(
        tmp_path / "r.mcap",
        rows,
        meta,
        types,
        chunk_size=random.Random(seed).choice([1 << 12, 1 << 14, 1 << 20]),
    )
    same(path)
    m = same(path, allow_gaps=True)
    assert isinstance(m, dict), m


def _unnamed(record: dict) -> dict:
    if "run_info" not in record:
        return record
    info = json.loads(record["run_info"])
    info["overrides"] = {
        k: v for k, v in info.get("overrides", {}).items() if not k.startswith("senders.")
    }
    return dict(record, run_info=json.dumps(info))


def test_a_recording_without_metadata(tmp_path, bag):
    """No config recorded (no limits), no senders named, no statuses decoded by name."""
    rows, _, types = bag
    path = write(tmp_path / "bare.mcap", _altered(rows, 7), [], types)
    same(path, allow_gaps=True)


# --- the pieces -------------------------------------------------------------------------------


def test_chunk_runs_reads_the_records_chunk_messages_reads(tmp_path):
    """The same messages, and for records with flipped bytes the same BadChunk, as the
    record-by-record reading."""
    from mcap.reader import make_reader

    path = str(tmp_path / "c.mcap")
    copy_recording(BAG, path, rogue_edit(list(KINDS), {}), chunk_size=1 << 15)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        names = {c: (ch.topic, "") for c, ch in summary.channels.items()}
        raws = []
        for index in summary.chunk_indexes[:6]:
            fh.seek(index.chunk_start_offset)
            raws.append(mcap_reader.read_chunk(fh.read(index.chunk_length), index))

    def rows(raw, parse):
        try:
            got = parse(raw, names)
        except mcap_reader.BadChunk as exc:
            return str(exc)
        if isinstance(got, list):
            return got
        out = []
        for off, count, length in got.runs:
            v = mcap_reader.run_records(got.records, off, count, length)
            for i in range(count):
                data = mcap_reader.run_data(got.records, off, length, i)
                out.append((int(v["channel"][i]), int(v["log"][i]), int(v["publish"][i]), data))
        assert len(got) == len(out)
        return out

    rng = np.random.default_rng(5)
    for raw in raws:
        assert rows(raw, mcap_reader.chunk_runs) == rows(raw, mcap_reader.chunk_messages)
        for _ in range(150):
            bad = bytearray(raw[: int(rng.integers(len(raw) // 2, len(raw) + 1))])
            for _ in range(int(rng.integers(1, 3))):
                bad[int(rng.integers(len(bad)))] ^= int(rng.integers(1, 256))
            bad = bytes(bad)
            assert rows(bad, mcap_reader.chunk_runs) == rows(bad, mcap_reader.chunk_messages)


def _loop_senders_numpy(stores: dict) -> list:
    """read.loop_senders' rule written with numpy's set operations on sorted arrays."""
    chosen, covered = [], np.zeros(0, np.uint64)
    for s in sorted(stores, key=lambda s: len(stores[s]), reverse=True):
        idx = np.asarray(stores[s], np.uint64)
        fresh = idx[~np.isin(idx, covered)]
        if not chosen or (
            idx.size - fresh.size <= OVERLAP * idx.size
            and int(fresh[0]) <= int(covered[-1]) + 1 + JOIN_SLACK
            and int(fresh[-1]) - int(fresh[0]) < 2 * fresh.size + JOIN_SLACK
        ):
            chosen.append(s)
            covered = np.union1d(covered, idx)
    return sorted(chosen, key=lambda s: stores[s][0])


@pytest.mark.parametrize("seed", range(4))
def test_sample_runs_are_numpys_sets(seed):
    rng = np.random.default_rng(seed)
    for _ in range(300):
        stores = {}
        for _ in range(int(rng.integers(1, 6))):
            n = int(rng.integers(1, 3000))
            kind = int(rng.integers(4))
            if kind == 0:  # a stretch
                a = np.arange(n) + int(rng.integers(0, 3000))
            elif kind == 1:  # scattered
                a = rng.choice(6000, size=min(n, 6000), replace=False)
            elif kind == 2:  # every second or third sample, far on
                a = np.arange(n) * int(rng.integers(1, 4)) + int(rng.integers(0, 300_000))
            else:  # a few from behind, then a stretch
                a = np.concatenate([np.arange(50), np.arange(1000, 1000 + n)])
            stores[int(rng.integers(1, 10**6))] = np.unique(a).astype(np.uint64)
        assert loop_senders(stores) == _loop_senders_numpy(stores)
        arrays = list(stores.values())
        a, b = arrays[0], arrays[-1]
        ra, rb = SampleRuns.of(a), SampleRuns.of(b)
        assert ra.size == a.size and rb.size == b.size
        assert ra.minus(rb).runs() == SampleRuns.of(np.setdiff1d(a, b)).runs()
        union = SampleRuns.of(np.union1d(a, b))
        assert ra.union(rb).runs() == union.runs()
        pieces = SampleRuns()  # added in pieces, in any order
        for p in np.array_split(rng.permutation(np.union1d(a, b)), int(rng.integers(1, 8))):
            pieces.add(np.unique(p))
        assert pieces.runs() == union.runs()
        n = int(rng.integers(0, 8000))
        present = np.zeros(n, bool)
        present[a[a < n].astype(np.int64)] = True
        miss = np.flatnonzero(~present)
        assert sum(y - x + 1 for x, y in ra.gaps(n)) == miss.size
        assert [k for x, y in ra.gaps(n) for k in range(x, y + 1)] == miss.tolist()
