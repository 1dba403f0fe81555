"""replay: a recording's messages published again as raw bytes, with their recorded timing in
simulated time.

``rate`` scales the timing (2.0: twice as fast; 0: as fast as possible). ``/clock`` is published
from the recording's simulated time when the recording has none. ``loop`` starts again at the end;
``topics`` picks some of the recorded topics (all when empty). ``file``: an MCAP recording, or a
split one (its directory or metadata.yaml: its files played in order, as one).
"""

from __future__ import annotations

import importlib
import time

from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.recordings.bagset import recording_files
from piezo_scanner.recordings.mcap_reader import CutShort, channel_encodings, chunk_text, iter_raw
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.loop_node import flush
from piezo_scanner.ros.node_interface import SpunNodeDefaults
from piezo_scanner.ros.node_params import declare_all
from piezo_scanner.ros.parameters import REPLAY_DEFAULTS
from piezo_scanner.ros.qos import CLOCK_QOS, SAMPLE_QOS, RCLError
from piezo_scanner.ros.recorder_node import KNOWN


def _msg_class(schema_name: str):
    """The Python class of the ROS 2 message type 'pkg/msg/Type'; None when this environment has
    no such type."""
    pkg, _, name = schema_name.replace("/msg/", "/").partition("/")
    if not pkg.isidentifier() or not name.isidentifier():
        return None
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name, None)
    except ImportError:
        return None


def _check_channels(path: str, wanted: set[str]) -> tuple[dict, dict]:
    """The message class and the schema name of each topic to replay; a ConfigError naming the
    first one that is not a ROS 2 message this environment can publish (another encoding than CDR,
    e.g. an MCAP of JSON messages, or an unknown type)."""
    classes, encodings = {}, {}
    for part in recording_files(path):
        for topic, enc in channel_encodings(part).items():
            encodings.setdefault(topic, enc)
    schemas = {
        t: e[0]
        for t, e in encodings.items()
        if not wanted or t in wanted or t.lstrip("/") in wanted
    }
    for topic, (schema, schema_enc, msg_enc) in encodings.items():
        if wanted and topic not in wanted and topic.lstrip("/") not in wanted:
            continue
        if msg_enc != "cdr" or (schema_enc and schema_enc != "ros2msg"):
            raise ConfigError(
                "file",
                f"{path}: topic {topic!r} holds {msg_enc or 'unknown'} messages (schema "
                f"{schema or 'none'!r}, {schema_enc or 'no schema encoding'}), not ROS 2 CDR",
                "a recording of ROS 2 messages (message encoding cdr, schema ros2msg); "
                "--topics picks the ones to replay",
            )
        cls = _msg_class(schema)
        if cls is None:
            raise ConfigError(
                "file",
                f"{path}: topic {topic!r} has the message type {schema!r}, unknown here",
                "a recording of message types this environment has (source the workspace that "
                "defines them); --topics picks the ones to replay",
            )
        classes[topic] = cls
    return classes, schemas


def recorded_messages(path: str, damaged: list | None = None):
    """(topic, schema, data, log time, publish time) of every message of the recording at
    ``path`` in file order: a file, or each file of a split recording in turn (a file cut short
    read up to its last complete chunk). A chunk that fails its checks is skipped and appended to
    ``damaged`` (mcap_reader.iter_raw); without the list it raises."""
    parts = recording_files(path)
    for i, part in enumerate(parts):
        try:
            yield from iter_raw(part, recover=True, damaged=damaged)
        except CutShort:  # a split recording's last file, its writer stopped before a chunk
            if i == 0 or i < len(parts) - 1:
                raise


class Messages:
    """The messages to replay, (topic, data, publish time), read from the file as they are
    replayed (a few chunks in memory, whatever the recording's length): ``peek()``, ``pop()``,
    ``rewind()`` (for ``loop``). Damaged chunks are skipped, each said once in a warning."""

    def __init__(self, path: str, wanted: set[str], logger=None):
        self.path, self.wanted, self.logger = path, wanted, logger
        self._said: set = set()  # the damaged chunks said (by offset and file), once each
        self.rewind()

    def rewind(self) -> None:
        self.damaged: list = []
        self._it = (
            (topic, data, pub)
            for topic, _schema, data, _log, pub in recorded_messages(self.path, self.damaged)
            if not self.wanted or topic in self.wanted or topic.lstrip("/") in self.wanted
        )
        self._next = None
        self.peek()

    def peek(self):
        """The next message, or None at the end."""
        if self._next is None:
            self._next = next(self._it, None)
            self._say_damaged()
        return self._next

    def pop(self) -> None:
        self._next = None

    def _say_damaged(self) -> None:

        for entry in self.damaged:
            key = (entry.get("file"), entry.get("offset"))
            if key not in self._said and self.logger is not None:
                self.logger.warning(f"{chunk_text(entry)}; its messages are not replayed")
            self._said.add(key)


def _message_count(path: str, topics: dict) -> int | None:
    """The messages of ``topics`` the recording's files hold, by their statistics; None when a
    file has none (a writer that did not finish)."""
    from mcap.reader import make_reader

    total = 0
    for part in recording_files(path):
        try:
            with open(part, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - no summary to read
            return None
        if summary is None or summary.statistics is None:
            return None
        for cid, n in summary.statistics.channel_message_counts.items():
            if summary.channels[cid].topic in topics:
                total += n
    return total


class Replay(SpunNodeDefaults, Node):
    NODE_NAME = "replay"

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, dict(REPLAY_DEFAULTS))
        self.params = p
        if not p["file"]:
            raise ConfigError("file", "missing", "the .mcap recording to replay")
        if not (0.0 <= p["rate"] <= 1e6):
            raise ConfigError("rate", f"{p['rate']}", "[0, 1e6]; 0 = as fast as possible")
        wanted = {t for t in p["topics"] if t}
        classes, topics = _check_channels(p["file"], wanted)
        self.messages = Messages(p["file"], wanted, self.get_logger())
        if self.messages.peek() is None:
            raise ConfigError(
                "file",
                f"{p['file']} holds no messages on {sorted(wanted) or 'any topic'}",
                "a recording of this package's topics",
            )
        self.pubs = {}
        for topic, schema in topics.items():
            qos = KNOWN.get(
                topic.rsplit("/", 1)[-1] if topic != "/clock" else "/clock", (None, SAMPLE_QOS)
            )[1]
            self.pubs[topic] = self.create_publisher(
                classes.get(topic) or _msg_class(schema), topic, qos
            )
        self.clock = (
            None if "/clock" in topics else self.create_publisher(Clock, "/clock", CLOCK_QOS)
        )
        self.index = 0  # messages replayed in this round (loop: each round from 0)
        self.t0_wall = None
        self.t0_sim = self.messages.peek()[2]
        self.done = False
        self.published = 0
        self.refused = 0  # publishes a lagging keep-all reader refused (tried again)
        self.wait_started = self.wait_logged = None
        self.gave_up = False
        self.diagnostics = Diagnostics(self)
        self.last_diagnostics = -1.0e9
        self.total = _message_count(p["file"], topics)  # None: a file without statistics
        count = f"{self.total} messages" if self.total is not None else "the messages"
        self.get_logger().info(f"replaying {count} of {', '.join(topics)} at rate {p['rate']:g}")

    def fast_subs(self):
        return []

    def _wait_log(self, now: float, need: int, have: dict) -> None:
        """While waiting for subscribers: a line after 1 s and every 5 s, and the end (``done``,
        ``gave_up``) after ``wait_timeout_s``."""
        if self.wait_started is None:
            self.wait_started = self.wait_logged = now
            return
        waited = now - self.wait_started
        limit = self.params["wait_timeout_s"]
        counts = ", ".join(f"{t}: {n}" for t, n in have.items())
        if limit and waited > limit:
            self.get_logger().error(
                f"no {need} subscriber(s) on every replayed topic within {limit:g} s "
                f"(wait_timeout_s; have {counts}): nothing replayed"
            )
            self.gave_up = self.done = True
        elif now - self.wait_logged > (1.0 if self.wait_logged == self.wait_started else 5.0):
            self.wait_logged = now
            self.get_logger().info(
                f"waiting for {need} subscriber(s) on every replayed topic ({counts}) for "
                f"{waited:.0f} s; wait_for_subscribers: 0 starts at once"
            )

    def publish_diagnostics(self, now: float) -> None:
        """Its /diagnostics once a second: OK while it replays or has replayed everything, WARN
        while it waits for subscribers, ERROR when it gave up waiting."""
        from diagnostic_msgs.msg import DiagnosticStatus

        self.last_diagnostics = now
        if self.gave_up:
            level, text = DiagnosticStatus.ERROR, "gave up waiting for subscribers"
        elif self.t0_wall is None:
            level, text = DiagnosticStatus.WARN, "waiting for subscribers"
        else:
            level, text = DiagnosticStatus.OK, "finished" if self.done else "replaying"
        values = {
            "published": self.published,
            "messages": self.total if self.total is not None else -1,
            "refused": self.refused,
            "rate": self.params["rate"],
        }
        self.diagnostics.publish(now, level, text, values)

    def poll(self, now: float) -> None:
        """Publish every message whose time has come (all of them at rate 0)."""
        if now - self.last_diagnostics >= 1.0:
            self.publish_diagnostics(now)
        if self.done:
            return
        if self.t0_wall is None:
            need = int(self.params["wait_for_subscribers"])
            have = {t: pub.get_subscription_count() for t, pub in self.pubs.items()}
            if need and min(have.values()) < need:
                self._wait_log(now, need, have)
                return
            self.t0_wall = now
        rate = self.params["rate"]
        msgs = self.messages
        while (m := msgs.peek()) is not None:
            topic, data, pub = m
            if rate > 0 and (pub - self.t0_sim) / 1e9 / rate > now - self.t0_wall:
                break
            try:
                self.pubs[topic].publish(data)
            except RCLError:  # a keep-all writer whose reader lags: try again next turn
                self.refused += 1
                break
            msgs.pop()
            self.published += 1
            if self.clock is not None and topic.endswith("measurement") and self.index % 200 == 0:
                c = Clock()
                c.clock.sec, c.clock.nanosec = divmod(pub, 1_000_000_000)
                self.clock.publish(c)
            self.index += 1
            if rate > 0 and self.index % 256 == 0:
                break  # let the loop breathe
        if msgs.peek() is None:
            if self.params["loop"]:
                msgs.rewind()
                self.index, self.t0_wall = 0, time.monotonic()
            else:
                self.done = True

    def finish(self, wait_for_acks: bool = True) -> None:

        if wait_for_acks:
            flush(*self.pubs.values())


def main(args=None):
    run_node(Replay, args)


if __name__ == "__main__":
    main()
