"""The recorder: MCAP in the ROS 2 profile, nothing lost, valid after SIGINT/SIGTERM, readable
after SIGKILL."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import piezo_scanner_msgs.msg as msgs  # noqa: E402
import pytest
from common import Lines, check_recording, wait_for  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from piezo_scanner.core.errors import PiezoScannerError  # noqa: E402
from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop import wire  # noqa: E402
from piezo_scanner.loop.simulator import simulate  # noqa: E402
from piezo_scanner.recordings.mcap_writer import McapWriter  # noqa: E402
from piezo_scanner.recordings.read import load  # noqa: E402
from piezo_scanner.ros.composed import run_composed  # noqa: E402
from piezo_scanner.ros.processes import run_processes
from piezo_scanner.scan.spec import ScanSpec

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
SPEC = dict(duration_s=0.05, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)


def assert_same_metrics(a: dict, b: dict, what: str) -> None:
    """Tracking, harmonics and loop widths agree to 1e-6 (relative, or absolute for values near
    0)."""
    pairs = [
        (a["tracking"][k], b["tracking"][k], k) for k in ("rms_central80_pct", "peak_pct", "lines")
    ]
    pairs += [(a["harmonics_db"][k], b["harmonics_db"][k], k) for k in ("h21", "h23")]
    pairs += [
        (a[k], b[k], k) for k in ("hysteresis_width_pct", "io_loop_width_pct", "saturated_samples")
    ]
    for x, y, k in pairs:
        assert x == pytest.approx(y, rel=1e-6, abs=1e-9), f"{what}: {k}"


def test_composed_run_records_everything(tmp_path):
    path = str(tmp_path / "scan.mcap")
    run = run_composed("config/voltage.yaml", ScanSpec(**SPEC), progress=False, record=path)
    n = run.metrics["samples"]
    rec = check_recording(path, n)
    off, _ = simulate(InstrumentConfig.load("voltage"), ScanSpec(**SPEC), "stepped")
    assert np.array_equal(rec.measurement[:, 3:5], off.d) and np.array_equal(
        rec.drive[:, 1:], off.u
    )
    assert np.array_equal(rec.desired_dx()[:n], off.desired_dx_m)
    assert "node_parameters" in rec.metadata["piezo_scanner.parameters"]
    # one set of figures: the graph's, the offline simulator's and those of its recording
    from piezo_scanner.recordings.analysis import analyze

    _, off_m = simulate(InstrumentConfig.load("voltage"), ScanSpec(**SPEC))
    assert_same_metrics(run.metrics, off_m, "composed graph against offline")
    assert_same_metrics(analyze(path), off_m, "analyze of the recording against offline")


@pytest.mark.slow
def test_recorder_in_its_own_process_records_everything(tmp_path):
    path = str(tmp_path / "scan.mcap")
    run = run_processes(
        "config/voltage.yaml", ScanSpec(**SPEC), progress=False, record=path, timeout_s=120
    )
    assert run.statuses["exit_codes"]["recorder"] == 0
    rec = check_recording(path, run.metrics["samples"])
    import json

    info = (
        json.loads(rec.metadata["piezo_scanner.parameters"]["run_info"])
        if isinstance(rec.metadata["piezo_scanner.parameters"]["run_info"], str)
        else rec.metadata["piezo_scanner.parameters"]["run_info"]
    )
    assert set(info["node_parameters"]) == {"plant_emulator", "pvpf_controller", "raster_generator"}
    assert info["node_parameters"]["plant_emulator"]["plant.G_vv.k1"] == 1.6711e7
    off, off_m = simulate(InstrumentConfig.load("voltage"), ScanSpec(**SPEC), "stepped")
    assert np.array_equal(rec.measurement[:, 3:5], off.d)
    from piezo_scanner.recordings.analysis import analyze

    assert_same_metrics(run.metrics, off_m, "graph by processes against offline")
    assert_same_metrics(analyze(path), off_m, "analyze of the recording against offline")


def test_never_overwrites_without_force(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(PiezoScannerError, match="exists"):
        McapWriter(str(path))
    assert path.read_bytes() == b"keep me"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "run",
            "--duration",
            "0.05",
            "--out",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--force" in r.stderr and path.read_bytes() == b"keep me"


# the recorder's chunk_size: 64 KiB of records, about 720 measurements (91 bytes each)
CHUNK = 65536


def _written(path: str) -> int:
    """The measurements in the completed chunks of a file being written (0 before its first)."""
    from piezo_scanner.recordings.mcap_reader import iter_raw

    try:
        return sum(1 for _ in iter_raw(path, recover=True))
    except (PiezoScannerError, OSError):
        return 0


def _recorder_with_publisher(ros, tmp_path, n, sig, repeat_after_s=()):
    """A recorder process, n measurements published at it, then signal ``sig`` to its process group
    once it has written all but the last (unfinished) chunk, and again after each delay of
    ``repeat_after_s`` (s); returns the file path, its exit code and its stderr."""
    from piezo_scanner.ros.qos import SAMPLE_QOS

    path = str(tmp_path / "rec.mcap")
    from piezo_scanner.ros.processes import recorder_command

    p = subprocess.Popen(
        recorder_command({"output": path, "chunk_size": CHUNK, "topics": ["measurement"]}),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = Lines(p.stdout), Lines(p.stderr)

        def running():
            assert p.poll() is None, err.text
            return True

        pub = ros.node("feeder").create_publisher(msgs.Measurement, "measurement", SAMPLE_QOS)
        wait_for(
            lambda: running() and pub.get_subscription_count() > 0,
            30,
            "the recorder's subscription",
            interval_s=0.05,
        )
        from piezo_scanner.ros.qos import RCLError

        for k in range(n):
            data = wire.pack_measurement(k, *wire.stamp_of(k, 20000.0), 1.0, 2.0, k * 1e-9, 0.0)
            # a keep-all writer whose history is full of unacknowledged samples refuses after its
            # blocking time (on a loaded machine): publish again, as the graph's publishers do
            for _ in range(100):
                try:
                    pub.publish(data)
                    break
                except RCLError:
                    time.sleep(0.01)
            else:
                raise AssertionError(f"the recorder acknowledged nothing for 1 s at message {k}")
        from rclpy.duration import Duration

        assert pub.wait_for_all_acked(Duration(seconds=20))
        # the recorder has taken and written what it has received: every chunk but the one it is
        # filling
        wait_for(
            lambda: running() and _written(path) >= n - 2 * CHUNK // 91,
            30,
            "the recorder to write what it has received",
            interval_s=0.1,
            detail=lambda: f"{_written(path)} of {n} written",
        )
        os.killpg(p.pid, sig)
        for delay in repeat_after_s:
            time.sleep(delay)
            if p.poll() is None:
                os.killpg(p.pid, sig)
        p.wait(timeout=30)
        out.join(30)
        err.join(30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return path, p.returncode, err.text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_finish_a_valid_file(ros, tmp_path, sig):
    path, code, err = _recorder_with_publisher(ros, tmp_path, 20000, sig)
    assert code == 0 and "Traceback" not in err, err
    rec = load(path)
    assert not rec.recovered
    assert np.array_equal(rec.measurement[:, 0], np.arange(20000))
    assert rec.metadata["piezo_scanner.recording"]["gaps"] == {"measurement": []}


def test_a_group_ctrl_c_twice_within_a_second_finishes_the_file(ros, tmp_path):
    """`ros2 launch` under a terminal: the terminal's SIGINT to the group and the one launch
    forwards, 50 ms apart. The repeat is the same stop: exit 0, no traceback, a finished file."""
    path, code, err = _recorder_with_publisher(
        ros, tmp_path, 20000, signal.SIGINT, repeat_after_s=(0.05,)
    )
    assert code == 0 and "Traceback" not in err, err
    rec = load(path)
    assert not rec.recovered
    assert np.array_equal(rec.measurement[:, 0], np.arange(20000))


def test_sigkill_leaves_the_completed_chunks_readable(ros, tmp_path):
    path, code, _ = _recorder_with_publisher(ros, tmp_path, 30000, signal.SIGKILL)
    assert code == -signal.SIGKILL
    with pytest.raises(Exception):
        with open(path, "rb") as fh:
            make_reader(fh).get_summary().statistics  # no summary: the writer never finished
    rec = load(path)  # recovers by reading linearly
    assert rec.recovered
    k = rec.measurement[:, 0]
    assert len(k) > 5000  # several 64 KiB chunks were complete
    assert np.array_equal(k, np.arange(len(k)))  # a clean prefix, every message decodable
    assert np.allclose(rec.measurement[:, 3], k * 1e-9)


def _per_topic(path):
    from piezo_scanner.recordings.mcap_reader import iter_raw

    out = {}
    for topic, _schema, data, _log, pub in iter_raw(path):
        out.setdefault(topic, []).append((data, pub))
    return out


@pytest.mark.parametrize("rate", [0.0, 4.0])
def test_recording_a_replay_gives_the_same_messages(ros, tmp_path, rate):
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.recorder_node import Recorder
    from piezo_scanner.ros.replay_node import Replay
    from piezo_scanner.ros.spin import spin_nodes

    a, b = "bags/pvpf_feedforward.mcap", str(tmp_path / "b.mcap")  # an example recording of bags/
    ctx = ros.ctx
    rec = ros.add(
        Recorder(
            context=ctx,
            parameter_overrides=[
                Parameter("output", value=b),
                Parameter("topics", value=["drive", "measurement"]),
            ],
        )
    )
    rep = ros.add(
        Replay(
            context=ctx,
            parameter_overrides=[
                Parameter("file", value=a),
                Parameter("rate", value=rate),
                Parameter("topics", value=["/drive", "/measurement"]),
                Parameter("wait_for_subscribers", value=1),
            ],
        )
    )
    t0 = time.monotonic()
    spin_nodes([rec, rep], ctx, should_stop=lambda: rep.done)
    spin_nodes(
        [rec],
        ctx,
        should_stop=lambda: rec.counts["measurement"] >= 5000 or time.monotonic() - t0 > 30,
    )
    wall = time.monotonic() - t0
    rec.finish()
    ros.close()
    A, B = _per_topic(a), _per_topic(b)
    for topic in ("/drive", "/measurement"):
        # same payloads, same order
        assert [d for d, _ in B[topic]] == [d for d, _ in A[topic]], topic
        assert [p for _, p in B[topic]] == [
            p for _, p in A[topic]
        ]  # the simulated stamps travel with them
    if rate:
        assert wall >= 0.8 * 0.25 / rate  # the recorded timing (0.25 s simulated), scaled


def test_discovery_finds_the_graphs_topics(ros, tmp_path):
    """With discover, the recorder also subscribes to topics of our types it finds (e.g. a
    namespaced graph)."""
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.plant_emulator_node import PlantEmulator
    from piezo_scanner.ros.pvpf_controller_node import PVPFController
    from piezo_scanner.ros.raster_generator_node import RasterGenerator
    from piezo_scanner.ros.recorder_node import Recorder
    from piezo_scanner.ros.spin import spin_nodes

    path = str(tmp_path / "d.mcap")
    ctx = ros.ctx
    ns = ["--ros-args", "-r", "__ns:=/scanner2"]
    rec = ros.add(
        Recorder(
            context=ctx,
            parameter_overrides=[
                Parameter("output", value=path),
                Parameter("topics", value=["clock"]),
                Parameter("discover", value=True),
            ],
        )
    )
    plant = ros.add(
        PlantEmulator(
            context=ctx, cli_args=ns, parameter_overrides=[Parameter("max_samples", value=20000)]
        )
    )
    ctrl = ros.add(PVPFController(context=ctx, cli_args=ns))
    gen = ros.add(
        RasterGenerator(
            context=ctx, cli_args=ns, parameter_overrides=[Parameter("scan.duration_s", value=1.0)]
        )
    )
    spin_nodes([rec, plant, ctrl, gen], ctx, should_stop=lambda: plant.done)
    rec.finish()
    ros.close()
    counts = load(path).counts
    assert counts.get("/scanner2/measurement", 0) > 1000 and counts.get("/scanner2/drive", 0) > 1000
    # the plant's clock is its graph's (/scanner2/clock); the recorder's own 'clock' is the root
    # one's, silent here
    assert counts.get("/scanner2/status", 0) >= 1 and counts.get("/scanner2/clock", 0) > 10
