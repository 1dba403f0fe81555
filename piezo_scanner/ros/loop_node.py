"""What the plant and the controller nodes share: the status they publish (:func:`fill_status`,
:class:`RateMeter`), the faults the graph shows (:func:`peer_faults`), their senders
(:func:`pin_senders`), the base of both nodes (:class:`LoopNodeMixin`) and the gate that holds
the loop until its subscribers are there (:class:`StartGate`).
"""

from __future__ import annotations

import math
import time
from typing import Callable

from rcl_interfaces.msg import (
    SetParametersResult,
)

from piezo_scanner.loop.drive_limits import timing_refusal
from piezo_scanner.loop.wire import stamp_of
from piezo_scanner.ros.cpu import CpuLatencyRequest, pin_process
from piezo_scanner.ros.intra_process import LEAN_SUB, local_twin, watched_publisher
from piezo_scanner.ros.intra_process import MIRROR_NODE as MIRROR
from piezo_scanner.ros.node_interface import SpunNodeDefaults
from piezo_scanner.ros.node_params import refuse_read_only
from piezo_scanner.ros.parameters import settable
from piezo_scanner.ros.qos import STATUS_QOS, WAIT_LOG_EVERY_S, WAIT_LOG_FIRST_S, RCLError

UNNAMED = "_NODE_NAME_UNKNOWN_"  # rmw_dds_common's node name of a writer whose node is not known


def pin_senders(side, peer_id: int, generator_id: int) -> None:
    """A loop side's senders from its ``senders.*`` parameters: the peer's and the generator's ids,
    each pinned when nonzero (docs/protocol.md: senders)."""
    if peer_id:
        side.sender.pin(int(peer_id))
    if generator_id:
        side.generator.pin(int(generator_id))


class RateMeter:
    """Real-time factor: simulated time advanced over wall time, between calls."""

    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self.t0 = time.monotonic()
        self.s0 = 0
        self.start_wall = self.t0
        self.last = 0.0

    def update(self, sample: int) -> float:
        now = time.monotonic()
        dt = now - self.t0
        if dt > 0:
            self.last = (sample - self.s0) / self.rate_hz / dt
        self.t0, self.s0 = now, sample
        return self.last

    def overall(self, sample: int) -> float:
        dt = time.monotonic() - self.start_wall
        return sample / self.rate_hz / dt if dt > 0 else 0.0


def fill_status(
    msg,
    node: str,
    mode: str,
    sample: int,
    rate_hz: float,
    counters=None,
    faults=(),
    rtf=0.0,
    saturated=0,
    controller_enabled=False,
    switch_sample=0,
):

    msg.stamp.sec, msg.stamp.nanosec = stamp_of(sample, rate_hz)
    msg.node, msg.mode, msg.sample = node, mode, int(sample)
    msg.controller_enabled = bool(controller_enabled)
    msg.controller_switch_sample = int(switch_sample)
    msg.saturated_samples = int(saturated)
    faults = list(faults)
    if counters is not None:
        # rejected_nonfinite counts NaN/Inf and finite values outside the physical limits
        # (limits.Limits)
        out_of_range = getattr(counters, "rejected_range", 0)
        msg.rejected_nonfinite = counters.rejected_nonfinite + out_of_range
        if out_of_range:
            faults.append(f"rejected out of range: {out_of_range}")
        msg.rejected_duplicate = counters.rejected_duplicate
        msg.rejected_index = counters.rejected_index
        msg.timeouts = counters.timeouts
    msg.faults = faults
    msg.real_time_factor = float(rtf) if math.isfinite(rtf) else 0.0
    return msg


PLANT_NODE = "plant_emulator"  # the name whose status says whether the loop is paused


def follow_plant(node, on_mode: Callable[[str], None]):
    """A subscription of ``node`` to ``status`` (handled by the executor's turns, not the loop's
    wait set) that calls ``on_mode(mode)`` with each status of the plant: how the controller and
    the generator know a paused loop from a stalled one, and a reset (docs/protocol.md)."""
    from piezo_scanner_msgs.msg import ScannerStatus

    def on_status(msg) -> None:
        if msg.node == PLANT_NODE:
            on_mode(msg.mode)

    return node.create_subscription(ScannerStatus, "status", on_status, STATUS_QOS, **LEAN_SUB)


def peer_faults(node, endpoints, previous=()) -> list[str]:
    """Faults for per-sample topics with more publishers than the loop has: ``endpoints`` are
    (publisher or subscription, topic, role of its one publisher); a new fault is logged once."""

    out = []
    unnamed_before = getattr(node, "_unnamed_publishers", set())
    node._unnamed_publishers = set()
    for ep, topic, role in endpoints:
        n = node.count_publishers(ep.topic_name)
        if n > 1:  # the composed graph's watch mirror writes these topics too: not a peer
            infos = [
                i for i in node.get_publishers_info_by_topic(ep.topic_name) if i.node_name != MIRROR
            ]
            # a writer is discovered before its node's name (ROS sends that on a topic of its
            # own): a writer still unnamed is counted from the next look on, so that the mirror
            # just started is not taken for a rogue; a DDS writer of no ROS node stays unnamed
            unnamed = {bytes(i.endpoint_gid) for i in infos if i.node_name == UNNAMED}
            node._unnamed_publishers |= unnamed
            n = sum(
                i.node_name != UNNAMED or bytes(i.endpoint_gid) in unnamed_before for i in infos
            )
        if n > 1:
            out.append(
                f"{n} publishers on '{ep.topic_name}' (one {role} expected): a second {role} or a "
                "rogue node in this domain"
            )
    for line in out:
        if line not in previous:
            node.get_logger().error(line)
    return out


def flush(*publishers, timeout_s: float = 5.0) -> None:
    """Wait (up to timeout_s each) until every subscriber has acknowledged what the publishers
    sent."""
    from rclpy.duration import Duration

    for pub in publishers:
        pub.wait_for_all_acked(Duration(seconds=timeout_s))


class LoopNodeMixin(SpunNodeDefaults):
    """What the plant and the controller share: ``pub`` (their per-sample topic), ``pub_status`` and
    ``publish_status(now)``; the CPU wake-up latency request (:mod:`piezo_scanner.ros.cpu`) held
    while their loop runs."""

    cpu_latency = None
    refused_publishes = 0  # per-sample messages Fast DDS refused (a reader not acknowledging)
    _refused_run = 0

    def publish_sample(self, data: bytes) -> bool:
        """Publish a per-sample message; False if Fast DDS refused it. A keep-all writer refuses
        (after blocking 100 ms) when a reader has not acknowledged its backlog, e.g. a recorder
        stopped by SIGSTOP; the message then counts as lost on the way, and the lock-step
        retransmission sends it again (docs/faults.md), so the loop waits for that reader
        instead of dropping what it has not received: until the reader takes its backlog, or its
        participant's lease (2 s) ends and it is dropped."""
        try:
            if self.sample_out is None:
                self.pub.publish(data)
            else:
                self.sample_out.publish(data)
        except RCLError:
            self.refused_publishes += 1
            self._refused_run += 1
            if self._refused_run == 1:
                self.get_logger().error(
                    f"publish on '{self.pub.topic_name}' refused: a subscriber has not "
                    "acknowledged its backlog (stopped, or starved of CPU); the loop waits for it "
                    "(fault)"
                )
            return False
        if self._refused_run:
            self.get_logger().info(
                f"publishing on '{self.pub.topic_name}' again after {self._refused_run} refused"
            )
            self._refused_run = 0
        return True

    def use_intra_process(self, intra) -> None:
        """Composed in one process (``intra``: its intra_process.IntraProcess): the per-sample
        topic published and subscribed with intra-process delivery, the publisher and the
        subscription made again with the QoS of their DDS side (intra_process.WATCHER_QOS,
        LOCAL_DDS_QOS)."""

        self.pub = watched_publisher(self, self.pub)
        self.gate.pub = self.pub
        self.sample_out = intra.publisher(self.pub, self.sender_id)
        self.sub = local_twin(self, self.sub)
        intra.subscribe(self.sub)

    def refused_lines(self) -> list[str]:
        """Status lines of refused publishes (a fault while the latest ones were refused)."""
        if not self.refused_publishes:
            return []
        now = " (now)" if self._refused_run else ""
        return [f"publishes refused: {self.refused_publishes}{now}"]

    def _refuse_set(self, params) -> SetParametersResult | None:
        """The refusal of a parameter change, or None: read-only parameters (``settable`` says which
        are not), and timeout_s / retransmit_s outside their bounds relative to each other
        (docs/parameters.md)."""

        bad = refuse_read_only(params, set(self.params) - settable(self.params))
        if bad:
            return bad
        why = timing_refusal(
            {"timeout_s": self.side.timeout_s, "retransmit_s": self.side.retransmit_s},
            {q.name: q.value for q in params if q.name in ("timeout_s", "retransmit_s")},
        )
        return SetParametersResult(successful=False, reason=why) if why else None

    def _log_events(self) -> None:
        """The lines the node's lock-step side (``self.side``) left for the log: faults as
        errors."""
        for line in self.side.events:
            if "(fault)" in line:
                self.get_logger().error(line)
            else:
                self.get_logger().info(line)
        self.side.events.clear()

    def init_cpu(self, params: dict) -> None:
        """``cpu_core`` (pin the process now), ``cpu_wake_latency_us`` (held while the loop
        runs) and ``spin_wait_us`` (the wait of the node's spin loop, RawLoop.spin_s)."""

        self.spin_wait_s = int(params["spin_wait_us"]) * 1e-6

        self.cpu_latency = CpuLatencyRequest(int(params["cpu_wake_latency_us"]))
        if pin_process(int(params["cpu_core"])):
            self.get_logger().info(f"pinned to CPU core {params['cpu_core']}")

    def hold_cpu_latency(self, running: bool) -> None:
        """Hold the short wake-up latency request while ``running``, and give it up when not."""
        req = self.cpu_latency
        if req is None or not req.enabled:
            return
        if running and not req.active and req.failure is None:
            why = req.acquire()
            if why:
                self.get_logger().warning(
                    f"cpu_wake_latency_us: {why}: the loop runs at the machine's own wake-up "
                    "latency (on a VM, about 100 us a hop between processes); run as root or "
                    "grant write access to the device, or set cpu_wake_latency_us to -1 to "
                    "silence this"
                )
            else:
                self.get_logger().info(
                    f"holding a CPU wake-up latency of {req.latency_us} us while the loop runs "
                    f"({req.device}; cpu_wake_latency_us: -1 turns it off)"
                )
        elif not running and req.active:
            req.release()

    def destroy_node(self):
        self.hold_cpu_latency(False)
        return super().destroy_node()

    def finish(self, wait_for_acks: bool = True) -> None:
        """Last status, and (at the end of a scan) everything sent acknowledged before the node
        goes."""
        self.hold_cpu_latency(False)
        self.publish_status(time.monotonic())
        if wait_for_acks:
            flush(self.pub, self.pub_status)


# a subscription the graph shows that has not matched within this long after the loop could start
# (an incompatible QoS, e.g. a transient-local reader of a volatile writer) is not waited for
DISCOVERY_WAIT_S = 5.0


class StartGate:
    """When a loop node may start the loop (the controller send drive 0, the plant answer it): once
    ``min_subscribers`` subscriptions are matched to its per-sample publisher ``pub``, every
    subscription of that topic the graph shows is matched too (for at most DISCOVERY_WAIT_S), and
    that has held for ``settle_s``, so that a recorder started before the loop, still being
    discovered, hears sample 0. A node that waits says so after WAIT_LOG_FIRST_S and every
    WAIT_LOG_EVERY_S: the topic, how many are matched, how many it waits for, and the parameter.
    Once open, it stays open (``ready`` costs nothing then)."""

    def __init__(self, node, pub, min_subscribers: int, settle_s: float, clock=time.monotonic):
        self.node, self.pub = node, pub
        self.min_subscribers, self.settle_s = int(min_subscribers), float(settle_s)
        self.open = False
        self._clock = clock
        self.t0 = clock()
        self._full_since = None  # min_subscribers matched since
        self._settled_since = None  # and every subscription the graph shows
        self._next_log = self.t0 + WAIT_LOG_FIRST_S

    def ready(self, now: float | None = None) -> bool:
        if self.open:
            return True
        now = self._clock() if now is None else now
        matched = self.pub.get_subscription_count()
        if matched < self.min_subscribers:
            self._full_since = self._settled_since = None
            self._say(
                now,
                f"waiting for {self.min_subscribers} subscriber(s) of '{self.pub.topic_name}' "
                f"({matched} matched; parameter min_subscribers)",
            )
            return False
        if self._full_since is None:
            self._full_since = now
        seen = self.node.count_subscribers(self.pub.topic_name)
        if seen > matched and now - self._full_since < DISCOVERY_WAIT_S:
            self._settled_since = None
            return False
        if seen > matched:
            self.node.get_logger().warning(
                f"{seen - matched} subscriber(s) of '{self.pub.topic_name}' in the graph did not "
                f"match in {DISCOVERY_WAIT_S:g} s (an incompatible QoS?): starting without them"
            )
        if self._settled_since is None:
            self._settled_since = now
        if now - self._settled_since < self.settle_s:
            return False
        self.open = True
        return True

    def _say(self, now: float, line: str) -> None:
        if now >= self._next_log:
            self._next_log = now + WAIT_LOG_EVERY_S
            self.node.get_logger().warning(f"{line} for {now - self.t0:.0f} s")
