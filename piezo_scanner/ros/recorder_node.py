"""recorder: every topic of the graph to MCAP (ROS 2 profile), readable by Foxglove, the mcap CLI
and rosbag2.

Raw subscriptions (the bytes are written as they arrive), with the publishers' QoS, except that
the per-sample topics have a queue of ``queue_depth`` messages (2,000,000): with the publishers'
keep-all history, nothing is lost while the recorder's backlog stays below it, at any publisher rate
(docs/benchmarks.md). Composed with the loop (`run --out`) its subscriptions are drained every 10 ms
by the loop's thread (``take_in_batches``); in a process of its own it wakes per batch. Messages are
packed into chunks by :class:`piezo_scanner.recordings.mcap_writer.McapWriter`. It counts the
messages per topic and checks the sample index of ``drive`` and ``measurement`` for gaps; the counts
and gaps go into the file's metadata (``piezo_scanner.recordings.write``) and are printed at the
end. SIGINT, SIGTERM or SIGHUP finish the file (summary, indexes), and so does the death of the `run
--processes` that started it (the kernel sends it a SIGTERM: lifecycle.die_with_parent). After a
SIGKILL the file reads up to its last complete chunk: ``piezo_scanner.recordings.read.load(path,
recover=True)``. It never overwrites a file unless ``force`` is set. Its topics are relative
(``clock`` too): in the namespace of a graph (``-r __ns:=/NS``, as `run --namespace` starts it) it
records that graph. With ``max_bag_duration_s`` (simulated time) or ``max_bag_size_mb`` the
recording is split as rosbag2 splits a bag: a directory of files and metadata.yaml, each file with
the recorder's metadata records so far (:mod:`piezo_scanner.recordings.bagset`).
"""

from __future__ import annotations

import json
import os
import struct
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock, ScannerStatus
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

from piezo_scanner import __version__
from piezo_scanner.core.config import get_choice
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.recordings.bagset import LIMITS, SplitWriter, check_limit, open_writer
from piezo_scanner.recordings.continuity import SampleCheck
from piezo_scanner.recordings.ros2_profile import qos_yaml
from piezo_scanner.ros.diagnostics import DEPTH as DIAGNOSTICS_DEPTH
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.intra_process import LEAN_SUB
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.node_params import declare_all
from piezo_scanner.ros.parameters import LOG_TIMES, RECORDER_DEFAULTS
from piezo_scanner.ros.qos import (
    CLOCK_QOS,
    REFERENCE_QOS,
    SAMPLE_QOS,
    SAMPLE_TOPICS,
    STATUS_QOS,
    ZERO_DRIVE_QOS,
)
from piezo_scanner.ros.spin import BatchedListener, take_all

# topic -> (type, QoS, offset of its builtin_interfaces/Time in the CDR bytes, or None); all
# relative, so they follow the recorder's namespace (`-r __ns:=/g1`: /g1/drive, ..., /g1/clock, the
# plant's clock in that graph)
KNOWN = {
    "drive": (DriveCommand, SAMPLE_QOS, 12),
    "measurement": (Measurement, SAMPLE_QOS, 12),
    "reference": (ReferenceBlock, REFERENCE_QOS, None),
    "status": (ScannerStatus, STATUS_QOS, 4),
    "clock": (Clock, CLOCK_QOS, 4),
    "zero_drive": (DriveCommand, ZERO_DRIVE_QOS, 12),
    "lost_measurement": (DriveCommand, ZERO_DRIVE_QOS, 12),
}
KNOWN["/clock"] = KNOWN["clock"]  # the root graph's clock by its full name (replay looks it up so)
# every node's /diagnostics (absolute, as diagnostic_updater names it: every graph of the domain)
KNOWN["diagnostics"] = (DiagnosticArray, QoSProfile(depth=DIAGNOSTICS_DEPTH), 4)
KNOWN["/diagnostics"] = KNOWN["diagnostics"]


def known(topic: str):
    """(type, QoS, stamp offset) of a topic by its last name component ('clock', '/clock',
    '/g1/drive'), or None."""
    return KNOWN.get(topic.rsplit("/", 1)[-1])


def _type_name(msg_type) -> str:
    """'pkg/msg/Type', as the graph and the MCAP schema name it."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


LOG_TIME_TEXT = {  # the recording's 'log_time' entry for each choice of the parameter
    "wall": "wall: the wall-clock receive time of the recorder, ns since the Unix epoch",
    "simulated": "simulated: the message's simulated stamp, ns (a reference block: its first "
    "sample's time)",
}
BY_TYPE = {}  # each of our types: its QoS and stamp offset (of its first topic: drive's, not
for _t, _q, _o in KNOWN.values():  # zero_drive's)
    BY_TYPE.setdefault(_type_name(_t), (_t, _q, _o))
TIME = struct.Struct("<iI")


def reference_time(data: bytes, default_ns: int) -> tuple[int, int]:
    """(log time, start sample) of a reference block: its first sample's simulated time, ns;
    ``default_ns`` and -1 for bytes that are not a block (recorded as they came)."""
    try:
        m = unpack_reference_block(data)
    except ValueError:
        return default_ns, -1
    return (int(m.start_sample * 1e9 / m.rate_hz) if m.rate_hz > 0 else default_ns), m.start_sample


# after a loop node's 'finished' status, the recorder waits at most this long for the samples up to
# the scan's end that it has not yet received, then finishes its file and names the gap
END_WAIT_S = 3.0


def scan_end_reached(end_sample, checks: dict) -> bool:
    """Every per-sample topic (``checks``: SampleCheck by topic) holds the scan's samples up to
    ``end_sample`` (exclusive: the last reference block's end), recorded or named as gaps."""
    return (
        end_sample is not None
        and bool(checks)
        and all(c.next >= end_sample for c in checks.values())
    )


WALL_NS = 10**17  # a stamp above this (1973 on) is wall time; below it, simulated time


def first_block_after(reference_log, event: dict):
    """The start sample of the first reference block the recorder received after the node made the
    change ``event`` (its stamp when the node's clock is the wall clock, else when the event
    arrived): where a scan change (scan.*) takes effect, since the generator applies it from its
    next block on. None if no block came after it."""
    t = event["stamp_ns"] if event["stamp_ns"] > WALL_NS else event["received_ns"]
    return next((k for ns, k in sorted(reference_log) if ns > t), None)


class Recorder(BatchedListener, Node):
    NODE_NAME = "recorder"
    OUTPUT_PARAM = "output"  # the file it writes: named by a refusal of it (lifecycle.node_main)
    SHUTDOWN_S = 120.0  # time to take what is queued and write the summary

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, dict(RECORDER_DEFAULTS))
        self.params = p

        get_choice(p, "log_time", LOG_TIMES)
        self.newest_sim_ns = [0]  # the newest simulated stamp seen (log_time simulated), ns
        unknown = [t for t in p["topics"] if known(t) is None]
        if unknown:
            from piezo_scanner.core.errors import ConfigError

            raise ConfigError("topics", f"unknown {unknown}", " | ".join(KNOWN))
        for name in LIMITS:
            check_limit(name, p[name])  # (NaN passes the range of the parameter's descriptor)
        self._run_info_text = None  # run_info_file's text, once read
        self.writer = open_writer(
            p["output"],
            p["compression"],
            int(p["chunk_size"]),
            force=bool(p["force"]),
            max_bag_duration_s=p["max_bag_duration_s"],
            max_bag_size_mb=p["max_bag_size_mb"],
            on_split=self._write_metadata,
        )
        self.rate = p["loop_rate_hz"]
        self.counts: dict[str, int] = {}  # (filled per topic by _subscribe)
        self.checks: dict[str, SampleCheck] = {}
        self.subs = []
        self.subscribed: set[str] = set()
        self.reference_log: list[tuple[int, int]] = []  # (receive wall ns, start sample) a block
        self.end_sample = None  # the scan's end (the last reference block's), exclusive
        self.generator_id = int(self.params["senders.generator_id"])  # 0: any block ends the scan
        self.finished_seen = None  # wall time (monotonic) of the first 'finished' status
        self._done = False
        self._gaps_told: dict[str, int] = {}  # by topic: the newest gap warned of (tell_gaps)
        for topic in p["topics"]:
            self._subscribe(topic, *known(topic))
        self.watch = None
        if p["learn_parameters"]:
            from piezo_scanner.ros.graph_watch import GraphWatch

            self.watch = GraphWatch(self, self._newest_sample, self._write_event)
        self.diagnostics = Diagnostics(self)
        self.last_diagnostics = -1.0e9
        self.discover = bool(p["discover"])
        self.last_discovery = 0.0
        self.t_start = time.time()
        learnt = (
            " (and /parameter_events; the nodes' parameters through their services)"
            if self.watch is not None
            else ""
        )
        split = (
            f" (split: a directory of files; max_bag_duration_s {p['max_bag_duration_s']:g}, "
            f"max_bag_size_mb {p['max_bag_size_mb']:g})"
            if isinstance(self.writer, SplitWriter)
            else ""
        )
        self.get_logger().info(
            f"recording {', '.join(p['topics'])}{learnt} to {self.writer.path}{split}"
        )

    def _subscribe(self, topic, msg_type, qos, off) -> None:
        full = self.resolve_topic_name(topic)
        if full in self.subscribed:
            return
        per_sample = topic.rsplit("/", 1)[-1] in SAMPLE_TOPICS
        cid = self.writer.add_topic(
            full,
            _type_name(msg_type),
            qos_yaml(
                True,
                qos.durability.name == "TRANSIENT_LOCAL",
                qos.depth,
                keep_all=qos.history.name == "KEEP_ALL",
            ),
            timeline=per_sample,  # (a split recording's duration counts their stamps)
        )
        self.counts.setdefault(topic, 0)
        if per_sample:
            role = "controller" if topic.rsplit("/", 1)[-1] == "drive" else "plant"
            self.checks.setdefault(topic, SampleCheck(int(self.params[f"senders.{role}_id"])))
        handler = self._handler(topic, cid, off)
        if topic.rsplit("/", 1)[-1] in ("reference", "status"):
            handler = self._watching_the_end(topic.rsplit("/", 1)[-1], handler)
        if per_sample:  # a queue deeper than any backlog
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=int(self.params["queue_depth"]),
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE,
            )
        sub = self.create_subscription(msg_type, topic, handler, qos, raw=True, **LEAN_SUB)
        sub = self.intra_subscribe(sub)
        self.subs.append((sub, handler))
        self.subscribed.add(full)

    def _watching_the_end(self, kind: str, handler):
        """``handler`` of a reference or status topic that also notes the scan's end: the last
        reference block's end sample, and the first 'finished' status of a loop node."""

        def on_reference(data: bytes) -> None:
            handler(data)
            try:
                m = unpack_reference_block(data)
            except ValueError:
                return  # recorded as it came; the reader counts it malformed
            if m.last and (not self.generator_id or m.sender_id == self.generator_id):
                self.end_sample = int(m.start_sample) + len(m.x)

        def on_status(data: bytes) -> None:
            handler(data)
            if self.finished_seen is None:
                m = deserialize_message(data, ScannerStatus)
                if m.mode == "finished" and m.node != self.get_name():
                    self.finished_seen = time.monotonic()

        return on_reference if kind == "reference" else on_status

    def _check_end(self, now: float) -> None:
        """``done`` once the scan has ended (end_with_scan): every per-sample topic holds the
        samples up to the last reference block's end, or END_WAIT_S passed after a loop node said
        'finished'."""
        if self._done or not self.params["end_with_scan"]:
            return
        if scan_end_reached(self.end_sample, self.checks):
            self._done = True
            n_gaps = sum(len(c.gaps) for c in self.checks.values())
            got = (
                f"every sample up to it is in, but for {n_gaps} gap(s) named in the file"
                if n_gaps
                else "every sample up to it is in"
            )
            self.get_logger().info(
                f"the scan ended at sample {self.end_sample - 1}: {got}; finishing the file "
                "(end_with_scan: false records until stopped)"
            )
        elif self.finished_seen is not None and now - self.finished_seen > END_WAIT_S:
            self._done = True
            got = {t: c.next for t, c in self.checks.items()}
            self.get_logger().warning(
                f"the loop finished {END_WAIT_S:g} s ago, the scan's end ({self.end_sample}) "
                f"not reached on every topic (next sample by topic: {got}): finishing the file; "
                "what is missing is named as a gap"
            )

    def _newest_sample(self) -> int:
        return max((c.next - 1 for c in self.checks.values()), default=-1)

    def _write_event(self, data: bytes) -> None:
        """A parameter event of the graph's nodes (GraphWatch) into the file, stamped with the
        simulated time of the newest sample seen."""
        topic = "/parameter_events"
        if topic not in self.writer.channels:
            self.writer.add_topic(
                topic, "rcl_interfaces/msg/ParameterEvent", qos_yaml(True, False, 1000)
            )
            self.counts.setdefault(topic, 0)
        sim = int(max(self._newest_sample(), 0) * 1e9 / self.rate)
        log = sim if self.params["log_time"] == "simulated" else time.time_ns()
        self.writer.write(
            self.writer.channels[topic], data, log, sim, self.counts[topic] & 0xFFFFFFFF
        )
        self.counts[topic] += 1

    def discover_topics(self) -> None:
        """Subscribe to every topic of the graph whose type is one of ours (namespaced graphs
        too)."""
        for name, types in self.get_topic_names_and_types():
            for t in types:
                if t in BY_TYPE and name not in self.subscribed:
                    self._subscribe(name, *BY_TYPE[t])

    def _handler(self, topic, cid, off):
        """The writer of a topic's messages: log time the receive wall time or (log_time
        simulated) the message's simulated stamp, chosen here once."""
        counts, writer, check = self.counts, self.writer, self.checks.get(topic)
        reference_log = self.reference_log

        def on_bytes(data: bytes) -> None:
            now = time.time_ns()
            if off is not None:
                sec, ns = TIME.unpack_from(data, off)
                pub = sec * 1_000_000_000 + ns
            else:  # a reference block: its first sample's time
                pub, start = reference_time(data, now)
                if start >= 0:
                    reference_log.append((now, start))
            writer.write(cid, data, now, pub, counts[topic] & 0xFFFFFFFF)
            counts[topic] += 1
            if check is not None:
                check.see_message(data)

        newest = self.newest_sim_ns

        def on_bytes_simulated(data: bytes) -> None:
            if off is not None:
                sec, ns = TIME.unpack_from(data, off)
                pub = sec * 1_000_000_000 + ns
                if pub > newest[0]:
                    newest[0] = pub
            else:  # a reference block: its first sample's time
                pub, start = reference_time(data, newest[0])
                if start >= 0:
                    reference_log.append((time.time_ns(), start))
            writer.write(cid, data, pub, pub, counts[topic] & 0xFFFFFFFF)
            counts[topic] += 1
            if check is not None:
                check.see_message(data)

        simulated = self.params["log_time"] == "simulated"
        single = on_bytes_simulated if simulated else on_bytes
        if check is not None and off is not None:
            single.many = self._batch_handler(topic, cid, off, single, simulated)
        return single

    def _batch_handler(self, topic, cid, off, single, simulated):
        """The writer of a batch of a per-sample topic's messages (its intra-process queue, taken
        at once): one numpy pass for a batch of messages of one size, the stamps, indices and
        checks as :meth:`_handler`'s; a batch of mixed sizes (a rogue message) one at a time. The
        log time of the batch (log_time wall) is the time it was taken."""

        counts, writer, check, newest = (
            self.counts,
            self.writer,
            self.checks[topic],
            self.newest_sim_ns,
        )
        layouts: dict = {}

        def many(batch: list) -> None:
            size = len(batch[0])
            if len(batch) < 8 or any(len(d) != size for d in batch):
                for d in batch:
                    single(d)
                return
            layout = layouts.get(size)
            if layout is None:
                layout = layouts[size] = np.dtype(
                    {
                        "names": ["k", "sec", "ns"],
                        "formats": ["<u8", "<i4", "<u4"],
                        "offsets": [4, off, off + 4],
                        "itemsize": size,
                    }
                )
            data = b"".join(batch)
            fields = np.frombuffer(data, layout)
            pub = fields["sec"].astype(np.int64) * 1_000_000_000 + fields["ns"]
            if simulated:
                log = pub
                newest[0] = max(newest[0], int(pub.max()))
            else:
                log = time.time_ns()
            writer.write_batch(cid, data, size, log, pub, counts[topic])
            counts[topic] += len(batch)
            ks = fields["k"]
            if int(ks[0]) == check.next and bool(np.all(np.diff(ks) == 1)):  # the usual run
                check.next += len(ks)
            else:
                for k in ks.tolist():
                    check.see(k)

        return many

    def publish_diagnostics(self, now: float) -> None:
        """Its /diagnostics once a second: OK while it records, WARN once a per-sample topic has a
        gap; key values: messages, gaps and duplicates per topic, the output file."""
        from diagnostic_msgs.msg import DiagnosticStatus

        self.last_diagnostics = now
        gaps = {t: c.gaps for t, c in self.checks.items()}
        n_gaps = sum(len(g) for g in gaps.values())
        level = DiagnosticStatus.WARN if n_gaps else DiagnosticStatus.OK
        text = f"recording; gaps: {n_gaps}" if n_gaps else "recording"
        values = {f"messages {t}": n for t, n in self.counts.items()}
        values.update({f"gaps {t}": len(g) for t, g in gaps.items()})
        values.update({f"duplicates {t}": c.duplicates for t, c in self.checks.items()})
        values["output"] = self.writer.path
        self.diagnostics.publish(now, level, text, values)

    def tell_gaps(self) -> None:
        """A warning for each gap found since the last call: a run of samples of a per-sample
        topic that did not come, named in the file's metadata."""
        for topic, c in self.checks.items():
            told = self._gaps_told.get(topic, -1)  # the last sample of the newest gap told
            new = []  # (the gaps are in order: the new ones are at the end)
            for g in reversed(c.gaps):
                if g[0] <= told:
                    break
                new.append(g)
            for a, b in reversed(new):
                self.get_logger().warning(
                    f"{topic}: samples {a}-{b} missing so far; named as a gap in the file unless "
                    "they still come (a controller fault, a node restarted, or this recorder "
                    "stopped or starved of CPU past its lease of about 2 s: docs/faults.md)"
                )
            if c.gaps:
                self._gaps_told[topic] = max(told, c.gaps[-1][1])

    def poll(self, now: float) -> None:
        self.writer.poll()  # a chunk compressed in the meantime reaches the disk now
        self.tell_gaps()
        self._check_end(now)
        if now - self.last_diagnostics >= 1.0:
            self.publish_diagnostics(now)
        if self.watch is not None:
            self.watch.poll(now)
        if self.discover and now - self.last_discovery > 0.5:
            self.last_discovery = now
            self.discover_topics()

    @property
    def done(self) -> bool:
        """The scan has ended and its samples are in (end_with_scan): the node's process finishes
        the file and exits."""
        return self._done

    def summary(self) -> dict:
        return {
            "messages": dict(self.counts),
            "gaps": {t: c.gaps for t, c in self.checks.items()},
            "duplicates": {t: c.duplicates for t, c in self.checks.items()},
            "samples": {t: c.next for t, c in self.checks.items()},
            "rate_hz": self.rate,
            "package_version": __version__,
            "log_time": LOG_TIME_TEXT[self.params["log_time"]],
            "publish_time": "simulated time of the sample (its stamp), ns",
            # the loop's senders it was given (senders.*): the reader keeps to them
            "senders": {
                k: int(self.params[k])
                for k in ("senders.plant_id", "senders.controller_id", "senders.generator_id")
                if int(self.params[k])
            },
        }

    def _run_info(self) -> str:
        """The run's info: run_info_file's text (read once: the file is removed at the end),
        else the run_info parameter."""
        if self._run_info_text is None:
            self._run_info_text = self.params["run_info"]
            path = self.params["run_info_file"]
            if path and os.path.exists(path):
                with open(path, encoding="utf-8") as fh:
                    self._run_info_text = fh.read()
        return self._run_info_text

    def _write_metadata(self, writer, extra_metadata: dict | None = None) -> dict:
        """The recorder's metadata records into ``writer``'s file: counts, gaps and samples so far
        (piezo_scanner.recording), config and run info (piezo_scanner.parameters), the nodes'
        parameters and their changes so far (piezo_scanner.graph). At the end, and into each file
        of a split recording as it is finished (a reader takes the last file's that holds each)."""
        s = self.summary()
        writer.metadata("piezo_scanner.recording", {k: json.dumps(v) for k, v in s.items()})
        cfg = self.params["config_file"]
        # the path as the user would write it: relative to the working directory when under it
        here = os.getcwd() + os.sep
        shown = os.path.relpath(cfg) if cfg.startswith(here) else cfg
        info = {"config_file": shown, "run_info": self._run_info()}
        if cfg and os.path.exists(cfg):
            with open(cfg, encoding="utf-8") as fh:
                info["config_text"] = fh.read()
        for k, v in (extra_metadata or {}).items():
            info[k] = v if isinstance(v, str) else json.dumps(v)
        writer.metadata("piezo_scanner.parameters", info)
        if self.watch is not None:
            graph = self.watch.metadata()
            for e in graph["parameter_events"]:
                e["first_block_after"] = first_block_after(self.reference_log, e)
            writer.metadata("piezo_scanner.graph", {k: json.dumps(v) for k, v in graph.items()})
        return s

    def finish(self, extra_metadata: dict | None = None, wait_for_acks: bool = True) -> dict:
        """Take what is still queued, then write counts, gaps and parameters and close the file
        (of a split recording: its last file, and metadata.yaml)."""
        if self.writer.closed:
            return self.summary()
        for sub, handler in self.subs:
            take_all(sub, handler)
        if self.watch is not None:
            self.watch.drain()  # the parameter events still queued
        writer = self.writer.writer if isinstance(self.writer, SplitWriter) else self.writer
        s = self._write_metadata(writer, extra_metadata)
        path = self.params["run_info_file"]
        if path and os.path.exists(path):
            os.unlink(path)
        self.writer.finish()
        self.tell_gaps()
        gaps = sum(len(g) for g in s["gaps"].values())
        line = ", ".join(f"{t}: {n}" for t, n in s["messages"].items())
        if gaps:
            runs = "; ".join(
                f"{t} " + ", ".join(f"{a}-{b}" for a, b in g[:3]) + (" ..." if len(g) > 3 else "")
                for t, g in s["gaps"].items()
                if g
            )
            self.get_logger().warning(f"{self.writer.path}: {line}; gaps: {gaps} ({runs})")
        else:
            self.get_logger().info(f"{self.writer.path}: {line}; gaps: {gaps}")
        return s


def main(args=None):
    run_node(Recorder, args)


if __name__ == "__main__":
    main()
