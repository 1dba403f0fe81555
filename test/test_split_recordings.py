"""Split recordings (recordings/bagset.py): a directory of NAME_i.mcap files and rosbag2's
metadata.yaml, split by simulated time or by size between messages, read as one recording by load,
analyze and replay; each file passes the rosbag2 checks of a single file."""

import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from common import resplit
from mcap.reader import make_reader

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.loop import wire
from piezo_scanner.recordings.bagset import SplitWriter, recording_files
from piezo_scanner.recordings.read import load
from piezo_scanner.recordings.ros2_profile import qos_yaml

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
EXAMPLE = "bags/pvpf.mcap"  # 5000 samples, 0.25 s simulated
MEASUREMENT = "piezo_scanner_msgs/msg/Measurement"


from common import analyze_as_loaded  # noqa: E402


def messages(path: str) -> list:
    """(topic, data, log time, publish time) of every message of ``path``, in file order."""
    with open(path, "rb") as fh:
        return [
            (ch.topic, m.data, m.log_time, m.publish_time)
            for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)
        ]


def index_of(directory: str) -> dict:
    with open(os.path.join(directory, "metadata.yaml"), encoding="utf-8") as fh:
        return yaml.safe_load(fh)["rosbag2_bagfile_information"]


def check_set(directory: str) -> list:
    """Each file passes the rosbag2 checks of a single file (test_rosbag2_records.check_rosbag2),
    and metadata.yaml is rosbag2's index of them all: the files in order, each as its own record
    describes it, the topics' counts summed. The files' messages, in order."""
    from common import BAG_KEYS, check_rosbag2

    files = recording_files(directory)
    name = os.path.basename(directory)
    assert [os.path.basename(f) for f in files] == [f"{name}_{i}.mcap" for i in range(len(files))]
    bag = index_of(directory)
    assert set(bag) == BAG_KEYS and bag["version"] == 9 and bag["storage_identifier"] == "mcap"
    assert bag["relative_file_paths"] == [os.path.basename(f) for f in files]
    out, counts, entries = [], {}, []
    for f in files:
        own, _, msgs = check_rosbag2(f)
        entries += own["files"]
        for t in own["topics_with_message_count"]:
            name = t["topic_metadata"]["name"]
            counts[name] = counts.get(name, 0) + t["message_count"]
        out += messages(f)
    assert bag["files"] == entries
    assert bag["message_count"] == sum(e["message_count"] for e in entries) == len(out)
    got = {
        t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]
    }
    assert got == counts
    logs = [log for _, _, log, _ in out]
    assert bag["starting_time"]["nanoseconds_since_epoch"] == min(logs)
    assert bag["duration"]["nanoseconds"] == max(logs) - min(logs)
    return out


def test_a_split_by_duration_holds_every_message_once_in_order_and_reads_as_the_file(tmp_path):
    from piezo_scanner.recordings.analysis import analyze

    out = str(tmp_path / "scan.mcap")
    w = resplit(EXAMPLE, out, max_bag_duration_s=0.06)
    d = str(tmp_path / "scan")
    assert w.path == d and not os.path.exists(out)
    assert sorted(os.listdir(d)) == ["metadata.yaml"] + [f"scan_{i}.mcap" for i in range(5)]
    # every message once, in the order written, none cut or lost at a split
    assert check_set(d) == messages(EXAMPLE)
    # a file begins with the first drive or measurement of its window of 0.06 s
    for i, f in enumerate(recording_files(d)):
        stamps = [pub for t, _, _, pub in messages(f) if t in ("/drive", "/measurement")]
        assert i * 60_000_000 <= stamps[0] < (i + 1) * 60_000_000
        assert max(stamps) < (i + 1) * 60_000_000
    one, split = load(EXAMPLE), load(d)
    assert np.array_equal(one.drive, split.drive)
    assert np.array_equal(one.measurement, split.measurement)
    assert split.counts == one.counts and not split.recovered
    assert split.duplicates == {"drive": 0, "measurement": 0, "reference": 0}
    for name in ("piezo_scanner.recording", "piezo_scanner.parameters"):
        assert split.metadata[name] == one.metadata[name]
    assert analyze(d) == analyze(EXAMPLE)  # the same figures, to the bit
    for path in (os.path.join(d, "metadata.yaml"), d + os.sep):  # its index, or the directory
        assert np.array_equal(load(path).measurement, one.measurement)


def test_a_split_by_size_keeps_each_file_near_the_limit(tmp_path):
    from piezo_scanner.recordings.analysis import analyze

    w = resplit(EXAMPLE, str(tmp_path / "s.mcap"), chunk_size=1 << 14, max_bag_size_mb=0.1)
    files = recording_files(w.path)
    assert len(files) >= 3
    sizes = [os.path.getsize(f) for f in files]
    assert all(s >= 100_000 for s in sizes[:-1]), sizes  # each but the last reached the limit
    for f in files:  # and its chunks went past it by less than the two the writer has open
        with open(f, "rb") as fh:
            chunks = make_reader(fh).get_summary().chunk_indexes
        data = sum(c.chunk_length + c.message_index_length for c in chunks)
        assert data < 100_000 + 2 * (1 << 14), (f, data)
    assert check_set(w.path) == messages(EXAMPLE)
    assert analyze(w.path) == analyze(EXAMPLE)


def _measurements(ks, rate=20000.0) -> bytes:
    return b"".join(
        wire.pack_measurement(k, *wire.stamp_of(k, rate), 1.0, 2.0, k * 1e-9, 0.0) for k in ks
    )


def test_a_batch_is_split_between_its_messages_where_its_stamps_enter_a_window(tmp_path):
    """write_batch (the recorder's per-sample path): a batch spanning three windows is written in
    three parts, each into its file, every message once."""
    w = SplitWriter(str(tmp_path / "b"), max_bag_duration_s=0.001)  # 20 samples a window
    cid = w.add_topic("/measurement", MEASUREMENT, qos_yaml(True, False, 10), timeline=True)
    size = wire.MEASUREMENT.size
    stamps = np.array([k * 50_000 for k in range(50)], np.int64)  # 20 kHz: 50 us a sample
    w.write_batch(cid, _measurements(range(50)), size, stamps, stamps, 0)
    w.write(cid, _measurements([50]), 2_500_000, 2_500_000, 50)  # the same window
    w.write(cid, _measurements([60]), 3_000_000, 3_000_000, 51)  # the next: one more file
    w.finish()
    files = recording_files(w.path)
    per_file = [[wire.unpack_measurement(d)[0] for _, d, _, _ in messages(f)] for f in files]
    assert per_file == [list(range(0, 20)), list(range(20, 40)), list(range(40, 51)), [60]]
    assert load(w.path).measurement[:, 0].tolist() == list(range(51)) + [60]
    check_set(w.path)


def test_an_existing_set_is_refused_and_replaced_whole_with_force(tmp_path):
    out = str(tmp_path / "r.mcap")
    w = resplit(EXAMPLE, out, max_bag_duration_s=0.03)  # 9 files
    assert len(recording_files(w.path)) == 9
    with pytest.raises(PiezoScannerError) as exc:
        SplitWriter(out, max_bag_duration_s=0.1)
    assert str(exc.value) == (
        f"parameter 'output': {w.path} holds a recording (accepted: a new directory, or force / "
        "--force)"
    )
    w = resplit(EXAMPLE, out, max_bag_duration_s=0.1)  # force: none of the 9 old files stays
    assert sorted(os.listdir(w.path)) == ["metadata.yaml", "r_0.mcap", "r_1.mcap", "r_2.mcap"]
    assert check_set(w.path) == messages(EXAMPLE)


def test_a_set_whose_writer_stopped_reads_up_to_the_last_complete_chunk(tmp_path):
    """A recorder killed after a split: metadata.yaml lists the finished files, and the reader
    also reads the file it had opened, up to its last complete chunk (recovered)."""
    w = SplitWriter(str(tmp_path / "k"), chunk_size=1024, max_bag_duration_s=0.005)
    cid = w.add_topic("/measurement", MEASUREMENT, qos_yaml(True, False, 10), timeline=True)
    for k in range(250):  # 100 samples a file
        stamp = k * 50_000
        w.write(cid, _measurements([k]), stamp, stamp, k)
    w.abandon()  # as a SIGKILL leaves it: the last file without its pending chunk and summary
    assert index_of(w.path)["relative_file_paths"] == ["k_0.mcap", "k_1.mcap"]
    assert len(recording_files(w.path)) == 3
    rec = load(w.path)
    assert rec.recovered
    k = rec.measurement[:, 0]
    assert 200 < len(k) < 250 and np.array_equal(k, np.arange(len(k)))


def test_a_last_file_without_a_complete_chunk_adds_nothing(tmp_path):
    w = SplitWriter(str(tmp_path / "e"), max_bag_duration_s=0.001)
    cid = w.add_topic("/measurement", MEASUREMENT, qos_yaml(True, False, 10), timeline=True)
    for k in range(30):
        w.write(cid, _measurements([k]), k * 50_000, k * 50_000, k)
    w.abandon()  # the second file: its 10 messages were in its first chunk, never written
    rec = load(w.path)
    assert rec.recovered and np.array_equal(rec.measurement[:, 0], np.arange(20))


@pytest.mark.parametrize(
    "value, shown",
    [(-1.0, "-1.0"), (math.nan, "nan"), (math.inf, "inf"), (2e6, "2000000.0")],
)
def test_bad_split_limits_are_refused_naming_the_parameter_and_its_range(tmp_path, value, shown):
    for name, unit in (("max_bag_duration_s", "s of simulated time"), ("max_bag_size_mb", "MB")):
        with pytest.raises(PiezoScannerError) as exc:
            SplitWriter(str(tmp_path / "x"), **{name: value})
        assert str(exc.value) == (
            f"parameter '{name}': {shown} (accepted: [0, 1e+06] {unit}; 0: no split)"
        )
    assert not os.path.exists(tmp_path / "x")


@pytest.mark.parametrize("value", ["-1", "nan"])
@pytest.mark.parametrize("option", ["--max-bag-duration-s", "--max-bag-size-mb"])
def test_run_refuses_a_bad_split_limit_in_one_line(tmp_path, option, value):
    unit = "s of simulated time" if "duration" in option else "MB"
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--duration", "0.1"]
        + ["--out", str(tmp_path / "x.mcap"), option, value],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    shown = repr(float(value))
    assert r.stderr.strip().splitlines() == [
        f"piezo-scanner run: error: parameter '{option}': {shown} (accepted: [0, 1e+06] {unit}; "
        "0: no split)"
    ]
    assert not os.listdir(tmp_path)


def test_a_split_limit_without_a_recording_is_refused(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--duration", "0.1"]
        + ["--max-bag-size-mb", "5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "piezo-scanner run: error: parameter '--max-bag-size-mb': 5 without a recording "
        "(accepted: with --out FILE.mcap, or 0)"
    ]


@pytest.mark.parametrize("name", ["max_bag_duration_s", "max_bag_size_mb"])
@pytest.mark.parametrize("value", [-0.5, math.nan])
def test_the_recorder_refuses_a_bad_split_limit(ros, tmp_path, name, value):
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.recorder_node import Recorder

    path = tmp_path / "x.mcap"
    with pytest.raises(PiezoScannerError) as exc:
        Recorder(
            context=ros.ctx,
            parameter_overrides=[
                Parameter("output", value=str(path)),
                Parameter(name, value=value),
            ],
        )
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"parameter '{name}': ")
    assert "(accepted: [0, 1e+06]" in text
    assert not os.listdir(tmp_path)


def test_a_split_recording_replays_in_order_and_the_recorder_splits_what_it_hears(ros, tmp_path):
    """A split set played by the replay node into a recorder that splits too: every drive and
    measurement of the example, in order, with its stamp; each file of the recorder's set holds
    the run's metadata records and passes the rosbag2 checks."""
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.recorder_node import Recorder
    from piezo_scanner.ros.replay_node import Replay
    from piezo_scanner.ros.spin import spin_nodes

    played = resplit("bags/pvpf_feedforward.mcap", str(tmp_path / "a.mcap"), max_bag_duration_s=0.1)
    assert len(recording_files(played.path)) == 3
    ctx = ros.ctx
    rec = ros.add(
        Recorder(
            context=ctx,
            parameter_overrides=[
                Parameter("output", value=str(tmp_path / "b.mcap")),
                Parameter("topics", value=["drive", "measurement"]),
                Parameter("max_bag_duration_s", value=0.05),
                Parameter("run_info", value=json.dumps({"mode": "replayed"})),
            ],
        )
    )
    rep = ros.add(
        Replay(
            context=ctx,
            parameter_overrides=[
                Parameter("file", value=played.path),
                Parameter("rate", value=0.0),
                Parameter("topics", value=["/drive", "/measurement"]),
                Parameter("wait_for_subscribers", value=1),
            ],
        )
    )
    assert rep.total == 10000  # every file's, from their statistics, before it plays
    t0 = time.monotonic()
    spin_nodes([rec, rep], ctx, should_stop=lambda: rep.done)
    spin_nodes(
        [rec],
        ctx,
        should_stop=lambda: rec.counts["measurement"] >= 5000 or time.monotonic() - t0 > 30,
    )
    rec.finish()
    ros.close()
    b = str(tmp_path / "b")
    got = check_set(b)
    want = messages("bags/pvpf_feedforward.mcap")
    for topic in ("/drive", "/measurement"):
        assert [(d, p) for t, d, _, p in got if t == topic] == [
            (d, p) for t, d, _, p in want if t == topic
        ], topic
    files = recording_files(b)
    assert len(files) == 5  # 0.25 s of samples in windows of 0.05 s
    from piezo_scanner.recordings.mcap_reader import read_metadata

    for f in files:  # the run's records in each file
        meta = read_metadata(f)
        assert json.loads(meta["piezo_scanner.parameters"]["run_info"]) == {"mode": "replayed"}
        assert "piezo_scanner.recording" in meta
    final = json.loads(read_metadata(files[-1])["piezo_scanner.recording"]["samples"])
    assert final == {"drive": 5000, "measurement": 5000}
    assert load(b).metadata["piezo_scanner.recording"]["samples"] == final


def _run(args, timeout=240):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _analyze(path) -> dict:
    r = _run(["analyze", path, "--json"], 120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_a_composed_run_split_by_duration_analyses_as_the_same_scan_unsplit(tmp_path):
    """`run --max-bag-duration-s 0.5` of a 2 s scan: 4 files, every sample once, the figures of
    `analyze --json` those of the same scan recorded in one file (but what the pace of each run
    sets: the real-time factor, the count of messages sent by wall time)."""
    split, one = str(tmp_path / "split.mcap"), str(tmp_path / "one.mcap")
    scan = ["--duration", "2", "--quiet"]
    r = _run(["run", *scan, "--out", split, "--max-bag-duration-s", "0.5"])
    assert r.returncode == 0, r.stderr
    d = str(tmp_path / "split")
    assert f"samples: {d}, plot:" in r.stdout and not os.path.exists(split)
    r = _run(["run", *scan, "--out", one])
    assert r.returncode == 0, r.stderr
    files = recording_files(d)
    assert len(files) == 4
    check_set(d)
    rec = load(d)
    n = 40000
    assert np.array_equal(rec.drive[:, 0], np.arange(n))
    assert np.array_equal(rec.measurement[:, 0], np.arange(n))
    assert rec.duplicates["drive"] == rec.duplicates["measurement"] == 0
    a, b = _analyze(d), _analyze(one)
    assert a["samples"] == n and a["gaps"] == {"drive": [], "measurement": []}
    assert analyze_as_loaded(d)["tracking"] == a["tracking"]
    paced = ("/status", "/diagnostics", "/parameter_events")
    for m in (a, b):  # what the pace of each run sets: the wall-clock rate, the messages sent
        m.pop("real_time_factor")  # every so much wall time (status, diagnostics), and how many
        # of the nodes' declarations of their parameters at start-up came after the recorder's
        # subscription matched (206 in one run, 208 in the next: discovery's race)
        m["messages"] = {t: c for t, c in m["messages"].items() if t not in paced}
    assert set(a["messages"]) >= {"/drive", "/measurement", "/reference", "/clock"}
    assert a == b


def test_run_processes_split_by_size(tmp_path):
    out = str(tmp_path / "p.mcap")
    r = _run(
        ["run", "--processes", "--duration", "1", "--quiet", "--out", out]
        + ["--max-bag-size-mb", "0.5"]
    )
    assert r.returncode == 0, r.stderr
    d = str(tmp_path / "p")
    files = recording_files(d)
    assert 3 <= len(files) <= 8, [os.path.getsize(f) for f in files]
    assert all(os.path.getsize(f) >= 500_000 for f in files[:-1])
    check_set(d)
    rec = load(d)
    assert np.array_equal(rec.measurement[:, 0], np.arange(20000))
    assert np.array_equal(rec.drive[:, 0], np.arange(20000))
    m = _analyze(d)
    assert m["samples"] == 20000 and m["gaps"] == {"drive": [], "measurement": []}


@pytest.mark.parametrize("value", ["-2.0", "nan"])
def test_a_recorder_process_refuses_a_bad_split_limit_in_one_line(tmp_path, value):
    from piezo_scanner.ros.processes import recorder_command

    path = tmp_path / "x.mcap"
    cmd = recorder_command({"output": str(path)}) + ["-p", f"max_bag_size_mb:={value}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "parameter 'max_bag_size_mb'" in lines[0], r.stderr
    assert "(accepted: [0, 1e+06]" in lines[0] and "Traceback" not in r.stderr
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("output", ["/proc/x.mcap", "/proc/self/no/x.mcap"])
def test_a_recorder_process_refuses_an_output_it_cannot_write_naming_the_parameter(output):
    from piezo_scanner.ros.processes import recorder_command

    r = subprocess.run(
        recorder_command({"output": output}), capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and lines[0].startswith("recorder: error: parameter 'output': "), (
        r.stderr
    )
    assert "(accepted: " in lines[0] and "Traceback" not in r.stderr
