"""The spin loop of the nodes: the raw wait-set loop over the subscriptions and the intra-process
queues (:class:`RawLoop`), and the spin of several nodes in one process (:func:`spin_nodes`).
"""

from __future__ import annotations

import os
import time
from typing import Callable

from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from piezo_scanner.ros.node_interface import SpunNode, SpunNodeDefaults
from piezo_scanner.ros.qos import SAMPLE_TOPICS

# Wall time between executor turns (parameter services, other callbacks). One turn of rclpy's
# executor over the graph's four nodes costs ~0.2-0.4 ms (it builds a wait set of their two dozen
# services): four turns every 20 ms took 8 % of the composed loop. One turn every 50 ms while the
# loop runs (four when it idles) costs under 1 %, and a `ros2 param set` is answered within
# about 50 ms.
SERVICE_PERIOD_S = 0.05

# A listener of the per-sample topics in a process of its own (the collector of `run --processes`,
# the recorder) takes its messages in batches: it sleeps this long after each turn that took some,
# so it wakes ~100 times a second instead of twice a sample. Each wake-up takes a core from the loop
# for as long as a hop; the queues (keep-all, the recorder's queue_depth) hold the batch many times
# over. Measured with `run --processes` (1 s simulated, medians of 3): 5,400 samples/s taking each
# message as it came, 8,200 with 2 ms, 9,600 with 10 ms. A listener composed with the loop (the
# recorder of `run --out`) is not waited on at all: its ``batched_subs()`` are drained every
# TAKE_BATCH_S.
TAKE_BATCH_S = 0.01
POLL_PERIOD_S = 0.001  # wall time between checks of the context and the nodes' poll (timeouts)
# A turn of the spin loop that comes this long after the one before: the process itself did not run
# (SIGSTOP, a Ctrl-Z, CPU starvation). The messages that came meanwhile are still on their way from
# Fast DDS's receiving threads, which were stopped too, and after a stop longer than the peers'
# lease (2 s) they find each other again first (about 0.2 s) and a retransmission (every 0.25 s)
# brings the message that waited. For RESUME_GRACE_S the nodes' poll (their timers) is not called,
# so that a drive waiting for the plant is taken before its timer looks (a plant stopped for 3 s:
# one sample driven zero in 3 of 3 runs without the grace), and the loop nodes' timeouts count from
# the resume (``own_stall_ended``): the stall was the process's own, not its peer's, so a peer
# found again later than the grace still has timeout_s to answer.
OWN_STALL_S = 0.25
RESUME_GRACE_S = 0.5


class BatchedListener(SpunNodeDefaults):
    """A node that only listens to the per-sample topics (the recorder, the live view; its
    subscriptions with their handlers in ``subs``). In a process of its own it is woken by them
    (``fast_subs``, and it sleeps TAKE_BATCH_S after each turn that took some); composed with the
    loop in one thread (``take_in_batches``) it is not waited on at all: the loop drains its
    subscriptions every TAKE_BATCH_S (``batched_subs``), so that a sample costs the loop no wait-set
    entries of the listener's."""

    take_in_batches = False
    TAKE_BATCH_S = TAKE_BATCH_S
    intra = None  # composed: the process's intra_process.IntraProcess

    def use_intra_process(self, intra) -> None:
        """Composed with the loop: the per-sample topics delivered intra-process (now and for
        subscriptions made later, :meth:`intra_subscribe`)."""
        self.intra = intra
        self.subs = [(self.intra_subscribe(sub), h) for sub, h in self.subs]

    def intra_subscribe(self, sub):
        """The subscription to keep for ``sub``: with intra-process delivery of a per-sample
        topic, its twin of LOCAL_DDS_QOS (intra_process.local_twin) with the queue; else ``sub``."""
        if self.intra is not None and sub.topic_name.rsplit("/", 1)[-1] in SAMPLE_TOPICS:
            from piezo_scanner.ros.intra_process import local_twin

            sub = local_twin(self, sub)
            self.intra.subscribe(sub)
        return sub

    def fast_subs(self):
        return [] if self.take_in_batches else list(self.subs)

    def batched_subs(self):
        return list(self.subs) if self.take_in_batches else []


def spin_nodes(
    nodes: list[SpunNode],
    context,
    should_stop: Callable[[], bool] = lambda: False,
    on_tick: Callable[[float], None] | None = None,
    wait_s: float = 0.02,
    batch_s: float = 0.0,
) -> None:
    """Spin ``nodes`` until ``should_stop()``; with ``batch_s``, sleep that long after each turn
    that took messages (a listener in a process of its own, so that it wakes per batch, not per
    message). A node's ``batched_subs()`` are not waited on: they are drained every TAKE_BATCH_S,
    and whenever the loop has nothing else to do. Each node has the interface :class:`SpunNode`
    (a node class takes what it does not define from :class:`SpunNodeDefaults`)."""
    executor = SingleThreadedExecutor(context=context)
    for n in nodes:
        executor.add_node(n)

    def fast_subs():
        return [pair for n in nodes for pair in n.fast_subs()]

    def batched_subs():
        return [pair for n in nodes for pair in n.batched_subs()]

    spin_s = max((n.spin_wait_s for n in nodes), default=0.0)
    loop = RawLoop(context, fast_subs(), chain=len(nodes) > 1, spin_s=spin_s)
    batched = batched_subs()
    last_service = last_drain = last_poll = 0.0
    clock = time.monotonic
    last_turn, resumed = clock(), -1.0
    try:
        while not should_stop():
            got = loop.spin_once(wait_s) if loop.subs else (time.sleep(0.0005) or 0)
            if got and batch_s:
                time.sleep(batch_s)
            now = clock()
            if now - last_turn > OWN_STALL_S + wait_s + batch_s:
                resumed = now  # this process did not run: take what came before any timer looks
                for n in nodes:  # and its timeouts count from now: the stall was its own
                    if n.side is not None:
                        n.side.own_stall_ended(now)
            last_turn = now
            if batched and (got == 0 or now - last_drain > TAKE_BATCH_S):
                for sub, handler in batched:
                    take_all(sub, handler)
                last_drain = now
            if got == 0 or now - last_poll > POLL_PERIOD_S:
                last_poll = now
                if not context.ok():
                    break
                if now - resumed >= RESUME_GRACE_S:  # (the nodes' timers: see OWN_STALL_S)
                    for n in nodes:
                        n.poll(now)
                subs = fast_subs()
                if len(subs) != len(loop.subs):  # a node subscribed to more
                    loop.subs = subs
                batched = batched_subs()  # (a recorder that discovered topics)
                if now - last_service > SERVICE_PERIOD_S:
                    for _ in range(1 if got else 4):  # idle: room for a burst of requests
                        executor.spin_once(timeout_sec=0)
                    last_service = now
                if on_tick is not None:
                    on_tick(now)
    finally:
        for n in nodes:
            executor.remove_node(n)
        executor.shutdown(timeout_sec=0)


# --- start-up: signals and a time limit before the node exists
# ------------------------------------------------


# --- a node started by `run --processes` ends with it
# ---------------------------------------------------------


TAKE_CAP = 512  # messages taken from one subscription in one turn of RawLoop


# messages handled from the intra-process queues between two looks at the wait set
LOCAL_RUN = 128


class RawLoop:
    """Wait on a few subscriptions and hand their serialized messages to handlers; nothing else.

    The handles, their pointers and the bound take functions are looked up once (rclpy's
    ``Subscription.handle`` and ``.pointer`` cost ~0.2 and ~0.7 us a call, several times a sample);
    ``subs`` may be replaced or appended to: a change of its length or identity rebuilds them.
    """

    def __init__(
        self,
        context,
        subscriptions: list[tuple[object, Callable[[bytes], None]]],
        chain: bool = False,
        spin_s: float = 0.0,
    ):
        self.context = context
        self.subs = subscriptions
        # spin_s: before each wait, try the subscriptions' takes for up to this long (yielding the
        # CPU between tries) and return as soon as one gives a message. A process of its own
        # blocked in the wait set is woken through the kernel and, on a VM whose idle vCPUs halt,
        # the hypervisor: ~100 us a hop between processes. A wait that spins keeps its vCPU
        # awake while the peer answers, for as long as the loop runs; once the graph is idle for
        # spin_s, it blocks as before (docs/benchmarks.md: spin_wait_us).
        self.spin_s = spin_s
        # chain: after a turn that took messages, try every subscription again before the next
        # wait, for as long as that finds more. Nodes composed in one process publish to each
        # other's queues synchronously (Fast DDS's intra-process delivery), so the answer to a
        # message is there at once: a take that misses costs ~1 us, a turn of the wait set several.
        self.chain = chain
        self.wait_set = None
        self._n = -1
        self._key = None
        self._entries: list = []

    def _rebuild(self) -> None:
        self._n = len(self.subs)
        self._key = id(self.subs)
        self.wait_set = (
            _rclpy.WaitSet(self._n, 0, 0, 0, 0, 0, self.context.handle) if self._n else None
        )
        self._entries = [
            (
                sub.handle,
                sub.handle.pointer,
                sub.handle.take_message,
                sub.msg_type,
                dds_side(sub, h),
            )
            for sub, h in self.subs
        ]
        # the queues of intra-process delivery (intra_process.IntraProcess), drained before a wait
        self._queues = [
            (sub.intra_queue, handler)
            for sub, handler in self.subs
            if getattr(sub, "intra_queue", None) is not None
        ]
        self._local_run = 0

    def _drain_queues(self) -> int:
        """Hand what the intra-process queues hold to their handlers, for as long as that adds
        more (an answer lands in the peer's queue at once), up to TAKE_CAP; how many."""
        n = 0
        while n < TAKE_CAP:
            m = 0
            for q, handler in self._queues:
                while q:
                    handler(q.popleft())
                    m += 1
            if not m:
                break
            n += m
        return n

    def spin_once(self, timeout_s: float) -> int:
        """Wait up to timeout_s for messages; handle all that are there. Returns how many were
        handled."""
        if len(self.subs) != self._n or id(self.subs) != self._key:
            self._rebuild()
        if self._queues:
            n = self._drain_queues()
            if n:
                self._local_run += n
                if self._local_run < LOCAL_RUN:
                    return n
                timeout_s = 0.0  # now and then a look at DDS (reference blocks, /clock, others)
            self._local_run = 0
        ws = self.wait_set
        if ws is None:
            time.sleep(timeout_s)
            return 0
        if self.spin_s and timeout_s > 0:
            n = self._spin(min(self.spin_s, timeout_s))
            if n:
                return n
        ws.clear_entities()
        for e in self._entries:
            ws.add_subscription(e[0])
        ws.wait(int(timeout_s * 1e9))
        ready = ws.get_ready_entities("subscription")
        if not ready:
            return 0
        n = sum(
            _take(take, msg_type, handler, TAKE_CAP)
            for _, ptr, take, msg_type, handler in self._entries
            if ptr in ready
        )
        more = n if self.chain else 0
        while more:
            more = sum(_take(e[2], e[3], e[4], TAKE_CAP) for e in self._entries)
            if self._queues:
                more += self._drain_queues()
            n += more
            if n > 256:  # back to the caller now and then (stop flag, poll, services)
                break
        return n

    def _spin(self, spin_s: float) -> int:
        """Take from every subscription until one gives messages (how many) or ``spin_s`` has
        passed (0), the CPU yielded between tries."""
        entries = self._entries
        clock, yield_cpu = time.perf_counter, os.sched_yield
        end = clock() + spin_s
        while True:
            n = 0
            for e in entries:
                n += _take(e[2], e[3], e[4], TAKE_CAP)
            if n or clock() > end:
                return n
            yield_cpu()


def _take(take, msg_type, handler: Callable[[bytes], None], limit: int | None) -> int:
    """Take raw messages with the bound ``take`` (a subscription handle's take_message) and hand
    them to ``handler`` until none is left, or ``limit`` of them (RawLoop's TAKE_CAP: a queue that
    fills as fast as it is taken, a listener's of a busy graph, must not starve the other
    subscriptions, its status among them; what is left keeps the subscription ready for the next
    wait). How many there were."""
    n = 0
    while limit is None or n < limit:
        got = take(msg_type, True)
        if got is None:
            break
        handler(got[0])
        n += 1
    return n


def dds_side(sub, handler: Callable[[bytes], None]) -> Callable[[bytes], None]:
    """The handler of what DDS hands ``sub``: ``handler`` itself, or for a subscription with
    intra-process delivery, ``handler`` for messages from outside the process only."""
    intra = getattr(sub, "intra_process", None)
    return handler if intra is None else intra.from_outside(handler)


def take_all(sub, handler: Callable[[bytes], None]) -> int:
    """Hand every message queued on the raw subscription ``sub`` (its intra-process queue first,
    if it has one) to ``handler``; how many there were."""
    n = 0
    q = getattr(sub, "intra_queue", None)
    if q:
        n = len(q)
        many = getattr(handler, "many", None)
        if many is not None:  # the handler takes the batch at once
            batch = list(q)
            q.clear()
            many(batch)
        else:
            for _ in range(n):
                handler(q.popleft())
    return n + _take(sub.handle.take_message, sub.msg_type, dds_side(sub, handler), None)
