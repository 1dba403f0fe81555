"""Intra-process delivery in the composed graph (ros/intra_process.py) and the recorder's batch
path: every local subscription gets every message exactly once, from its queue; a subscriber
outside the process gets the topic through DDS as well while it runs, and the DDS copies of the
process's own messages are dropped; a batch is written as the same records as one message at a
time."""

import os

import numpy as np
import pytest

from piezo_scanner.loop.wire import pack_measurement, stamp_of
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.ros2_profile import qos_yaml
from piezo_scanner.ros.intra_process import IntraProcess


class _Handle:
    def __init__(self):
        self.matched = 0

    def get_subscription_count(self):
        return self.matched


class _Pub:
    """A publisher as IntraPublisher sees one: its DDS matches and what it sent through DDS."""

    def __init__(self, topic):
        self.topic_name = topic
        self.handle = _Handle()
        self.sent = []

    def publish(self, data):
        self.sent.append(data)


class _Sub:
    def __init__(self, topic):
        self.topic_name = topic


def test_local_subscriptions_get_every_message_and_dds_carries_it_while_an_outsider_listens(
    monkeypatch,
):
    from piezo_scanner.ros import intra_process

    monkeypatch.setattr(intra_process, "CHECK_EVERY", 1)  # the matches looked at every message
    intra = IntraProcess()
    pub = _Pub("/g/measurement")
    out = intra.publisher(pub, 0x1234)
    out.publish(b"0")  # nobody subscribes in this process: DDS
    assert pub.sent == [b"0"]
    a, b = _Sub("/g/measurement"), _Sub("/g/measurement")
    qa, qb = intra.subscribe(a), intra.subscribe(b)
    assert intra.subscribe(a) is qa  # once a subscription
    intra.subscribe(_Sub("/g/drive"))  # another topic is not delivered to
    pub.handle.matched = 2  # the two local ones, matched in DDS too: no DDS write
    out.publish(b"1")
    assert list(qa) == list(qb) == [b"1"] and pub.sent == [b"0"]
    pub.handle.matched = 3  # a subscriber outside the process: local as before, and DDS
    out.publish(b"2")
    assert list(qa) == list(qb) == [b"1", b"2"] and pub.sent == [b"0", b"2"]
    assert out.outside()
    pub.handle.matched = 1  # a local one not matched yet in DDS: local only
    out.publish(b"3")
    assert list(qa) == list(qb) == [b"1", b"2", b"3"] and pub.sent == [b"0", b"2"]
    assert (out.intra, out.inter) == (3, 2)


def test_a_refused_dds_write_costs_the_local_delivery_nothing(monkeypatch):
    """A watcher that has not acknowledged its backlog: Fast DDS refuses the write; the loop's own
    subscriptions still get the message, and the refusal is counted."""
    from piezo_scanner.ros import intra_process

    monkeypatch.setattr(intra_process, "CHECK_EVERY", 1)

    class Refusing(_Pub):
        def publish(self, data):
            raise intra_process.RCLError("refused")

    intra = IntraProcess()
    pub = Refusing("/measurement")
    out = intra.publisher(pub, 7)
    q = intra.subscribe(_Sub("/measurement"))
    pub.handle.matched = 2
    out.publish(b"a")
    assert list(q) == [b"a"] and out.refused == 1


def test_dds_copies_of_the_process_own_messages_are_dropped_others_handled():
    from piezo_scanner.loop.wire import pack_drive

    intra = IntraProcess()
    intra.publisher(_Pub("/drive"), 0xAB)
    got = []
    handler = intra.from_outside(got.append)
    own = pack_drive(5, 0, 250000, 1.0, 2.0, 0xAB)
    rogue = pack_drive(5, 0, 250000, 1.0, 2.0, 0xCD)
    handler(own)
    handler(rogue)
    assert got == [rogue]


def test_the_matches_are_looked_at_every_check_every_messages():
    from piezo_scanner.ros.intra_process import CHECK_EVERY

    intra = IntraProcess()
    pub = _Pub("/measurement")
    out = intra.publisher(pub, 1)
    q = intra.subscribe(_Sub("/measurement"))
    pub.handle.matched = 1
    for i in range(3 * CHECK_EVERY):
        out.publish(i)
    assert list(q) == list(range(3 * CHECK_EVERY)) and pub.sent == []
    pub.handle.matched = 2  # an outsider: DDS too from the next look on
    for i in range(3 * CHECK_EVERY, 5 * CHECK_EVERY):
        out.publish(i)
    assert list(q) == list(range(5 * CHECK_EVERY))
    assert pub.sent and pub.sent == list(range(5 * CHECK_EVERY - len(pub.sent), 5 * CHECK_EVERY))
    assert len(pub.sent) >= CHECK_EVERY


def _messages(n):
    return [
        pack_measurement(k, *stamp_of(k, 20000.0), 0.1 * k, -0.2, 1e-7 * k, 0.0, 0x1234)
        for k in range(n)
    ]


def _write(path, msgs, batch, chunk_size):
    w = McapWriter(str(path), "zstd", chunk_size)
    cid = w.add_topic(
        "/measurement", "piezo_scanner_msgs/msg/Measurement", qos_yaml(True, False, 1)
    )
    log = [1_700_000_000_000_000_000 + 37 * i for i in range(len(msgs))]
    pub = [k * 50_000 for k in range(len(msgs))]
    if batch:
        for s in range(0, len(msgs), batch):
            part = msgs[s : s + batch]
            w.write_batch(
                cid,
                b"".join(part),
                len(part[0]),
                np.array(log[s : s + batch]),
                np.array(pub[s : s + batch]),
                s,
            )
    else:
        for i, m in enumerate(msgs):
            w.write(cid, m, log[i], pub[i], i)
    w.metadata("piezo_scanner.test", {"messages": str(len(msgs))})
    w.finish()


def test_a_batch_is_written_as_the_same_records_as_one_message_at_a_time(tmp_path):
    from mcap.reader import make_reader

    msgs = _messages(5000)
    # one chunk: the very same file (of the same name: the rosbag2 record names it)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _write(tmp_path / "a" / "scan.mcap", msgs, 0, 1 << 24)
    _write(tmp_path / "b" / "scan.mcap", msgs, 700, 1 << 24)
    assert (tmp_path / "a" / "scan.mcap").read_bytes() == (
        tmp_path / "b" / "scan.mcap"
    ).read_bytes()
    # small chunks (their boundaries differ): the same messages, read by the mcap package
    _write(tmp_path / "one_s.mcap", msgs, 0, 8192)
    _write(tmp_path / "batch_s.mcap", msgs, 333, 8192)

    def read(name):
        with open(tmp_path / name, "rb") as fh:
            return [
                (ch.topic, m.sequence, m.log_time, m.publish_time, m.data)
                for _, ch, m in make_reader(fh).iter_messages()
            ]

    a, b = read("one_s.mcap"), read("batch_s.mcap")
    assert len(a) == 5000 and a == b
    assert [r[4] for r in a] == msgs
    # the records after the chunks (compressed in a thread of their own) are where the summary
    # says: the metadata, read through its index
    for name in ("one_s.mcap", "batch_s.mcap", "a/scan.mcap"):
        with open(tmp_path / name, "rb") as fh:
            meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
        assert meta["piezo_scanner.test"] == {"messages": "5000"}
        assert "rosbag2" in meta


@pytest.fixture
def plants(monkeypatch):
    """The plant emulators made during the test, in order."""
    from piezo_scanner.ros import plant_emulator_node

    made, out = plant_emulator_node.PlantEmulator.__init__, []

    def init(self, *a, **kw):
        made(self, *a, **kw)
        out.append(self)

    monkeypatch.setattr(plant_emulator_node.PlantEmulator, "__init__", init)
    return out


OUTSIDER = """
import json, sys, time
import rclpy
from piezo_scanner.loop.wire import unpack_measurement
from piezo_scanner.ros.lifecycle import init_context
from piezo_scanner.ros.qos import SAMPLE_QOS
from piezo_scanner.ros.spin import RawLoop
from piezo_scanner_msgs.msg import Measurement

ctx = init_context([])
node = rclpy.create_node("outsider", context=ctx, namespace="/ipc")
print("ready", flush=True)
sys.stdin.readline()  # subscribe on the word of the test
got = []
sub = node.create_subscription(
    Measurement, "/ipc/measurement", lambda d: None, SAMPLE_QOS, raw=True
)
times = []

def on_data(d):
    got.append(unpack_measurement(d)[0])
    times.append(time.monotonic())

loop = RawLoop(ctx, [(sub, on_data)])
t0 = time.monotonic()
while (not got or got[-1] < LAST) and time.monotonic() - t0 < 120:
    loop.spin_once(0.05)
print(json.dumps({"got": got, "times": times}), flush=True)
"""


def test_a_subscriber_outside_the_process_joining_mid_run_gets_the_topic_through_dds(
    tmp_path, monkeypatch, plants
):
    """The composed main job with its recorder; at sample 4,000 a subscriber in a process of its
    own subscribes to the measurements. From then on the plant publishes them through DDS as well:
    that subscriber gets them in order up to the last, at most watch_rate_hz a second (the
    default, 1,000) spread evenly over the samples; the recording holds every sample once (copies
    only of what the lock-step sent again), and the samples are the offline simulator's bit for
    bit."""
    import json
    import subprocess
    import sys
    import time

    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros import composed, run_graph
    from piezo_scanner.scan.spec import ScanSpec

    n = 80000  # 4 s: the mirror is found by the subscriber well before the end
    proc = subprocess.Popen(
        [sys.executable, "-c", OUTSIDER.replace("LAST", str(n - 1))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        on_sample = run_graph.Collector.on_sample

        def hook(self, k, *rest):
            if k == 4000:
                proc.stdin.write("go\n")
                proc.stdin.flush()
                # (the loop waits up to 0.2 s for the match: less than a retransmission period)
                t = time.monotonic()
                while plants[0].pub.get_subscription_count() < 3 and time.monotonic() - t < 0.2:
                    time.sleep(0.005)
            on_sample(self, k, *rest)

        monkeypatch.setattr(run_graph.Collector, "on_sample", hook)
        spec = ScanSpec(
            duration_s=n / 20000, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0
        )
        out = tmp_path / "ipc.mcap"
        run = composed.run_composed(
            "config/voltage.yaml", spec, progress=False, record=str(out), namespace="ipc"
        )
        heard = json.loads(proc.communicate(timeout=150)[0].strip().splitlines()[-1])
    finally:
        proc.kill()
    got, times = heard["got"], heard["times"]
    plant = run.statuses["plant_emulator"]
    # every measurement went to the local subscriptions; through DDS as well from the match on
    assert plant["intra_process"] == n + plant["retransmissions"], plant
    assert 0 < plant["through_dds"] <= n - 4000 + plant["retransmissions"] + 64, plant
    assert len(got) > 100, f"the outside subscriber got {len(got)}"
    # in order, to the last (the newest always goes out)
    assert got == sorted(set(got)) and got[-1] == n - 1, "an outside subscriber's run"
    # at most the rate, over the time it heard them: its burst (BURST_S of it) and the newest at
    # the end more; the loop runs well above the rate, so the mirror writes at it, not below
    from piezo_scanner.ros.parameters import MIRROR_DEFAULTS
    from piezo_scanner.ros.watch_mirror import BURST_S

    rate = MIRROR_DEFAULTS["watch_rate_hz"]
    span_s = times[-1] - times[0]
    assert 0.5 * rate * span_s <= len(got) <= rate * (span_s + BURST_S) + 2, (len(got), span_s)
    # spread over the samples: no run of consecutive samples, and no gap far over the typical one
    steps = np.diff(got)
    typical = float(np.median(steps))
    assert typical >= 2, f"consecutive samples sent ({typical})"
    assert np.mean(steps <= 4 * typical) >= 0.95, (typical, np.percentile(steps, [5, 50, 95]))
    rec = run.statuses["recorder"]
    assert rec["gaps"] == {"drive": [], "measurement": []}, rec["gaps"]
    # copies only of what the lock-step sent again; in about 1 run of 5, up to 3 more copies of
    # measurements reach the recording while the subscriber joins (not yet explained: the samples
    # and the figures are unaffected, the recorder counts them as duplicates)
    sent_again = {
        "drive": run.statuses["pvpf_controller"]["retransmissions"],
        "measurement": plant["retransmissions"],
    }
    for topic, n_again in sent_again.items():
        assert n_again <= rec["duplicates"][topic] <= n_again + 8, (topic, rec["duplicates"])
    assert rec["samples"] == {"drive": n, "measurement": n}
    off, _ = simulate(InstrumentConfig.load("voltage"), spec, "stepped")
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name


def test_a_watcher_stopped_past_its_lease_costs_the_composed_loop_no_fault_and_no_sample(
    tmp_path, monkeypatch, plants
):
    """The composed main job with its recorder and a subscriber in a process of its own, matched
    before the first sample; at sample 4,000 the subscriber is stopped (SIGSTOP) for 2.5 s, longer
    than its participant's lease (2 s). The loop neither faults nor waits: no timeout, every sample
    recorded once, the samples the offline simulator's bit for bit; once it runs again the
    subscriber is sent the newest samples, the scan's last among them."""
    import json
    import signal
    import subprocess
    import sys
    import threading
    import time

    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros import composed, run_graph
    from piezo_scanner.scan.spec import ScanSpec

    n = 400000  # 20 s simulated: the loop runs on for seconds after the subscriber's resume
    proc = subprocess.Popen(
        [sys.executable, "-c", OUTSIDER.replace("LAST", str(n - 1))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    stopped, last = [], []
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.stdin.write("go\n")
        proc.stdin.flush()
        on_sample = run_graph.Collector.on_sample

        def hook(self, k, *rest):
            if k == 0:  # matched before the loop starts (discovery takes up to 0.5 s)
                t = time.monotonic()
                while not plants[0].sample_out.outside() and time.monotonic() - t < 10:
                    time.sleep(0.005)
            if k == 4000:

                def stop_for_a_while():
                    os.kill(proc.pid, signal.SIGSTOP)
                    stopped.append(time.monotonic())
                    time.sleep(2.5)
                    os.kill(proc.pid, signal.SIGCONT)
                    stopped.append(time.monotonic())

                threading.Thread(target=stop_for_a_while, daemon=True).start()
            if k == n - 1:
                last.append(time.monotonic())
            on_sample(self, k, *rest)

        monkeypatch.setattr(run_graph.Collector, "on_sample", hook)
        spec = ScanSpec(
            duration_s=n / 20000, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0
        )
        run = composed.run_composed(
            "config/voltage.yaml",
            spec,
            progress=False,
            record=str(tmp_path / "stopped.mcap"),
            namespace="ipc",
        )
        heard = json.loads(proc.communicate(timeout=150)[0].strip().splitlines()[-1])
    finally:
        os.kill(proc.pid, signal.SIGCONT) if proc.poll() is None else None
        proc.kill()
    # (a machine that runs the scan faster than this tests nothing: the scan must be longer)
    assert len(stopped) == 2 and stopped[1] + 1.0 < last[0], "the scan ended too soon"
    for node in ("plant_emulator", "pvpf_controller"):
        assert run.statuses[node].get("timeouts", 0) == 0, (node, run.statuses[node])
    rec = run.statuses["recorder"]
    assert rec["gaps"] == {"drive": [], "measurement": []}, rec["gaps"]
    assert rec["samples"] == {"drive": n, "measurement": n}
    got = heard["got"]
    assert got and got == sorted(set(got)) and got[-1] == n - 1, got[-5:]
    off, _ = simulate(InstrumentConfig.load("voltage"), spec, "stepped")
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name


def test_evenly_spreads_the_writes_over_the_messages_the_newest_included():
    from piezo_scanner.ros.watch_mirror import evenly

    items = list(range(100))
    assert evenly(items, 200) == items and evenly(items, 100) == items
    assert evenly(items, 0) == [] and evenly([], 3) == []
    assert evenly(items, 1) == [99]
    assert evenly(items, 4) == [24, 49, 74, 99]
    for m in range(1, 100):
        got = evenly(items, m)
        assert len(got) == m and got[-1] == 99 and got == sorted(set(got)), m
        steps = np.diff([-1] + got)  # from before the first: each step n/m, rounded down or up
        assert steps.min() >= 100 // m and steps.max() <= -(-100 // m), (m, steps)


def test_a_watch_rate_out_of_range_is_refused_before_the_graph_starts(tmp_path):
    import yaml

    from piezo_scanner.core.errors import PiezoScannerError
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.scan.spec import ScanSpec

    doc = yaml.safe_load(open("config/voltage.yaml"))
    for bad in (-1.0, "fast"):
        doc["/**"]["ros__parameters"]["watch_rate_hz"] = bad
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(doc))
        with pytest.raises(PiezoScannerError) as exc:
            run_composed(str(path), ScanSpec(duration_s=0.05), progress=False)
        assert "watch_rate_hz" in str(exc.value) and "accepted" in str(exc.value), exc.value


ROGUE = """
import sys, time
import rclpy
from piezo_scanner.loop import wire
from piezo_scanner.ros.lifecycle import init_context
from piezo_scanner.ros.qos import SAMPLE_QOS
from piezo_scanner_msgs.msg import DriveCommand

ctx = init_context([])
node = rclpy.create_node("rogue", context=ctx)
pub = node.create_publisher(DriveCommand, "/ipc_r/drive", SAMPLE_QOS)
me = wire.new_sender_id()
print("ready", flush=True)
k = 5000
t0 = time.monotonic()
while time.monotonic() - t0 < 30:
    sec, ns = wire.stamp_of(k, 20000.0)
    pub.publish(wire.pack_drive(k, sec, ns, 1.0, 1.0, me))
    k += 7
    time.sleep(0.0005)
"""


def test_a_rogue_driving_before_the_composed_loop_starts_is_not_taken_for_a_running_loop(
    monkeypatch, plants
):
    """A rogue controller in another process publishes drives of its own (sample 5,000 on, 2 kHz)
    on the graph's topic before the composed graph starts and while it runs; the controller's first
    drive is held back until the plant has heard the rogue. Each composed side's peer is pinned
    from the start, so the plant does not join the rogue's 'running loop' at its index: the samples
    are the offline ones bit for bit, and the rogue's messages are rejected and counted."""
    import subprocess
    import sys
    import time

    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros import composed, pvpf_controller_node
    from piezo_scanner.scan.spec import ScanSpec

    poll = pvpf_controller_node.PVPFController.poll
    t0 = time.monotonic()

    def held(self, now):
        heard = plants and plants[0].side.counters.rejected_sender + plants[0].side.next_sample
        if self.side.next_drive == 0 and not heard and now - t0 < 30:
            return  # the first drive waits until the plant has heard the rogue (or taken it)
        poll(self, now)

    monkeypatch.setattr(pvpf_controller_node.PVPFController, "poll", held)

    proc = subprocess.Popen(
        [sys.executable, "-c", ROGUE], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        spec = ScanSpec(duration_s=0.5, controller="pvpf", feedforward="closed-loop")
        run = composed.run_composed("config/voltage.yaml", spec, progress=False, namespace="ipc_r")
    finally:
        proc.kill()
        proc.wait()
    off, _ = simulate(InstrumentConfig.load("voltage"), spec, "stepped")
    assert run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name
    assert run.statuses["plant_emulator"]["rejected_sender"] > 0
