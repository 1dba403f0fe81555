"""The watch mirror: the DDS writes of a composed graph's per-sample topics to subscribers outside
its process, done by a process of their own.

A reliable DDS write to a reader in another process costs the writing thread 15-30 us on the
project's 2-core VM, more than a whole sample of the composed loop (docs/benchmarks.md): a
`ros2 topic echo` of `measurement` cut the main job's RTF to a third. So while a subscriber outside
the process is matched (``intra_process.IntraPublisher``), the loop's thread only appends each
message's CDR bytes to a batch (:class:`Mirror`), and every MIRROR_BATCH messages writes the batch
to a pipe, without blocking: a batch the pipe has no room for is dropped and counted, never waited
for. The mirror process (``python -m piezo_scanner.ros.watch_mirror``, node ``watch_mirror`` in the
graph's namespace, niced so that the loop keeps its core) drains the pipe at once into the newest
WATCH_DEPTH messages of each topic and publishes them, oldest first, through its own reliable
keep-last writer (intra_process.WATCHER_QOS). A watcher that falls behind, or a mirror that cannot
write as fast as the loop runs, loses the oldest samples, as ROS users expect of keep-last; the
newest always reach it, and the loop never waits for it.

The mirror writes at most ``watch_rate_hz`` messages a second of each topic (:func:`evenly`: every
k-th of the messages that came, the newest included, k as small as that rate allows; 0: every
message it can). A watcher takes as many messages as it is sent, and one that formats each as text
(``ros2 topic echo``) costs a core at a few thousand a second: on a 2-core machine that core is the
loop's (docs/benchmarks.md, *A watcher on the composed main job*).

Frames on the pipe: ``<BI`` (the topic's index in the mirror's argument list, the byte count), then
that many bytes: messages of the topic's fixed size (DriveCommand 44, Measurement 60).
"""

from __future__ import annotations

import collections
import fcntl
import os
import struct
import subprocess
import sys
import threading
import time

from piezo_scanner.ros.intra_process import LEAN_PUB, WATCH_DEPTH, WATCHER_QOS
from piezo_scanner.ros.intra_process import MIRROR_NODE as NODE_NAME
from piezo_scanner.ros.lifecycle import child_env, destroy_within, die_with_parent, init_context
from piezo_scanner.ros.parameters import MIRROR_DEFAULTS

MIRROR_BATCH = 64  # messages a frame (3.2 ms of one topic at 20 kHz)
PIPE_BYTES = 1 << 20  # the pipe's room (F_SETPIPE_SZ): ~17,000 measurements of lag
FRAME = struct.Struct("<BI")
F_SETPIPE_SZ = 1031  # <linux/fcntl.h>
TYPES = {"drive": "DriveCommand", "measurement": "Measurement"}
BURST_S = 0.02  # the writes a topic may save up while nothing came, s of watch_rate_hz


def evenly(items: list, m: int) -> list:
    """``m`` of ``items`` (oldest first) spread evenly over them, the newest included, oldest
    first; all of them if there are no more than ``m``."""
    n = len(items)
    if m >= n:
        return list(items)
    if m <= 0:
        return []
    step = n / m
    return [items[n - 1 - int((m - 1 - j) * step)] for j in range(m)]


class Mirror:
    """The loop process's side: batches of each topic's messages to the mirror process (started by
    :meth:`start`, or by the first batch). ``topics``: the fully qualified per-sample topic names
    it may carry; ``ros_args``: the mirror node's ROS arguments (the graph's namespace)."""

    def __init__(
        self,
        topics: list[str],
        ros_args=(),
        watch_rate_hz: float = MIRROR_DEFAULTS["watch_rate_hz"],
    ):
        self.topics = list(topics)
        self.ros_args = list(ros_args)
        self.watch_rate_hz = float(watch_rate_hz)  # the mirror's writes a second of each topic
        self.bufs = [bytearray() for _ in self.topics]
        self.counts = [0] * len(self.topics)
        self.sent = 0  # messages written to the pipe
        self.dropped = 0  # messages of batches the pipe had no room for
        self.proc = None
        self.fd = None
        self.failed = None  # why the mirror is not there (it could not start, or died)
        self.local: dict[str, int] = {}  # topic -> the loop process's own subscriptions of it

    def add_topic(self, topic: str) -> int:
        """``topic``'s index among those the mirror carries (added if new; before :meth:`start`)."""
        if topic not in self.topics:
            self.topics.append(topic)
            self.bufs.append(bytearray())
            self.counts.append(0)
        return self.topics.index(topic)

    def append(self, i: int, data: bytes) -> None:
        buf = self.bufs[i]
        buf += data
        self.counts[i] += 1
        if self.counts[i] >= MIRROR_BATCH:
            self._write(i)

    def flush(self) -> None:
        for i in range(len(self.bufs)):
            if self.counts[i]:
                self._write(i)

    def _write(self, i: int) -> None:
        n, buf = self.counts[i], self.bufs[i]
        self.counts[i] = 0
        if self.fd is None and self.failed is None:
            self.start()
        if self.fd is None:
            self.dropped += n
            buf.clear()
            return
        try:
            os.write(self.fd, FRAME.pack(i, len(buf)) + buf)
            self.sent += n
        except BlockingIOError:
            self.dropped += n  # the mirror is behind: this batch is the watcher's loss
        except OSError as exc:  # the mirror died
            self.failed = f"the watch mirror stopped ({exc.strerror or exc})"
            self.dropped += n
            self._close()
        buf.clear()

    def start(self, local: dict | None = None) -> None:
        """The mirror process, now (the composed run starts it with the graph, so that its writers
        are discovered by then; else the first batch starts it). ``local``: topic -> the number of
        the loop process's own subscriptions of it."""

        if self.proc is not None or self.failed is not None:
            return
        self.local = dict(local or {})

        try:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "piezo_scanner.ros.watch_mirror",
                    ",".join(f"{t}={self.local.get(t, 0)}" for t in self.topics),
                    repr(self.watch_rate_hz),
                    "--ros-args",
                    *self.ros_args,
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,
                start_new_session=True,
                preexec_fn=lambda: os.nice(10),
                env=child_env(),  # it ends with this process, even one killed (die_with_parent)
            )
        except OSError as exc:
            self.failed = f"the watch mirror could not start ({exc})"
            return
        self.fd = self.proc.stdin.fileno()
        try:
            fcntl.fcntl(self.fd, F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass  # the default room (64 KiB): more batches dropped while the mirror starts
        os.set_blocking(self.fd, False)

    def _close(self) -> None:
        if self.proc is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        self.fd = None

    def close(self, timeout_s: float = 5.0) -> None:
        """The last batches, then the mirror's end (its pipe closed; it exits once it has
        published what it read)."""
        if self.proc is None:
            return
        if self.fd is not None:
            self.flush()  # without blocking: what the pipe has no room for is dropped
        if not self.sent:  # nobody watched: no need to wait for its start-up to end
            self.proc.terminate()
        self._close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def main(argv=None) -> int:
    """The mirror process: publish the messages of the frames read from stdin, at most
    ``argv[2]`` (watch_rate_hz) a second of each topic."""
    argv = sys.argv if argv is None else argv

    die_with_parent()
    # "TOPIC=N,...": each topic with the number of the loop process's own subscriptions of it
    # (matched to this process's writer too, through their DDS side: not watchers)
    pairs = [t.rsplit("=", 1) for t in argv[1].split(",")]
    topics, local = [t for t, _ in pairs], [int(n) for _, n in pairs]
    rate = float(argv[2])  # checked by the run (parameters.watch_rate)
    burst = max(1.0, rate * BURST_S)
    import piezo_scanner_msgs.msg as msgs
    import rclpy

    ctx = init_context(argv)
    node = rclpy.create_node(NODE_NAME, context=ctx, start_parameter_services=False)
    pubs = [
        node.create_publisher(
            getattr(msgs, TYPES[t.rsplit("/", 1)[-1]]), t, WATCHER_QOS, **LEAN_PUB
        )
        for t in topics
    ]
    sizes = [44 if t.rsplit("/", 1)[-1] == "drive" else 60 for t in topics]

    # keep-last WATCH_DEPTH of each topic: a reader thread drains the pipe at once (the loop's
    # batches never wait), this thread publishes the oldest kept; what falls out is the watchers'
    # loss, the newest always reaches them

    kept = [collections.deque(maxlen=WATCH_DEPTH) for _ in topics]
    more = threading.Event()
    ended = threading.Event()

    def read_pipe():
        stdin = sys.stdin.buffer
        try:
            while True:
                head = stdin.read(FRAME.size)
                if len(head) < FRAME.size:
                    break
                i, n = FRAME.unpack(head)
                body, size = stdin.read(n), sizes[i]
                kept[i].extend(body[o : o + size] for o in range(0, len(body) - size + 1, size))
                more.set()
        finally:
            ended.set()
            more.set()

    threading.Thread(target=read_pipe, daemon=True).start()
    try:
        # the first frame means a watcher is matched to the loop's writer; it may not have matched
        # this process's yet: publish once it has (what comes meanwhile is kept, newest last)
        more.wait()
        t0 = time.monotonic()
        while (
            any(kept)  # nothing came (no watcher during the run, the pipe closed): end at once
            and time.monotonic() - t0 < 5
            and not any(p.get_subscription_count() > n for p, n in zip(pubs, local))
        ):
            time.sleep(0.01)
        tokens = [burst] * len(topics)
        last = time.monotonic()
        while True:
            sent = 0
            now = time.monotonic()
            for i, (pub, q) in enumerate(zip(pubs, kept)):
                if rate:
                    tokens[i] = min(burst, tokens[i] + rate * (now - last))
                n = len(q)
                if not n:
                    continue
                m = n
                if rate:  # what the rate allows now; at the end, the newest always goes out
                    m = min(n, int(tokens[i]) or int(ended.is_set()))
                    if not m:
                        continue  # kept: the newest of them go out with the next writes
                    tokens[i] -= m
                items = evenly([q.popleft() for _ in range(n)], m)
                for data in items:
                    try:
                        pub.publish(data)
                    except Exception:  # noqa: BLE001 - a write Fast DDS refused: a watcher's loss
                        pass
                    sent += 1
            last = now
            if not sent:
                if ended.is_set() and not any(kept):
                    break
                more.clear()
                # messages kept for want of writes: look again once the rate allows one
                more.wait(min(0.1, 1.0 / rate) if rate and any(kept) else 0.1)
        from rclpy.duration import Duration

        for p in pubs:  # the pipe closed: what was written reaches the watchers before the end
            p.wait_for_all_acked(Duration(seconds=1.0))
    except KeyboardInterrupt:
        pass
    finally:
        if not destroy_within([node], ctx):  # a Fast DDS teardown that blocks for ever
            os._exit(0)
    return 0


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C: the run closes the pipe
    os._exit(main())
