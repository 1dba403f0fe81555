"""Intra-process delivery of the per-sample topics between nodes composed in one process, as
rclcpp's ``use_intra_process_comms`` does for C++ nodes (rclpy has none of its own).

Every node keeps its publishers and subscriptions in DDS, so the graph looks the same to ``ros2
node info`` and a publisher outside the process (a controller of your own, a rogue node) is heard
as before. What changes is the way a message goes from a publisher to the subscriptions of the
same process: its CDR bytes are appended to their queues (:attr:`IntraPublisher.local`) instead of
going through Fast DDS, which costs the publisher its write to each reader and the reader its
wake-up and take. A message goes one way only, never both: while a subscriber outside the process
is matched (``ros2 topic echo``, a recorder or a live view of its own), every message of that topic
goes through DDS, and the subscriptions of the process take it from there as before. So each local
subscription receives every message exactly once, in the order published, whichever way it came.

The queues are unbounded (a keep-all history): the loop's thread drains them, a listener's
(:class:`~piezo_scanner.ros.spin.BatchedListener`) every ``TAKE_BATCH_S``.
"""

from __future__ import annotations

from collections import deque

# The DDS matches are looked at every this many messages (~0.3 us a look): a subscriber that
# appears outside the process gets the topic within as many messages (1.6 ms at 20 kHz) after its
# match, one that leaves stops the DDS writes as late. Either way each message goes one way.
CHECK_EVERY = 32


class IntraProcess:
    """The local subscriptions of one process's per-sample topics, by fully qualified topic name."""

    def __init__(self):
        self.queues: dict[str, list[deque]] = {}

    def subscribe(self, sub) -> deque:
        """Deliver the topic of ``sub`` (an rclpy subscription of this process) to it directly from
        now on: its queue, also kept as ``sub.intra_queue`` (read by ``ros_io.RawLoop`` and
        ``ros_io.take_all``)."""
        q = getattr(sub, "intra_queue", None)
        if q is None:
            q = deque()
            sub.intra_queue = q
            self.queues.setdefault(sub.topic_name, []).append(q)
        return q

    def publisher(self, pub) -> IntraPublisher:
        """The publisher ``pub`` (of raw CDR bytes) with delivery to the local subscriptions."""
        return IntraPublisher(pub, self.queues.setdefault(pub.topic_name, []))


class IntraPublisher:
    """``publish(data)``: to the local subscriptions' queues while nobody outside the process is
    matched, through DDS otherwise. Counts both ways (``intra``, ``inter``)."""

    def __init__(self, pub, local: list[deque]):
        self.pub = pub
        self.local = local  # shared with IntraProcess: later subscriptions join it
        self._matched = pub.handle.get_subscription_count  # bound once: ~0.3 us a call
        self.intra = 0
        self.inter = 0
        self._left = 0  # publishes until the matches are looked at again
        self._local = False

    def outside(self) -> bool:
        """A DDS subscription other than the local ones is matched. (One that is not matched yet
        has not heard of the publisher either: it misses what it would have missed anyway.)"""
        return self._matched() > len(self.local)

    def publish(self, data: bytes) -> None:
        self._left -= 1
        if self._left <= 0:
            self._left = CHECK_EVERY
            self._local = bool(self.local) and not self.outside()
        if self._local:
            for q in self.local:
                q.append(data)
            self.intra += 1
            return
        self.pub.publish(data)
        self.inter += 1
