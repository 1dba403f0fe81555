"""The thin ROS 2 layer shared by the nodes: QoS, parameters with descriptors, the raw wait-set
loop, status.

The wait-set loop uses rclpy's internal ``_rclpy.WaitSet`` and ``take_message(..., raw=True)``:
the executors cost several times more per message. It is internal API, so it is kept to
:class:`RawLoop` and tested.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR

# Fast DDS reads its default profile when the first participant is made: set it before rclpy.init
# (children inherit it). A user's own profile file wins.
FASTDDS_PROFILE = os.path.join(PACKAGE_CONFIG_DIR, "fastdds_profile.xml")
if os.path.exists(FASTDDS_PROFILE):
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", FASTDDS_PROFILE)

import rclpy  # noqa: E402
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, SPECS, read_only

RCLError = _rclpy.RCLError  # what rcl raises, e.g. for a publish Fast DDS refused

# Per-sample topics: reliable keep-all. A writer keeps every sample until each reader has
# acknowledged it (rmw_fastrtps sets no sample limit for keep-all), so a reader starved of CPU for a
# while (a recorder, a collector) loses nothing and no publisher waits: the backlog is held in
# memory (about 0.3 kB a message) until the reader catches up, or until its participant's lease
# (2 s, config/fastdds_profile.xml) ends after it died. Keep-last 20,000 overwrote the oldest
# unacknowledged samples of a flood: a recorder lost 1,655 and 1,894 of 100,000 in two of five
# runs, none with keep-all (docs/benchmarks.md).
SAMPLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# the per-sample topics (their last name component): one message a sample of the loop
SAMPLE_TOPICS = ("drive", "measurement")

# reference blocks: late joiners get what is buffered
REFERENCE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=64,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# zero_drive: one DriveCommand (values 0, the plant's sender_id) for each sample the plant drove
# zero without a drive (a controller fault); rare, kept for late joiners
ZERO_DRIVE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10_000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
STATUS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# the plant's /clock, and the raster generator's subscription to it: transient-local, so a generator
# that starts while a loop runs gets the newest /clock at once and knows where the loop stands
# (volatile subscribers, such as the recorder's or a use_sim_time node's, still match)
CLOCK_STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# the nodes' lean publishers and subscriptions, defined once (intra_process imports nothing of ours)
from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB  # noqa: E402, F401


def descriptor(name: str, value) -> ParameterDescriptor:
    desc, lo, hi, _ = SPECS.get(name, ("", None, None, True))
    d = ParameterDescriptor(
        description=desc or f"see config/voltage.yaml: {name}", read_only=read_only(name)
    )
    if lo is not None and isinstance(value, float) and not isinstance(value, bool):
        d.floating_point_range = [
            FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
        ]
    elif lo is not None and isinstance(value, int) and not isinstance(value, bool):
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def pin_senders(side, peer_id: int, generator_id: int) -> None:
    """A loop side's senders from its ``senders.*`` parameters: the peer's and the generator's ids,
    each pinned when nonzero (docs/protocol.md: senders)."""
    if peer_id:
        side.sender.pin(int(peer_id))
    if generator_id:
        side.generator.pin(int(generator_id))


def declare_all(node: Node, defaults: dict) -> dict:
    """Declare every parameter (params-file values override the defaults); their values as a dict.

    A value of the wrong type or out of its range becomes a ConfigError naming it.
    """
    out = {}
    overrides = getattr(node, "_parameter_overrides", {})
    for name, value in defaults.items():
        ov = overrides.get(name)
        if (
            ov is not None
            and isinstance(value, float)
            and isinstance(ov.value, int)
            and not isinstance(ov.value, bool)
        ):
            overrides[name] = Parameter(name, value=float(ov.value))  # '30' where 30.0 is meant
        try:
            p = node.declare_parameter(name, value, descriptor(name, value))
        except (InvalidParameterValueException, ParameterException, TypeError) as exc:
            lo_hi = SPECS.get(name, ("", None, None, False))
            accepted = (
                (
                    f"[{lo_hi[1]:g}, {lo_hi[2]:g}]"
                    if isinstance(lo_hi[1], float)
                    else f"[{lo_hi[1]}, {lo_hi[2]}]"
                )
                if lo_hi[1] is not None
                else f"a {type(value).__name__}"
            )
            got = overrides.get(name)
            problem = f"{got.value!r} refused" if got is not None else "refused"
            if not isinstance(exc, InvalidParameterValueException):
                problem += f" ({type(exc).__name__})"
            raise ConfigError(name, problem, accepted) from None
        out[name] = p.value
        if isinstance(value, float) and isinstance(out[name], int):
            out[name] = float(out[name])
    doubles = {n for n, v in defaults.items() if isinstance(v, float)}

    def ints_to_doubles(params):
        """`ros2 param set /node scan.amplitude 40`: 40 where 40.0 is meant, so that the node's
        own check (naming the parameter and its range) answers instead of rclpy's type error."""
        return [
            Parameter(q.name, value=float(q.value))
            if q.name in doubles and q.type_ == Parameter.Type.INTEGER
            else q
            for q in params
        ]

    node.add_pre_set_parameters_callback(ints_to_doubles)
    from piezo_scanner.ros.parameters import package_defaults

    # a params file with '/**' gives every node every key: warn only of names no node of the package
    # has
    known = set(package_defaults()) | set(defaults) | set(OTHER_NODE_PARAMS)
    # law.*: the law's own, declared and checked by the nodes that take the law (declare_law)
    unknown = sorted(k for k in overrides if k not in known and not k.startswith("law."))
    if unknown:
        node.get_logger().warning(
            f"ignoring parameters this node does not have: {', '.join(unknown)} "
            "(a typo? `ros2 param list` shows the known ones)"
        )
    return out


def declare_law(node: Node, params: dict, cfg):
    """Declare the parameters of the law that ``params`` names (``law``, else ``controller.type``),
    read-only, with the descriptions and ranges of its ``PARAMETERS``, and add their values to
    ``params``. A law.* parameter given to the node that the law does not have, a value out of range
    or a class that is not a law: a ConfigError naming it, in one line.

    Returns (the law's name, the function that makes one axis's law for ``cfg``; None for 'off')."""
    from piezo_scanner.core.controller import law_class, law_factory
    from piezo_scanner.core.law import accepted_text, ros_name

    kind = params.get("law") or params["controller.type"]
    if kind == "off":
        return kind, None
    name = "law" if params.get("law") else "controller.type"
    cls = law_class(kind, name)
    overrides = getattr(node, "_parameter_overrides", {})
    given = {k: ov.value for k, ov in overrides.items() if k.startswith("law.")}
    for key, p in getattr(cls, "PARAMETERS", {}).items():
        full = ros_name(key, p)
        if full not in params:  # (controller.shift_rad_s is declared already)
            params[full] = _declare_one(node, full, p, accepted_text(p))
        given[full] = params[full]
    return kind, law_factory(cfg, kind, given=given, name=name)


def _declare_one(node: Node, full: str, p, accepted: str):
    """Declare the law parameter ``full`` of the :class:`~piezo_scanner.core.law.Parameter` ``p``;
    its value (a ConfigError when ROS 2 refuses the one given)."""
    d = ParameterDescriptor(description=p.description, read_only=True)
    number = isinstance(p.default, (int, float)) and not isinstance(p.default, bool)
    if number and (p.low is not None or p.high is not None):
        lo = -1e300 if p.low is None else p.low
        hi = 1e300 if p.high is None else p.high
        if isinstance(p.default, float):
            d.floating_point_range = [
                FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
            ]
        else:
            d.integer_range = [
                IntegerRange(
                    from_value=int(max(lo, -(2**62))), to_value=int(min(hi, 2**62)), step=1
                )
            ]
    overrides = getattr(node, "_parameter_overrides", {})
    ov = overrides.get(full)
    if (
        ov is not None
        and isinstance(p.default, float)
        and isinstance(ov.value, int)
        and not isinstance(ov.value, bool)
    ):
        overrides[full] = Parameter(full, value=float(ov.value))  # '2' where 2.0 is meant
    try:
        value = node.declare_parameter(full, p.default, d).value
    except (InvalidParameterValueException, ParameterException, TypeError):
        got = overrides.get(full)
        raise ConfigError(
            full, f"{got.value!r} refused" if got is not None else "refused", accepted
        ) from None
    return float(value) if isinstance(p.default, float) else value


def refuse_read_only(params, read_only: set[str]) -> SetParametersResult | None:
    for p in params:
        if p.name in read_only:
            return SetParametersResult(
                successful=False, reason=f"{p.name} is fixed while the node runs"
            )
    return None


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
    from piezo_scanner.loop.wire import stamp_of

    msg.stamp.sec, msg.stamp.nanosec = stamp_of(sample, rate_hz)
    msg.node, msg.mode, msg.sample = node, mode, int(sample)
    msg.controller_enabled = bool(controller_enabled)
    msg.controller_switch_sample = int(switch_sample)
    msg.saturated_samples = int(saturated)
    faults = list(faults)
    if counters is not None:
        # rejected_nonfinite counts NaN/Inf and finite values outside the physical limits
        # (lockstep.Limits)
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
    from piezo_scanner.ros.intra_process import MIRROR_NODE as MIRROR

    out = []
    for ep, topic, role in endpoints:
        n = node.count_publishers(ep.topic_name)
        if n > 1:  # the composed graph's watch mirror writes these topics too: not a peer
            n = sum(i.node_name != MIRROR for i in node.get_publishers_info_by_topic(ep.topic_name))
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


class LoopNodeMixin:
    """What the plant and the controller share: ``pub`` (their per-sample topic), ``pub_status`` and
    ``publish_status(now)``; the CPU wake-up latency request (:mod:`piezo_scanner.ros.cpu`) held
    while their loop runs."""

    cpu_latency = None
    refused_publishes = 0  # per-sample messages Fast DDS refused (a reader not acknowledging)
    sample_out = None  # pub with intra-process delivery (intra_process.IntraPublisher), or None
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
        from piezo_scanner.ros.intra_process import local_twin, watched_publisher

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
        from piezo_scanner.loop.drive_limits import timing_refusal
        from piezo_scanner.ros.parameters import settable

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
        from piezo_scanner.ros.cpu import CpuLatencyRequest, pin_process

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
WAIT_LOG_FIRST_S, WAIT_LOG_EVERY_S = 2.0, 5.0  # a waiting loop says so after 2 s, then every 5 s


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


def init_context(args=None):
    """A fresh rclpy context (the tests make their own; the nodes' main() uses this one).

    rclpy installs no signal handlers here: SIGINT and SIGTERM are ours (``graph.StopFlag``). Its
    own handlers would be uninstalled at shutdown, putting Python's KeyboardInterrupt back while the
    process is still exiting, so a late SIGINT would end it with a traceback.

    Each ``--params-file`` is checked first (it exists, is readable UTF-8 text, is YAML), and rcl's
    own refusal of the arguments becomes one line: a ConfigError naming ``--params-file`` or
    ``--ros-args``.
    """
    from rclpy.signals import SignalHandlerOptions

    _check_params_files(args or [])
    ctx = rclpy.Context()
    try:
        rclpy.init(args=args, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:
        text = str(exc).split(", at /", 1)[0]  # rcl's source locations add nothing for a user
        raise ConfigError(
            "--params-file" if "params file" in text else "--ros-args",
            text,
            "a ROS 2 params YAML file: node_name: {ros__parameters: {...}}",
        ) from None
    return ctx


def _check_params_files(args) -> None:
    """A ConfigError naming ``--params-file`` for a file given after ``--ros-args`` that cannot
    be read as YAML."""
    from piezo_scanner.core.config import read_yaml

    args = list(args)
    if "--ros-args" not in args:
        return
    ros = args[args.index("--ros-args") + 1 :]
    for i, a in enumerate(ros):
        if a == "--params-file":
            if i + 1 >= len(ros):
                raise ConfigError("--params-file", "no file given", "a ROS 2 params YAML file")
            try:
                read_yaml(ros[i + 1])
            except ConfigError as exc:
                raise ConfigError("--params-file", exc.problem, exc.accepted) from None
