"""Intra-process delivery of the per-sample topics between nodes composed in one process, as
rclcpp's ``use_intra_process_comms`` does for C++ nodes (rclpy has none of its own).

Every node keeps its publishers and subscriptions in DDS, so the graph looks the same to ``ros2
node info`` and a publisher outside the process (a rogue node) is still heard. A message goes from
a publisher to the subscriptions of the same process as its CDR bytes, appended to their queues
(:attr:`IntraPublisher.local`), always: the loop's own peers never wait on DDS. While a
subscriber outside the process is matched (``ros2 topic echo``, ``ros2 topic hz``, Foxglove, a
recorder of its own), the message also goes through DDS, to it alone in effect:

* the DDS write is done by the watch mirror, a process of its own (:mod:`watch_mirror`: a write
  to a reader in another process costs more than a whole sample of the loop), from a reliable
  keep-last WATCH_DEPTH writer (:data:`WATCHER_QOS`, 0.1 s of samples at 20 kHz), so a watcher
  that falls behind, or is stopped, loses its own oldest samples, as ROS users expect of keep-last,
  and never blocks the loop (without a mirror, the publisher writes itself, with the same QoS);
* the local subscriptions' DDS side is best-effort keep-last 1 (:data:`LOCAL_DDS_QOS`): the copies
  DDS hands them of their own process's messages cost no acknowledgement and at most one message
  of memory, and they are dropped by sender id (:meth:`IntraProcess.from_outside`) when taken, so
  each local subscription receives every message of its peer exactly once, in the order published.

The queues are unbounded (a keep-all history): the loop's thread drains them, a listener's
(:class:`~piezo_scanner.ros.spin.BatchedListener`) every ``TAKE_BATCH_S``.
"""

from __future__ import annotations

import struct
from collections import deque

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

RCLError = _rclpy.RCLError  # a write Fast DDS refused
MIRROR_NODE = "watch_mirror"  # the node of the watch mirror's process (watch_mirror.py)
# publishers and subscriptions without QoS event callbacks (a default one adds ~12 waitables to
# every wait); qos takes them from here, so that this module imports nothing of the package
LEAN_PUB = dict(event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
LEAN_SUB = dict(event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))

# The DDS matches are looked at every this many messages (~0.3 us a look): a subscriber that
# appears outside the process gets the topic within as many messages (1.6 ms at 20 kHz) after its
# match, one that leaves stops the DDS writes as late.
CHECK_EVERY = 32
WATCH_DEPTH = 2000  # samples an outside reader may lag behind before it loses the oldest (0.1 s)
WATCHER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=WATCH_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
LOCAL_DDS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
SENDER = struct.Struct("<Q")  # sender_id: the last 8 bytes of DriveCommand and Measurement


class IntraProcess:
    """The local subscriptions of one process's per-sample topics, by fully qualified topic name,
    and the sender ids of its per-sample publishers."""

    def __init__(self, mirror=None):
        self.queues: dict[str, list[deque]] = {}
        self.senders: set[bytes] = set()
        # watch_mirror.Mirror: the DDS writes to outside subscribers, done by a process of their
        # own; None: by the publisher itself
        self.mirror = mirror

    def subscribe(self, sub) -> deque:
        """Deliver the topic of ``sub`` (an rclpy subscription of this process) to it directly from
        now on: its queue, also kept as ``sub.intra_queue`` (read by ``spin.RawLoop`` and
        ``spin.take_all``, which pass what DDS hands it through :meth:`from_outside`)."""
        q = getattr(sub, "intra_queue", None)
        if q is None:
            q = deque()
            sub.intra_queue = q
            sub.intra_process = self
            self.queues.setdefault(sub.topic_name, []).append(q)
        return q

    def unsubscribe(self, sub) -> None:
        """Deliver nothing more to ``sub`` (a subscription of a node that leaves the process's
        graph: a recorder whose disk is full)."""
        q = getattr(sub, "intra_queue", None)
        queues = self.queues.get(sub.topic_name, [])
        if q is not None and any(x is q for x in queues):
            queues[:] = [x for x in queues if x is not q]  # the publishers hold this same list
            q.clear()

    def publisher(self, pub, sender_id: int) -> IntraPublisher:
        """The publisher ``pub`` (of raw CDR bytes; its messages carry ``sender_id``) with delivery
        to the local subscriptions."""
        self.senders.add(SENDER.pack(sender_id))
        out = IntraPublisher(pub, self.queues.setdefault(pub.topic_name, []))
        if self.mirror is not None:
            out.mirror = (self.mirror, self.mirror.add_topic(pub.topic_name))
        return out

    def from_outside(self, handler):
        """``handler`` for what DDS hands a local subscription: the copies of this process's own
        messages (its queues have them already) are dropped, anything else is handled."""
        own = self.senders

        def outside_only(data: bytes) -> None:
            if data[-8:] not in own:
                handler(data)

        return outside_only


def local_twin(node, sub):
    """A local subscription's DDS side as LOCAL_DDS_QOS: the subscription ``sub`` of ``node``
    made again with that QoS (same type, topic and callback, raw), the old one destroyed."""
    twin = node.create_subscription(
        sub.msg_type, sub.topic_name, sub.callback, LOCAL_DDS_QOS, raw=True, **LEAN_SUB
    )
    node.destroy_subscription(sub)
    return twin


def watched_publisher(node, pub):
    """A per-sample publisher as WATCHER_QOS: ``pub`` of ``node`` made again with that QoS, the old
    one destroyed."""
    twin = node.create_publisher(pub.msg_type, pub.topic_name, WATCHER_QOS, **LEAN_PUB)
    node.destroy_publisher(pub)
    return twin


class IntraPublisher:
    """``publish(data)``: to the local subscriptions' queues, and through DDS too while a
    subscriber outside the process is matched (or no local one exists). Counts the messages
    (``intra``: delivered locally; ``inter``: written to DDS; ``refused``: DDS writes refused, which
    cost the local delivery nothing)."""

    def __init__(self, pub, local: list[deque]):
        self.pub = pub
        self.local = local  # shared with IntraProcess: later subscriptions join it
        self._matched = pub.handle.get_subscription_count  # bound once: ~0.3 us a call
        self.intra = 0
        self.inter = 0
        self.refused = 0
        self._left = 0  # publishes until the matches are looked at again
        self._dds = True
        self.mirror = None  # (watch_mirror.Mirror, topic index): outside writes by the mirror

    def outside(self) -> bool:
        """A DDS subscription other than the local ones is matched. (One that is not matched yet
        has not heard of the publisher either: it misses what it would have missed anyway.)"""
        return self._matched() > len(self.local)

    def publish(self, data: bytes) -> None:
        self._left -= 1
        if self._left <= 0:
            self._left = CHECK_EVERY
            self._dds = not self.local or self.outside()
        if self.local:
            for q in self.local:
                q.append(data)
            self.intra += 1
        if self._dds:
            if self.mirror is not None and self.local:
                self.mirror[0].append(self.mirror[1], data)
                self.inter += 1
                return
            try:
                self.pub.publish(data)
                self.inter += 1
            except RCLError:
                if not self.local:
                    raise
                self.refused += 1
