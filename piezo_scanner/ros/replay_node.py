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
from piezo_scanner.ros.parameters import REPLAY_DEFAULTS
from piezo_scanner.ros.spin import run_node
from piezo_scanner.recordings.bagset import recording_files
from piezo_scanner.recordings.mcap_io import CutShort, channel_encodings, iter_raw
from piezo_scanner.ros.recorder_node import KNOWN
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.ros_io import CLOCK_QOS, SAMPLE_QOS, RCLError, declare_all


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


def _check_channels(path: str, wanted: set[str]) -> dict:
    """The message class of each topic to replay; a ConfigError naming the first one that is not a
    ROS 2 message this environment can publish (another encoding than CDR, e.g. an MCAP of JSON
    messages, or an unknown type)."""
    classes, encodings = {}, {}
    for part in recording_files(path):
        for topic, enc in channel_encodings(part).items():
            encodings.setdefault(topic, enc)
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
    return classes


def recorded_messages(path: str):
    """(topic, schema, data, log time, publish time) of every message of the recording at
    ``path`` in file order: a file, or each file of a split recording in turn (a file cut short
    read up to its last complete chunk)."""
    parts = recording_files(path)
    for i, part in enumerate(parts):
        try:
            yield from iter_raw(part, recover=True)
        except CutShort:  # a split recording's last file, its writer stopped before a chunk
            if i == 0 or i < len(parts) - 1:
                raise


class Replay(Node):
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
        classes = _check_channels(p["file"], wanted)
        self.messages = []
        topics = {}
        for topic, schema, data, _log, pub in recorded_messages(p["file"]):
            if wanted and topic not in wanted and topic.lstrip("/") not in wanted:
                continue
            topics.setdefault(topic, schema)
            self.messages.append((topic, data, pub))
        if not self.messages:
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
        self.index = 0
        self.t0_wall = None
        self.t0_sim = self.messages[0][2]
        self.done = False
        self.published = 0
        self.refused = 0  # publishes a lagging keep-all reader refused (tried again)
        self.wait_started = self.wait_logged = None
        self.gave_up = False
        self.diagnostics = Diagnostics(self)
        self.last_diagnostics = -1.0e9
        self.get_logger().info(
            f"replaying {len(self.messages)} messages of {', '.join(topics)} at rate {p['rate']:g}"
        )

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
            "messages": len(self.messages),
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
        while self.index < len(msgs):
            topic, data, pub = msgs[self.index]
            if rate > 0 and (pub - self.t0_sim) / 1e9 / rate > now - self.t0_wall:
                break
            try:
                self.pubs[topic].publish(data)
            except RCLError:  # a keep-all writer whose reader lags: try again next turn
                self.refused += 1
                break
            self.published += 1
            if self.clock is not None and topic.endswith("measurement") and self.index % 200 == 0:
                c = Clock()
                c.clock.sec, c.clock.nanosec = divmod(pub, 1_000_000_000)
                self.clock.publish(c)
            self.index += 1
            if rate > 0 and self.index % 256 == 0:
                break  # let the loop breathe
        if self.index >= len(msgs):
            if self.params["loop"]:
                self.index, self.t0_wall = 0, time.monotonic()
            else:
                self.done = True

    def finish(self, wait_for_acks: bool = True) -> None:
        from piezo_scanner.ros.ros_io import flush

        if wait_for_acks:
            flush(*self.pubs.values())


def main(args=None):
    run_node(Replay, args)


if __name__ == "__main__":
    main()
