"""live_view: the graph served live to Foxglove (the app, in a browser or on the desktop) through a
Foxglove WebSocket server of the ``foxglove-sdk`` package.

Subscribes to those of ``drive``, ``measurement``, ``reference`` and ``status`` that
``serve_topics`` names (default: all but ``drive``), by relative names: in the namespace of a graph
(``-r __ns:=/NS``) it serves that graph. Not to ``clock``: a subscriber of ``clock`` would count
among the plant's ``min_clock_subscribers``, which stand for the raster generator. Channels (one
server serves one graph, so their names carry no namespace, and one layout,
``config/foxglove_layout.json``, fits every graph):

* ``/drive``, ``/measurement``: every (``loop_rate_hz`` / ``rate_hz``)-th sample (sample index
  divisible by it), the CDR bytes as they came, message encoding ``cdr``, schema encoding
  ``ros2msg`` with the text the recorder writes (``recordings.ros2_profile.schema_text``);
* ``/reference``, ``/status``: every message, the same way;
* with ``measurement`` and ``reference``, the derived series, JSON: ``/live/tracking_error``
  (``d_x``, the desired ``d_x`` of the reference block holding the sample, joined by sample index,
  and ``error_m = d_x - desired``, m), ``/live/xy`` (``d_x``, ``d_y``, m: the raster path) and
  ``/live/rms_error`` (the RMS of ``error_m`` over the served samples of the last ``rms_window_s``
  of simulated time, m);
* with ``status``, ``/live/loop_state`` (JSON): the plant's ``mode`` with each of its statuses
  (``running``, ``paused`` while the plant's pause service holds the loop, ``fault``, ...) and
  ``paused``, so that a paused loop reads as such, not as a stalled one (docs/protocol.md).

Every JSON message carries its ``sample`` and simulated time ``t_s``; the messages' log time is the
wall-clock time at which the live view sent them.

Its cost to the loop (``benchmarks/live_cost.py``): per-sample subscriptions are best effort (a
publisher neither keeps samples for it nor waits for it; a sample it misses is one a person would
not see), taken in batches (composed: drained by the loop's thread every TAKE_BATCH_S, not waited
on; in a process of its own: woken per batch), and a per-sample message costs one read of its
sample index unless it is served. Nothing is encoded for a channel no client subscribes to. Most
of the cost is the middleware's delivery of every sample to one more reader, in the publisher's
thread: hence ``drive`` only on request. Its ``measurement`` subscription counts among the
plant's ``min_subscribers``: composed, `run --live` raises the plant's by one, so that the loop
waits for it; with one process per node, `run --live` starts it first and waits for its
subscription.
"""

from __future__ import annotations

import collections
import math
import os
import struct

import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR
from piezo_scanner.core.errors import ConfigError
from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.recordings.ros2_profile import schema_text
from piezo_scanner.ros.intra_process import LEAN_SUB
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.loop_node import PLANT_NODE
from piezo_scanner.ros.node_params import declare_all
from piezo_scanner.ros.parameters import LIVE_VIEW_DEFAULTS
from piezo_scanner.ros.qos import SAMPLE_TOPICS
from piezo_scanner.ros.recorder_node import BY_TYPE, KNOWN
from piezo_scanner.ros.spin import BatchedListener

LAYOUT_FILE = os.path.join(PACKAGE_CONFIG_DIR, "foxglove_layout.json")
# SAMPLE_TOPICS (qos): decimated to rate_hz
WHOLE_TOPICS = ("reference", "status")  # every message
RAW_TOPICS = SAMPLE_TOPICS + WHOLE_TOPICS
# per-sample subscriptions: best effort, a queue that holds many batches (0.25 s at 20 kHz)
SAMPLE_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=5000,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
SAMPLE = struct.Struct("<Q")  # the sample index, after the 4-byte CDR header of drive, measurement
MAX_BLOCKS = 32  # reference blocks kept for the join (the generator publishes 4 ahead)
MAX_PENDING = 4096  # served measurements waiting for their reference block


def _number(desc: str) -> dict:
    return {"type": "number", "description": desc}


_COMMON = {
    "sample": {"type": "integer", "description": "sample index"},
    "t_s": _number("simulated time of the sample, s"),
}
# topic -> JSON schema of the derived series
DERIVED = {
    "/live/tracking_error": {
        "title": "piezo_scanner.TrackingError",
        "type": "object",
        "properties": {
            **_COMMON,
            "d_x_m": _number("measured x displacement, m"),
            "desired_d_x_m": _number("desired x displacement (the reference block's), m"),
            "error_m": _number("tracking error d_x - desired d_x, m"),
        },
    },
    "/live/xy": {
        "title": "piezo_scanner.XYPath",
        "type": "object",
        "properties": {
            **_COMMON,
            "d_x_m": _number("measured x displacement, m"),
            "d_y_m": _number("measured y displacement, m"),
        },
    },
    "/live/rms_error": {
        "title": "piezo_scanner.RunningRms",
        "type": "object",
        "properties": {
            **_COMMON,
            "rms_error_m": _number("RMS of the tracking error over the window, m"),
            "window_s": _number("the window, simulated s"),
            "window_samples": {
                "type": "integer",
                "description": "served samples in the window",
            },
        },
    },
    "/live/loop_state": {
        "title": "piezo_scanner.LoopState",
        "type": "object",
        "properties": {
            **_COMMON,
            "mode": {
                "type": "string",
                "description": "the plant's mode: waiting | running | paused | fault | finished",
            },
            "paused": {
                "type": "boolean",
                "description": "the loop is held by the plant's pause service (not a stall)",
            },
        },
    },
}
# the topics each derived series is made from
DERIVED_FROM = {
    "/live/tracking_error": ("measurement", "reference"),
    "/live/xy": ("measurement", "reference"),
    "/live/rms_error": ("measurement", "reference"),
    "/live/loop_state": ("status",),
}
TYPE_NAMES = {t: name for name, (t, _q, _o) in BY_TYPE.items()}


def served_topics(topics=LIVE_VIEW_DEFAULTS["serve_topics"]) -> list[str]:
    """The channel topics a live view with ``serve_topics`` = ``topics`` serves."""
    derived = [t for t in DERIVED if set(DERIVED_FROM[t]) <= set(topics)]
    return [f"/{t}" for t in RAW_TOPICS if t in topics] + derived


def connect_line(url: str) -> str:
    """The one line that says how to watch: the URL and the layout to import."""
    return (
        f"live view: {url} (Foxglove: Open connection > Foxglove WebSocket > {url}; Layouts > "
        f"Import from file > {LAYOUT_FILE})"
    )


class RunningRms:
    """RMS over the last ``n`` values pushed; the sum is recomputed exactly every ``n`` pushes."""

    def __init__(self, n: int):
        self.values: collections.deque[float] = collections.deque(maxlen=max(1, n))
        self.sum_sq = 0.0
        self._since = 0

    def push(self, e: float) -> float:
        v = self.values
        if len(v) == v.maxlen:
            self.sum_sq -= v[0] * v[0]
        v.append(e)
        self.sum_sq += e * e
        self._since += 1
        if self._since >= v.maxlen:
            self.sum_sq = math.fsum(x * x for x in v)
            self._since = 0
        return math.sqrt(max(self.sum_sq, 0.0) / len(v))


class LiveView(BatchedListener, Node):
    NODE_NAME = "live_view"

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, dict(LIVE_VIEW_DEFAULTS))
        self.params = p
        self.rate = float(p["loop_rate_hz"])
        self.topics = [t for t in RAW_TOPICS if t in p["serve_topics"]]
        if not self.topics or len(self.topics) != len(set(p["serve_topics"])):
            raise ConfigError(
                "serve_topics", repr(list(p["serve_topics"])), f"some of {', '.join(RAW_TOPICS)}"
            )
        step = self.rate / p["rate_hz"]
        if p["rate_hz"] > self.rate or abs(step - round(step)) > 1e-9 * step:
            raise ConfigError(
                "rate_hz",
                f"{p['rate_hz']!r} does not divide loop_rate_hz {self.rate:g}",
                f"a divisor of {self.rate:g} Hz, e.g. 1000, 500, 100",
            )
        self.step = int(round(step))
        self.window_n = max(1, int(round(p["rms_window_s"] * p["rate_hz"])))
        self.rms = RunningRms(self.window_n)
        self.blocks: dict[int, object] = {}  # start sample -> desired d_x per sample (array), m
        self.pending: collections.deque = collections.deque(maxlen=MAX_PENDING)
        self.last_served = {t: -1 for t in SAMPLE_TOPICS}  # sample index
        self.served = {t: 0 for t in self.topics}  # messages served per topic (tests, log)
        self.server = self._start_server(p)
        self.url = f"ws://{p['host']}:{self.server.port}"
        self.subs = []
        for topic in self.topics:
            msg_type, qos, _ = KNOWN[topic]
            handler = self._handler(topic)
            sub = self.create_subscription(
                msg_type,
                topic,
                handler,
                SAMPLE_SUB_QOS if topic in SAMPLE_TOPICS else qos,
                raw=True,
                **LEAN_SUB,
            )
            self.subs.append((sub, handler))
        self.get_logger().info(
            f"{connect_line(self.url)}; serving {', '.join(self.topics)}, every {self.step}th "
            f"sample ({p['rate_hz']:g} Hz simulated)"
        )

    def _start_server(self, p):
        import foxglove
        from foxglove import Channel, Schema

        self.fox = foxglove.Context()
        try:
            server = foxglove.start_server(
                name=f"piezo_scanner {self.get_namespace()}".rstrip("/ "),
                host=p["host"],
                port=int(p["port"]),
                context=self.fox,
            )
        except RuntimeError as exc:
            why = str(exc).split(": ", 1)[-1]  # "FoxgloveError: Failed to bind port: ..."
            raise ConfigError(
                "port",
                f"{p['port']} on {p['host']}: {why}",
                "a free TCP port (0: any), on an address of this machine",
            ) from None
        self.channels = {}
        for topic in self.topics:
            name = TYPE_NAMES[KNOWN[topic][0]]
            schema = Schema(name=name, encoding="ros2msg", data=schema_text(name).encode())
            self.channels[topic] = Channel(
                f"/{topic}", schema=schema, message_encoding="cdr", context=self.fox
            )
        self.derived = {
            t: Channel(t, schema=DERIVED[t], context=self.fox)
            for t in served_topics(self.topics)
            if t in DERIVED
        }
        return server

    def _handler(self, topic):
        channel = self.channels[topic]
        served = self.served
        if topic in WHOLE_TOPICS:
            on_block = (
                self._on_reference
                if topic == "reference" and "/live/tracking_error" in self.derived
                else self._on_status
                if topic == "status" and "/live/loop_state" in self.derived
                else None
            )

            def on_bytes(data: bytes) -> None:
                if on_block is not None:
                    on_block(data)
                if channel.has_sinks():
                    channel.log(data)
                served[topic] += 1

            return on_bytes
        step, unpack, last = self.step, SAMPLE.unpack_from, self.last_served
        on_measurement = (
            self._on_measurement
            if topic == "measurement" and "/live/tracking_error" in self.derived
            else None
        )

        def on_sample(data: bytes) -> None:
            k = unpack(data, 4)[0]
            # not served, or a copy (a retransmission, drive 0 at the start too); sample 0 after
            # later ones starts a new scan
            if k % step or (k <= last[topic] and (k or last[topic] == 0)):
                return
            last[topic] = k
            served[topic] += 1
            if channel.has_sinks():
                channel.log(data)
            if on_measurement is not None:
                on_measurement(data)

        return on_sample

    def _on_reference(self, data: bytes) -> None:

        try:
            m = unpack_reference_block(data)
        except ValueError:
            return
        self.blocks[int(m.start_sample)] = np.asarray(m.desired_dx, dtype=float)
        while len(self.blocks) > MAX_BLOCKS:
            self.blocks.pop(min(self.blocks))
        if self.pending:
            waiting, self.pending = list(self.pending), collections.deque(maxlen=MAX_PENDING)
            for row in waiting:
                self._serve(*row)

    def _on_status(self, data: bytes) -> None:
        """The plant's mode, on ``/live/loop_state`` (kept as ``loop_state``)."""
        from piezo_scanner_msgs.msg import ScannerStatus
        from rclpy.serialization import deserialize_message

        try:
            m = deserialize_message(data, ScannerStatus)
        except Exception:  # noqa: BLE001 - a malformed message is not served
            return
        if m.node != PLANT_NODE:
            return
        k = int(m.sample)
        self.loop_state = {
            "sample": k,
            "t_s": k / self.rate,
            "mode": m.mode,
            "paused": m.mode == "paused",
        }
        ch = self.derived["/live/loop_state"]
        if ch.has_sinks():
            ch.log(self.loop_state)

    loop_state: dict | None = None  # the newest of /live/loop_state

    def _desired(self, k: int) -> float | None:
        for start, desired in self.blocks.items():
            if start <= k < start + len(desired):
                return float(desired[k - start])
        return None

    def _on_measurement(self, data: bytes) -> None:
        k, _, _, _, _, dx, dy, _ = wire.unpack_measurement(data)
        t = k / self.rate
        xy = self.derived["/live/xy"]
        if xy.has_sinks():
            xy.log({"sample": k, "t_s": t, "d_x_m": dx, "d_y_m": dy})
        self._serve(k, t, dx)

    def _serve(self, k: int, t: float, dx: float) -> None:
        """The tracking error and its running RMS of sample k, once its reference block is here."""
        desired = self._desired(k)
        if desired is None:
            self.pending.append((k, t, dx))
            return
        e = dx - desired
        rms = self.rms.push(e)
        err, run = self.derived["/live/tracking_error"], self.derived["/live/rms_error"]
        if err.has_sinks():
            err.log({"sample": k, "t_s": t, "d_x_m": dx, "desired_d_x_m": desired, "error_m": e})
        if run.has_sinks():
            run.log(
                {
                    "sample": k,
                    "t_s": t,
                    "rms_error_m": rms,
                    "window_s": len(self.rms.values) / self.params["rate_hz"],
                    "window_samples": len(self.rms.values),
                }
            )

    def poll(self, now: float) -> None:
        pass

    @property
    def done(self) -> bool:
        return False

    def finish(self, wait_for_acks: bool = True) -> dict:
        """Serve what is still queued, stop the server; the messages served per topic."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            from piezo_scanner.ros.spin import take_all

            for sub, handler in self.subs:
                take_all(sub, handler)
            server.stop()
        return dict(self.served)

    def destroy_node(self):
        self.finish()
        return super().destroy_node()


def main(args=None):
    run_node(LiveView, args)


if __name__ == "__main__":
    main()
