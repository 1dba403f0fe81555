"""What the tests share: one wait on a condition, the lines a process writes (read by a thread),
processes seen through /proc, and nodes in this process on a context of their own, always torn down
(the ``ros`` fixture of conftest.py).

The tests run with test/ on sys.path: ``from common import wait_for``.
"""

import copy
import hashlib
import importlib
import importlib.util
import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import piezo_scanner_msgs.msg as msgs
import rclpy
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.serialization import deserialize_message

from piezo_scanner.loop import wire
from piezo_scanner.recordings.analysis import analyze
from piezo_scanner.recordings.bagset import SplitWriter
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.read import load
from piezo_scanner.recordings.ros2_profile import SEPARATOR
from piezo_scanner.ros.intra_process import LEAN_SUB
from piezo_scanner.ros.lifecycle import destroy_within, init_context
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS, STATUS_QOS
from piezo_scanner.ros.spin import RawLoop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the checkout


def wait_for(
    predicate,
    timeout_s: float = 20.0,
    what: str = "condition",
    poll=None,
    interval_s: float = 0.01,
    detail=None,
):
    """Return ``predicate()``'s first true value; between tries ``poll()`` (e.g. spin an executor
    for a few ms) or, without it, a sleep of ``interval_s``. An AssertionError naming ``what`` and
    the timeout when it is still false after ``timeout_s``, with ``detail()`` appended if given (the
    state worth seeing then). An AssertionError of the predicate itself (e.g. a process that ended
    early) passes through."""
    t0 = time.monotonic()
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() - t0 > timeout_s:
            text = f"timed out after {timeout_s:g} s waiting for {what}"
            raise AssertionError(text if detail is None else f"{text}; {detail()}")
        if poll is None:
            time.sleep(interval_s)
        else:
            poll()


class Lines:
    """The lines a process writes to a pipe, read by a thread; ``on_line(line)`` is called with
    each."""

    def __init__(self, stream, on_line=None):
        self.lines = []
        self.on_line = on_line
        self.ended = False  # the pipe reached its end (the writer closed it or exited)
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream):
        for line in iter(stream.readline, ""):
            self.lines.append(line)
            if self.on_line is not None:
                self.on_line(line)
        self.ended = True

    def has(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    def count(self, text: str) -> int:
        return sum(text in line for line in self.lines)

    def join(self, timeout_s: float = 10.0) -> None:
        """Until the pipe's end has been read (after the process has exited)."""
        self._t.join(timeout_s)

    @property
    def text(self) -> str:
        return "".join(self.lines)


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d))
    return out


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def catches(pid: int, sig: int) -> bool:
    """Whether the process has a handler of its own for ``sig`` (SigCgt of /proc/PID/status)."""
    with open(f"/proc/{pid}/status") as fh:
        mask = next(int(ln.split()[1], 16) for ln in fh if ln.startswith("SigCgt:"))
    return bool(mask >> (sig - 1) & 1)


class InProcess:
    """Nodes in this process on an rclpy context of their own: ``add`` the nodes made on ``ctx``,
    ``executor`` for a tester's, ``spin_in_thread`` for the graph's loop. ``close`` (idempotent; the
    ``ros`` fixture's teardown, whatever the test did) stops and joins the spin threads, destroys
    the nodes, shuts the executors and the context down."""

    def __init__(self, args=()):
        from piezo_scanner.ros.lifecycle import init_context

        self.ctx = init_context(list(args))
        self.nodes, self.executors, self.threads = [], [], []
        self.stop = False
        self.closed = False

    def add(self, node):
        self.nodes.append(node)
        return node

    def node(self, name: str, **kwargs):
        """A plain rclpy node (a tester) on this context."""
        import rclpy

        return self.add(rclpy.create_node(name, context=self.ctx, **kwargs))

    def executor(self, *nodes):
        import rclpy

        ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        for n in nodes:
            ex.add_node(n)
        self.executors.append(ex)
        return ex

    def spin_in_thread(self, nodes, should_stop=lambda: False, on_tick=None) -> threading.Thread:
        """A thread (not started) spinning ``nodes`` with ros.spin.spin_nodes until
        ``should_stop()`` or close."""
        from piezo_scanner.ros.spin import spin_nodes

        t = threading.Thread(
            target=spin_nodes,
            args=(list(nodes), self.ctx),
            daemon=True,
            kwargs=dict(should_stop=lambda: self.stop or should_stop(), on_tick=on_tick),
        )
        self.threads.append(t)
        return t

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.stop = True
        for t in self.threads:
            if t.is_alive():
                t.join(10)
        for ex in self.executors:
            ex.shutdown()
        destroy_bounded(self.nodes, self.ctx)


def mcap_contents(src: str):
    """(summary, rows, metadata) of an MCAP file as the mcap package reads it: rows (topic, data,
    log time, publish time, sequence) in file order, metadata [(name, record)]."""
    from mcap.reader import make_reader

    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        rows = [
            (ch.topic, msg.data, msg.log_time, msg.publish_time, msg.sequence)
            for _, ch, msg in reader.iter_messages(log_time_order=False)
        ]
        fh.seek(0)
        meta = [(m.name, dict(m.metadata)) for m in make_reader(fh).iter_metadata()]
    return summary, rows, meta


def cmdline(pid: int) -> str:
    """The command line of process ``pid``, its arguments joined by spaces ('' once it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def analyze_as_loaded(path: str) -> dict:
    """`analyze` of a recording, which reads it chunk by chunk (recordings/stream_read.py), checked
    against the same figures and counts of the recording read whole (analysis.analyze_loaded);
    the metrics."""
    from piezo_scanner.recordings.analysis import analyze_loaded

    got = analyze(path)
    assert got == analyze_loaded(path), path
    return got


PARAMS = (
    os.path.abspath("config/voltage.yaml")
    if os.path.exists("config/voltage.yaml")
    else os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config", "voltage.yaml"
    )
)


RATE_HZ = 20000.0


class Listener:
    """Counts drives and measurements by sample and keeps every node's newest status; ``hook(topic,
    fields)`` is called with every drive and measurement heard; ``by_sender[topic][sender][k]``: the
    first valid copy."""

    def __init__(self, namespace: str = ""):
        from piezo_scanner_msgs.msg import DriveCommand, Measurement, ScannerStatus

        self.ctx = init_context([])
        self.node = rclpy.create_node("fault_tester", context=self.ctx, namespace=namespace)
        self.drives, self.meas = Counter(), Counter()
        self.hook = None
        self.by_sender = {"drive": {}, "measurement": {}}
        self.status = {}
        self.status_log = []
        self.msgs = (DriveCommand, Measurement, ScannerStatus)
        subs = [
            self.node.create_subscription(
                DriveCommand, "drive", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
            ),
            self.node.create_subscription(
                Measurement, "measurement", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
            ),
            self.node.create_subscription(
                ScannerStatus, "status", lambda b: None, STATUS_QOS, raw=True
            ),
        ]
        from diagnostic_msgs.msg import DiagnosticArray

        self.diagnostics = []  # (name, level, message, key values) as heard on /diagnostics
        subs.append(
            self.node.create_subscription(
                DiagnosticArray, "/diagnostics", lambda b: None, 10, raw=True
            )
        )
        self.loop = RawLoop(
            self.ctx,
            [
                (subs[0], self.on_drive),
                (subs[1], self.on_meas),
                (subs[2], self.on_status),
                (subs[3], self.on_diagnostics),
            ],
        )

    def on_diagnostics(self, b):
        from diagnostic_msgs.msg import DiagnosticArray

        for st in deserialize_message(b, DiagnosticArray).status:
            values = {kv.key: kv.value for kv in st.values}
            self.diagnostics.append((st.name, ord(st.level), st.message, values))

    def last_diagnostics(self, node):
        """The newest /diagnostics status of ``node`` (its name in the graph's namespace)."""
        return next((d for d in reversed(self.diagnostics) if d[0].endswith("/" + node)), None)

    def on_drive(self, b):
        f = wire.unpack_drive(b)
        self.drives[f[0]] += 1
        self._keep("drive", f, (f[3], f[4]))

    def on_meas(self, b):
        f = wire.unpack_measurement(b)
        self.meas[f[0]] += 1
        self._keep("measurement", f, f[3:7])

    def _keep(self, topic, f, values):
        if max(abs(v) for v in values) < 1e20:  # (a spoofed copy of 1e30: never a loop's value)
            self.by_sender[topic].setdefault(f[-1], {}).setdefault(f[0], values)
        if self.hook is not None:
            self.hook(topic, f)

    def loop_samples(self, topic, n):
        """The first valid copy of samples 0..n-1 of the sender with the most samples on
        ``topic``; its id."""
        stores = self.by_sender[topic]
        sender = max(stores, key=lambda s: len(stores[s]))
        return sender, np.array(
            [
                stores[sender].get(k, (np.nan,) * len(next(iter(stores[sender].values()))))
                for k in range(n)
            ]
        )

    def on_status(self, b):
        msg = deserialize_message(b, self.msgs[2])
        self.status[msg.node] = msg
        self.status_log.append(msg)

    def spin_until(self, pred, timeout, what, procs=None):
        """common.wait_for, taking the messages meanwhile; on a timeout, the state of the loop
        and processes."""

        def state():
            states = {k: p.poll() for k, p in (procs or {}).items()}
            return (
                f"newest sample {max(self.meas, default=-1)}; processes {states}; status "
                f"{ {k: (s.mode, list(s.faults)) for k, s in self.status.items()} }"
            )

        wait_for(pred, timeout, what, poll=lambda: self.loop.spin_once(0.01), detail=state)

    def newest(self):
        return max(self.meas, default=-1)

    def close(self):
        destroy_bounded([self.node], self.ctx)


# How long a test's teardown waits for a node's DDS entities to be destroyed.
TEARDOWN_S = 15.0


def destroy_bounded(nodes, ctx, timeout_s: float = TEARDOWN_S) -> bool:
    """ros.lifecycle.destroy_within for a test's own nodes, not recorded for the process's exit
    (the suite's process goes on); False, and one line on stderr, if it did not end."""
    if destroy_within(nodes, ctx, timeout_s, record=False):
        return True
    print(
        f"teardown: the DDS entities of {[n.get_name() for n in nodes]} were not destroyed "
        f"within {timeout_s:.0f} s (Fast DDS blocked); left to the process's exit",
        file=sys.stderr,
    )
    return False


def stop_all(procs):
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def ended_by_themselves(tester, procs, timeout):
    """Wait for every node process to exit by itself (the listener goes on taking: a reader that
    does not take its messages slows the loop's reliable writers); their exit codes."""
    tester.spin_until(
        lambda: all(p.poll() is not None for p in procs.values()),
        timeout,
        "every node to exit by itself",
        procs,
    )
    return {k: p.returncode for k, p in procs.items()}


class ParamSetter(Listener):
    """The fault tests' listener, plus the reference blocks (start sample -> max |r_x|) and
    parameter clients."""

    def __init__(self):
        super().__init__()
        from piezo_scanner_msgs.msg import ReferenceBlock

        self.blocks = {}
        sub = self.node.create_subscription(
            ReferenceBlock, "reference", lambda b: None, REFERENCE_QOS, raw=True
        )
        self.loop.subs.append((sub, self.on_block))
        self.client_node = rclpy.create_node("parameter_tester", context=self.ctx)
        self.ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.client_node)
        self.clients = {}

    def on_block(self, b):
        from piezo_scanner_msgs.msg import ReferenceBlock

        msg = deserialize_message(b, ReferenceBlock)
        self.blocks.setdefault(msg.start_sample, float(np.max(np.abs(msg.x))))

    def set(self, node: str, name: str, value):
        """Set one parameter of ``node``; its SetParametersResult (the loop's messages taken
        meanwhile)."""
        cli = self.clients.get(node)
        if cli is None:
            cli = self.clients[node] = AsyncParameterClient(self.client_node, node)
            wait_for(
                cli.services_are_ready,
                20,
                f"the parameter services of {node}",
                poll=lambda: self.ex.spin_once(timeout_sec=0.01) or self.loop.spin_once(0.001),
            )
        fut = cli.set_parameters([Parameter(name, value=value)])
        wait_for(
            fut.done,
            20,
            f"an answer from {node}",
            poll=lambda: self.ex.spin_once(timeout_sec=0.005) or self.loop.spin_once(0.001),
        )
        return fut.result().results[0]

    def close(self):
        self.ex.shutdown()
        destroy_bounded([self.client_node, self.node], self.ctx)


class Run:
    """`run --processes --out` in a process of its own; its progress lines read by a thread."""

    def __init__(self, out: str, duration_s: float = 30.0):
        self.p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "piezo_scanner.app.cli",
                "run",
                "--processes",
                "--duration",
                str(duration_s),
                "--out",
                out,
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.samples = 0
        self.err = Lines(self.p.stderr, on_line=self._progress).lines

    def kill(self, kids) -> None:
        """Teardown: the node processes ``kids`` and the run itself, killed if still alive, and
        reaped."""
        for k in kids:
            if alive(k):
                os.kill(k, signal.SIGKILL)
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()

    def _progress(self, line):
        m = re.search(r"samples (\d+)/", line)
        if m:
            self.samples = int(m.group(1))


def check_recording(path, n):
    """Profile, schemas, QoS metadata, every message decoded two ways, stamps, counts and gaps."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and reader.get_header().profile == "ros2"
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
        drive = summary.schemas[
            next(c.schema_id for c in summary.channels.values() if c.topic.endswith("/drive"))
        ]
        assert f"{SEPARATOR}\nMSG: builtin_interfaces/Time\n" in drive.data.decode()
        for ch in summary.channels.values():
            assert (
                ch.message_encoding == "cdr"
                and "reliability" in ch.metadata["offered_qos_profiles"]
            )
        seen = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            cls = getattr(msgs, schema.name.split("/")[-1], None)
            if cls is not None:  # rclpy's deserializer agrees with mcap_ros2's decoder
                ours = deserialize_message(message.data, cls)
                if hasattr(ours, "sample"):
                    assert ours.sample == decoded.sample
            if channel.topic.endswith(("/drive", "/measurement")):
                k = decoded.sample
                assert message.publish_time == k * 1_000_000_000 // 20000  # the simulated stamp
                seen.setdefault(channel.topic, set()).add(k)
        for topic in ("/drive", "/measurement"):
            assert seen[topic] == set(range(n)), topic
    rec = load(path)
    meta = rec.metadata["piezo_scanner.recording"]
    assert meta["gaps"] == {"drive": [], "measurement": []}
    assert meta["samples"] == {"drive": n, "measurement": n}
    assert "config_text" in rec.metadata["piezo_scanner.parameters"]
    return rec


# what rosbag2_storage/yaml.hpp (Jazzy) encodes for a BagMetadata and for a topic
BAG_KEYS = {
    "version",
    "storage_identifier",
    "duration",
    "starting_time",
    "message_count",
    "topics_with_message_count",
    "compression_format",
    "compression_mode",
    "relative_file_paths",
    "files",
    "custom_data",
    "ros_distro",
}


TOPIC_KEYS = {
    "name",
    "type",
    "serialization_format",
    "offered_qos_profiles",
    "type_description_hash",
}


QOS_KEYS = {
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
}


def _description(type_name: str) -> dict:
    """The type_description_msg of the type's rosidl JSON file (its stored hash not used)."""
    pkg, _, name = type_name.partition("/msg/")
    prefixes = [sys.prefix] + [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(":") if p]
    for prefix in prefixes:
        path = os.path.join(prefix, "share", pkg, "msg", f"{name}.json")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                return json.load(fh)["type_description_msg"]
    raise AssertionError(f"no type description of {type_name}")


def rihs01(type_name: str) -> str:
    """The REP 2011 hash recomputed: sha256 of the type description without default values, as
    compact JSON with ', ' and ': ' separators, keys in the order of the TypeDescription message,
    the referenced types sorted by name."""

    def individual(td):
        return {
            "type_name": td["type_name"],
            "fields": [
                {
                    "name": f["name"],
                    "type": {
                        k: f["type"][k]
                        for k in ("type_id", "capacity", "string_capacity", "nested_type_name")
                    },
                }
                for f in td["fields"]
            ],
        }

    d = copy.deepcopy(_description(type_name))
    canonical = {
        "type_description": individual(d["type_description"]),
        "referenced_type_descriptions": [
            individual(r)
            for r in sorted(d["referenced_type_descriptions"], key=lambda r: r["type_name"])
        ],
    }
    text = json.dumps(canonical, separators=(", ", ": "), ensure_ascii=True)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def check_rosbag2(path: str) -> tuple[dict, dict, list]:
    """The rosbag2 record of ``path`` against its summary and messages; (bag metadata, topic ->
    channel, [(topic, log_time, publish_time)])."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
        msgs = [
            (ch.topic, m.log_time, m.publish_time)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
    assert len(records) == 1 and set(records[0].metadata) == {"serialized_metadata"}
    bag = yaml.safe_load(records[0].metadata["serialized_metadata"])
    assert set(bag) == BAG_KEYS
    assert bag["version"] == 9 and bag["storage_identifier"] == "mcap"
    assert bag["compression_format"] == "" and bag["compression_mode"] == ""
    assert bag["ros_distro"] == "jazzy" and not bag["custom_data"]
    stats = summary.statistics
    times = [t for _, t, _ in msgs]
    start = bag["starting_time"]["nanoseconds_since_epoch"]
    assert start == min(times) == stats.message_start_time
    assert bag["duration"]["nanoseconds"] == max(times) - min(times)
    assert bag["message_count"] == stats.message_count == len(msgs)
    name = os.path.basename(path)
    assert bag["relative_file_paths"] == [name]
    assert bag["files"] == [
        {
            "path": name,
            "starting_time": bag["starting_time"],
            "duration": bag["duration"],
            "message_count": bag["message_count"],
        }
    ]
    channels = {c.topic: c for c in summary.channels.values()}
    topics = bag["topics_with_message_count"]
    assert sorted(t["topic_metadata"]["name"] for t in topics) == sorted(channels)
    for t in topics:
        md = t["topic_metadata"]
        ch = channels[md["name"]]
        assert set(md) == TOPIC_KEYS, md["name"]
        assert md["type"] == summary.schemas[ch.schema_id].name
        assert md["serialization_format"] == ch.message_encoding == "cdr"
        n = sum(1 for topic, _, _ in msgs if topic == md["name"])
        assert t["message_count"] == stats.channel_message_counts.get(ch.id, 0) == n, md["name"]
        profiles = md["offered_qos_profiles"]
        assert profiles == yaml.safe_load(ch.metadata["offered_qos_profiles"])
        for q in profiles:
            assert set(q) == QOS_KEYS
            assert q["history"] in ("keep_last", "keep_all")
            assert q["reliability"] in ("reliable", "best_effort")
            assert q["durability"] in ("volatile", "transient_local")
        assert md["type_description_hash"] == ch.metadata["topic_type_hash"] == rihs01(md["type"])
    return bag, channels, msgs


ROGUE = 0xBAD5EED  # a well-formed rogue's sender_id


def copy_recording(src: str, dst: str, edit=None, chunk_size: int = 1 << 20) -> None:
    """Copy ``src`` through McapWriter: the same topics, types, QoS, messages (in file order) and
    metadata; ``edit(topic, data)`` returns the list of payloads to write in place of each message
    (at its log and publish time)."""
    summary, rows, meta = mcap_contents(src)
    w = McapWriter(dst, chunk_size=chunk_size, force=True)
    cids = {}
    for ch in summary.channels.values():
        type_name = summary.schemas[ch.schema_id].name
        cids[ch.topic] = w.add_topic(ch.topic, type_name, ch.metadata["offered_qos_profiles"])
    for topic, data, log, pub, seq in rows:
        for d in edit(topic, data) if edit else [data]:
            w.write(cids[topic], d, log, pub, seq)
    for name, m in meta:
        if name != "rosbag2":  # (finish writes its own)
            w.metadata(name, m)
    w.finish()


def _sample(data: bytes) -> int:
    return struct.unpack_from("<Q", data, 4)[0]


def _big_endian(data: bytes) -> bytes:
    """The same message as big-endian CDR (header 00 00, every field byte-swapped), its first
    value changed: what a reader that ignored the byte order would misread."""
    fmt = wire.DRIVE.format if len(data) == wire.DRIVE.size else wire.MEASUREMENT.format
    _, *fields = struct.unpack(fmt, data)
    fields[3] += 1.0
    return struct.pack(">" + fmt[1:], b"\x00\x00\x00\x00", *fields)


def _foreign(data: bytes) -> bytes:
    """A well-formed copy from another sender, its first value changed."""
    if len(data) == wire.DRIVE.size:
        k, s, ns, x, y, _ = wire.unpack_drive(data)
        return wire.pack_drive(k, s, ns, x + 1.0, y, ROGUE)
    k, s, ns, vx, vy, dx, dy, _ = wire.unpack_measurement(data)
    return wire.pack_measurement(k, s, ns, vx + 1.0, vy, dx + 1e-6, dy, ROGUE)


def _far(data: bytes) -> bytes:
    """A well-formed message of another sender at a far sample index, which no loop reaches."""
    d = bytearray(_foreign(data))
    struct.pack_into("<Q", d, 4, _sample(data) + 10**12)
    struct.pack_into("<Q", d, len(d) - 8, ROGUE + 1)
    return bytes(d)


# each kind of rogue per-sample message: its payload made from the loop's message, and what the
# reader counts it as
KINDS = {
    "wrong size": (lambda d: _foreign(d)[:-4], "malformed"),  # 40 / 56 bytes, not 44 / 60
    "big-endian": (_big_endian, "malformed"),
    "truncated": (lambda d: d[:20], "malformed"),
    "layout without sender_id": (lambda d: _foreign(d)[:-8], "malformed"),  # 36 / 52 bytes
    "foreign": (_foreign, "foreign"),
    "far index": (_far, "foreign"),
}


EVERY = 250  # a rogue copy ahead of each loop message of a sample k with k % EVERY == 3


def rogue_edit(kinds, hits: dict):
    """An edit for copy_recording that puts a rogue message of each of ``kinds`` ahead of the loop's
    message of every EVERY-th sample on /drive and /measurement, and a truncated and a ragged
    reference block and a truncated status ahead of the real ones when "truncated" is among them;
    counts what it adds in ``hits``: (kind, topic) -> messages."""

    def edit(topic, data):
        name = topic.strip("/")
        out = []
        if name in ("drive", "measurement") and _sample(data) % EVERY == 3:
            for kind in kinds:
                out.append(KINDS[kind][0](data))
                hits[kind, name] = hits.get((kind, name), 0) + 1
        elif name in ("reference", "status") and "truncated" in kinds:
            out.append(data[: len(data) // 2])
            hits["truncated", name] = hits.get(("truncated", name), 0) + 1
            if name == "reference":  # a block of the same start whose arrays differ in length
                start = _sample(data)
                x, y, d = np.zeros(10), np.zeros(10), np.zeros(9)
                from piezo_scanner.loop.reference_wire import reference_block_cdr

                out.append(reference_block_cdr(start, 20000.0, "none", False, x, y, d))
                hits["ragged", name] = hits.get(("ragged", name), 0) + 1
        return out + [data]

    return edit


def resplit(src: str, out: str, chunk_size: int = 1 << 20, **limits) -> SplitWriter:
    """``src`` written again through a SplitWriter: the same topics (drive and measurement on the
    timeline), messages (in file order, at their log and publish times) and metadata records (into
    every file)."""
    summary, rows, meta = mcap_contents(src)
    meta = [(n, m) for n, m in meta if n != "rosbag2"]  # (each file gets its own)

    def records(writer):
        for name, m in meta:
            writer.metadata(name, m)

    w = SplitWriter(out, chunk_size=chunk_size, force=True, on_split=records, **limits)
    cids = {}
    for ch in summary.channels.values():
        type_name = summary.schemas[ch.schema_id].name
        cids[ch.topic] = w.add_topic(
            ch.topic,
            type_name,
            ch.metadata["offered_qos_profiles"],
            timeline=ch.topic.endswith(("/drive", "/measurement")),
        )
    for topic, data, log, pub, seq in rows:
        w.write(cids[topic], data, log, pub, seq)
    records(w.writer)
    w.finish()
    return w


LAUNCH = Path(ROOT) / 'launch' / 'scanner.launch.py'


class _Stub:
    """A stand-in for a class of the launch packages: it keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def launch_description():
    """The launch file's generate_launch_description(), run with stand-ins for launch, launch_ros
    and ament_index_python (not on PyPI): the entities it returns."""
    import types

    stubs = {
        'launch': ['LaunchDescription'],
        'launch.actions': [
            'DeclareLaunchArgument',
            'LogInfo',
            'OpaqueFunction',
            'RegisterEventHandler',
            'Shutdown',
        ],
        'launch.event_handlers': ['OnProcessExit'],
        'launch.substitutions': ['LaunchConfiguration'],
        'launch_ros.actions': ['Node'],
        'launch_ros.parameter_descriptions': ['ParameterValue'],
    }
    saved = {m: sys.modules.get(m) for m in [*stubs, 'launch_ros', 'ament_index_python.packages']}
    try:
        for mod, names in stubs.items():
            m = types.ModuleType(mod)
            for n in names:
                setattr(m, n, type(n, (_Stub,), {}))
            sys.modules[mod] = m
        sys.modules['launch_ros'] = types.ModuleType('launch_ros')
        ament = types.ModuleType('ament_index_python.packages')
        ament.get_package_share_directory = lambda pkg: str(ROOT)
        sys.modules['ament_index_python.packages'] = ament
        spec = importlib.util.spec_from_file_location('scanner_launch', LAUNCH)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module, module.generate_launch_description().args[0]
    finally:
        for m, v in saved.items():
            if v is None:
                sys.modules.pop(m, None)
            else:
                sys.modules[m] = v


def write_scan(path, n: int, sender: int = 5, block: int = 1000) -> str:
    """A recording of an n-sample scan laid out as the recorder lays it out: each reference block
    (the scan's own, ScanSpec's defaults), then its samples' drives and measurements, each topic in
    batches of 500; no metadata (the voltage config assumed, no limits)."""
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop import wire
    from piezo_scanner.loop.reference_wire import reference_block_cdr
    from piezo_scanner.recordings.mcap_writer import McapWriter
    from piezo_scanner.recordings.ros2_profile import qos_yaml
    from piezo_scanner.scan.params import spec_from_params
    from piezo_scanner.scan.reference import ReferenceGenerator

    cfg = InstrumentConfig.load("voltage")
    gen = ReferenceGenerator(cfg, spec_from_params({}))
    w = McapWriter(str(path), "zstd", 1 << 20, force=True)
    qos = qos_yaml(True, False, 10)
    cr = w.add_topic("/reference", "piezo_scanner_msgs/msg/ReferenceBlock", qos)
    cd = w.add_topic("/drive", "piezo_scanner_msgs/msg/DriveCommand", qos)
    cm = w.add_topic("/measurement", "piezo_scanner_msgs/msg/Measurement", qos)
    head = np.frombuffer(wire.HEADER, "<u4")[0]
    drive = np.dtype(
        [("h", "<u4"), ("k", "<u8"), ("sec", "<i4"), ("ns", "<u4"), ("u", "<f8", 2), ("s", "<u8")]
    )
    meas = np.dtype(
        [("h", "<u4"), ("k", "<u8"), ("sec", "<i4"), ("ns", "<u4"), ("v", "<f8", 4), ("s", "<u8")]
    )
    for start in range(0, n, block):
        m = min(block, n - start)
        rx, ry, _, desired = gen.block(start, m)
        t0 = start * 50_000
        w.write(cr, reference_block_cdr(start, 20000.0, "none", False, rx, ry, desired), t0, t0)
        for a in range(0, m, 500):
            k = np.arange(start + a, start + min(m, a + 500))
            t = k * 50_000
            for cid, dt, vals in (
                (cd, drive, np.column_stack([rx[k - start], ry[k - start]])),
                (
                    cm,
                    meas,
                    np.column_stack(
                        [
                            rx[k - start],
                            ry[k - start],
                            desired[k - start] * (1 + 1e-3 * np.sin(k)),
                            0 * k,
                        ]
                    ),
                ),
            ):
                rows = np.zeros(len(k), dt)
                rows["h"], rows["k"], rows["sec"], rows["ns"] = head, k, t // 10**9, t % 10**9
                rows["u" if dt is drive else "v"] = vals
                rows["s"] = sender
                w.write_batch(cid, rows.tobytes(), dt.itemsize, t, t, int(k[0]))
    w.finish()
    return str(path)


class favoured:
    """``with favoured():`` every thread of this process (the tester's, Fast DDS's) runs at nice
    ``nice`` (below 0: before other jobs of the machine), its old niceness back after. A test
    whose tester must keep up with the loop it watches (a reliable keep-all reader the loop's
    writers wait for) uses it, so that a machine short of CPU slows the loop, not the tester
    behind it. Without the right to raise priority (not root), nothing changes."""

    def __init__(self, nice: int = -5):
        self.nice = nice
        self.old: dict[int, int] = {}

    def __enter__(self):
        for tid in map(int, os.listdir("/proc/self/task")):
            try:
                old = os.getpriority(os.PRIO_PROCESS, tid)
                os.setpriority(os.PRIO_PROCESS, tid, self.nice)
            except OSError:  # (no right to, or the thread ended)
                continue
            self.old[tid] = old
        return self

    def __exit__(self, *exc):
        for tid, old in self.old.items():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, old)
            except OSError:
                pass
        return False


def traced(fn):
    """(bytes still held after ``fn()``, peak bytes during it, its result), by tracemalloc."""
    import tracemalloc

    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        out = fn()
        now, peak = tracemalloc.get_traced_memory()
        return now - base, peak - base, out
    finally:
        tracemalloc.stop()


def start_plant_with(**env) -> subprocess.CompletedProcess:
    """The plant node started alone with the environment variables ``env`` added, to its end
    (a node that refuses to start); its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.ros.plant_emulator_node"],
        env=dict(os.environ, **env),
        capture_output=True,
        text=True,
        timeout=60,
    )


def simulate_out(path, *args) -> str:
    """``piezo-scanner simulate ARGS --out PATH`` run as a user runs it (a process of its own);
    the path. Asserts that it succeeded."""
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "simulate", *args, "--out", str(path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return str(path)
