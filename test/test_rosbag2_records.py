"""The recordings as rosbag2 (Jazzy) writes them: the ``rosbag2`` metadata record, each channel's
``topic_type_hash``, and the recorder's ``log_time`` (wall or simulated)."""

import json
import re
import subprocess
import time

import numpy as np
import pytest
from common import check_rosbag2, rihs01

from piezo_scanner.loop import wire
from piezo_scanner.recordings.ros2_profile import type_hash

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
RATE_HZ = 20000.0
TYPES = (
    "piezo_scanner_msgs/msg/DriveCommand",
    "piezo_scanner_msgs/msg/Measurement",
    "piezo_scanner_msgs/msg/ReferenceBlock",
    "piezo_scanner_msgs/msg/ScannerStatus",
    "rosgraph_msgs/msg/Clock",
    "rcl_interfaces/msg/ParameterEvent",
    "diagnostic_msgs/msg/DiagnosticArray",
)


@pytest.mark.parametrize("type_name", TYPES)
def test_type_hash_is_the_rihs01_of_the_type_description(type_name):
    h = type_hash(type_name)
    assert re.fullmatch("RIHS01_[0-9a-f]{64}", h), h
    assert h == rihs01(type_name)
    assert type_hash(type_name.replace("/msg/", "/")) == h  # 'pkg/Type' too


def test_type_hash_of_a_type_without_a_description_is_empty():
    assert type_hash("no_such_pkg/msg/Nothing") == ""


def test_type_hash_is_rclpys():
    """The hash of the generated type support, as a publisher of each type offers it."""
    import importlib

    import rclpy

    from piezo_scanner.ros.lifecycle import init_context

    ctx = init_context([])
    try:
        node = rclpy.create_node("hash_probe", context=ctx)
        for i, type_name in enumerate(TYPES):
            pkg, _, name = type_name.partition("/msg/")
            cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
            node.create_publisher(cls, f"hash_probe_{i}", 1)
            (info,) = node.get_publishers_info_by_topic(f"/hash_probe_{i}")
            assert str(info.topic_type_hash) == type_hash(type_name), type_name
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_offline_recording_has_the_rosbag2_record(tmp_path):
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.mcap_reader import read_metadata
    from piezo_scanner.recordings.write import save_run
    from piezo_scanner.scan.spec import ScanSpec

    result, metrics = simulate(InstrumentConfig.load("voltage"), ScanSpec(duration_s=0.025))
    path = save_run(str(tmp_path / "offline.mcap"), result, {"spec": {}, "metrics": metrics})
    bag, channels, msgs = check_rosbag2(path)
    n = len(result.t)
    counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]
    }
    assert counts == {"/drive": n, "/measurement": n, "/reference": 1}
    assert all(log == pub for _, log, pub in msgs)  # offline: the simulated time
    meta = read_metadata(path)["piezo_scanner.recording"]
    assert json.loads(meta["log_time"]).startswith("simulated:")


N = 2000  # samples fed to the recorder (0.1 s simulated)


def _ns(k: int) -> int:
    sec, ns = wire.stamp_of(k, RATE_HZ)
    return sec * 1_000_000_000 + ns


def _record(ros, path: str, log_time: str) -> tuple[int, int, dict]:
    """A recorder node fed drive, measurement, reference, status and clock by a publisher in this
    process; the file finished. (wall ns before the first publish, after the last take, topic ->
    the rclpy type hash its publisher offers)."""
    import piezo_scanner_msgs.msg as msgs
    from builtin_interfaces.msg import Time
    from common import wait_for
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from piezo_scanner.loop.reference_wire import reference_block_cdr
    from piezo_scanner.ros.qos import CLOCK_QOS, REFERENCE_QOS, SAMPLE_QOS, STATUS_QOS
    from piezo_scanner.ros.recorder_node import Recorder
    from piezo_scanner.ros.spin import spin_nodes

    rec = ros.add(
        Recorder(
            context=ros.ctx,
            parameter_overrides=[
                Parameter("output", value=path),
                Parameter("log_time", value=log_time),
            ],
        )
    )
    feeder = ros.node("feeder")
    pubs = {
        t: feeder.create_publisher(cls, t, qos)
        for t, cls, qos in (
            ("drive", msgs.DriveCommand, SAMPLE_QOS),
            ("measurement", msgs.Measurement, SAMPLE_QOS),
            ("reference", msgs.ReferenceBlock, REFERENCE_QOS),
            ("status", msgs.ScannerStatus, STATUS_QOS),
            ("clock", Clock, CLOCK_QOS),
        )
    }
    wait_for(
        lambda: all(p.get_subscription_count() > 0 for p in pubs.values()),
        20,
        "the recorder's subscriptions",
        interval_s=0.02,
    )
    hashes = {
        f"/{t}": str(feeder.get_publishers_info_by_topic(f"/{t}")[0].topic_type_hash) for t in pubs
    }
    t0 = time.time_ns()
    zeros = np.zeros(1000)
    for start in (0, 1000):
        pubs["reference"].publish(
            reference_block_cdr(start, RATE_HZ, "none", start == 1000, zeros, zeros, zeros)
        )
    for k in range(N):
        sec, ns = wire.stamp_of(k, RATE_HZ)
        pubs["drive"].publish(wire.pack_drive(k, sec, ns, 0.1, 0.2))
        pubs["measurement"].publish(wire.pack_measurement(k, sec, ns, 1.0, 2.0, 3e-9, 0.0))
        if k % 500 == 0:  # a few of each, fewer than their queues hold (10)
            t = Time(sec=sec, nanosec=ns)
            pubs["clock"].publish(Clock(clock=t))
            pubs["status"].publish(msgs.ScannerStatus(stamp=t, node="feeder", mode="running"))

    def took(want):
        return lambda: all(rec.counts[t] >= n for t, n in want.items())

    deadline = time.monotonic() + 30
    want = {"drive": N, "measurement": N, "reference": 2, "status": 4, "clock": 4}
    spin_nodes([rec], ros.ctx, should_stop=lambda: took(want)() or time.monotonic() > deadline)
    # a block without a rate, once every stamped message is in: no time of its own
    pubs["reference"].publish(reference_block_cdr(2000, 0.0, "none", True, zeros, zeros, zeros))
    want["reference"] = 3
    spin_nodes([rec], ros.ctx, should_stop=lambda: took(want)() or time.monotonic() > deadline)
    t1 = time.time_ns()
    assert took(want)(), rec.counts
    rec.finish()
    return t0, t1, hashes


@pytest.mark.parametrize("log_time", ["wall", "simulated"])
def test_recorder_writes_the_rosbag2_record_and_its_log_time(ros, tmp_path, log_time):
    from piezo_scanner.recordings.mcap_reader import read_metadata

    path = str(tmp_path / f"{log_time}.mcap")
    t0, t1, hashes = _record(ros, path, log_time)
    bag, channels, msgs = check_rosbag2(path)
    for topic, h in hashes.items():  # the hash rclpy's type support offers
        assert channels[topic].metadata["topic_type_hash"] == h, topic
    counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]
    }
    fed = {"/drive": N, "/measurement": N, "/reference": 3, "/status": 4, "/clock": 4}
    assert {t: counts.get(t) for t in fed} == fed
    msgs = [m for m in msgs if m[0] in fed]  # (the recorder may add topics of its own)
    newest = _ns(N - 1)  # the newest stamp before the block without a rate
    blocks = [pub for topic, _, pub in msgs if topic == "/reference"]
    sample_stamps = sorted(pub for topic, _, pub in msgs if topic == "/measurement")
    assert sample_stamps == [_ns(k) for k in range(N)]
    assert blocks[:2] == [0, _ns(1000)]
    if log_time == "simulated":
        assert all(log == pub for _, log, pub in msgs)  # the simulated stamps
        assert blocks[2] == newest
        assert min(log for _, log, _ in msgs) == 0 and max(log for _, log, _ in msgs) == newest
    else:
        assert all(t0 <= log <= t1 for _, log, _ in msgs)  # the receive wall time
        assert t0 <= blocks[2] <= t1
    meta = read_metadata(path)["piezo_scanner.recording"]
    assert json.loads(meta["log_time"]).startswith(f"{log_time}:")


def test_a_bad_log_time_is_refused_naming_it_and_the_choices(ros, tmp_path):
    from rclpy.parameter import Parameter

    from piezo_scanner.core.errors import ConfigError
    from piezo_scanner.ros.parameters import LOG_TIMES, RECORDER_DEFAULTS, SPECS
    from piezo_scanner.ros.processes import recorder_command
    from piezo_scanner.ros.recorder_node import Recorder

    assert LOG_TIMES == ("wall", "simulated") and RECORDER_DEFAULTS["log_time"] == "wall"
    assert all(c in SPECS["log_time"].description for c in LOG_TIMES)  # the description names them
    path = tmp_path / "x.mcap"
    with pytest.raises(ConfigError) as exc:
        Recorder(
            context=ros.ctx,
            parameter_overrides=[
                Parameter("output", value=str(path)),
                Parameter("log_time", value="sideways"),
            ],
        )
    assert str(exc.value) == (
        "parameter 'log_time': unknown value 'sideways' (accepted: wall | simulated)"
    )
    assert not path.exists()
    r = subprocess.run(
        recorder_command({"output": str(path), "log_time": "sideways"}),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "parameter 'log_time': unknown value 'sideways' (accepted: wall | simulated)" in r.stderr
    assert "Traceback" not in r.stderr and not path.exists()
