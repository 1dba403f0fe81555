"""`piezo-scanner check-controller NODE`: a short scripted scan against any controller node of the
graph, checked rule by rule (:mod:`piezo_scanner.loop.conformance`, docs/protocol.md).

The check plays the plant and the generator: it publishes the reference blocks of a short triangle
scan (transient-local, so a controller that subscribes late still gets them), answers each drive k
with measurement k of the emulated instrument (``--config``), and sends one measurement twice on
purpose. It reports pass or fail per rule and the loop rate the controller reached.

With a scenario as ``--config`` (an ``inject`` section, docs/injection.md) the emulated instrument
has its imperfections, and a measurement the injection loses is held back and sent
``retransmit_s`` (the scenario's) later, as the plant's retransmission would; the check then also
keeps the measured ``d_x`` (``ControllerCheck.d_x``) for the tracking figures.
"""

from __future__ import annotations

import math
import time

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.loop.conformance import DUPLICATE_QUIET_S, ControllerCheck
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
from piezo_scanner.ros.lifecycle import destroy_within, init_context
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS
from piezo_scanner.ros.run_graph import namespace_args
from piezo_scanner.ros.spin import RawLoop
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import ScanSpec

BLOCK = 1000  # samples a reference block


def check_controller(
    node_name: str,
    config: str,
    samples: int = 4000,
    namespace: str | None = None,
    timeout_s: float = 1.0,
    wait_s: float = 30.0,
    progress=None,
) -> ControllerCheck:
    """Run the check against the controller node ``node_name`` (its name without namespace);
    a PiezoScannerError if no such node publishes ``drive`` within ``wait_s``."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock
    from rclpy.node import Node

    cfg = InstrumentConfig.load(config)
    instrument = Instrument(cfg)
    resend_s = float(cfg.params.get("retransmit_s", 0.25))  # a lost measurement's, s
    check_d_x: dict[int, float] = {}
    limits = limits_for(cfg)
    spec = ScanSpec(duration_s=samples / cfg.rate_hz, y_amplitude=5.0)
    gen = ReferenceGenerator(cfg, spec)
    check = ControllerCheck(
        samples, limits.drive, timeout_s, duplicate_at=samples // 2, loop_rate_hz=cfg.rate_hz
    )
    sender = wire.new_sender_id()
    ns_args = namespace_args(namespace)
    ctx = init_context(["--ros-args", *ns_args] if ns_args else [])
    node = Node("controller_check", context=ctx)
    try:
        pub = node.create_publisher(Measurement, "measurement", SAMPLE_QOS, **LEAN_PUB)
        ref = node.create_publisher(ReferenceBlock, "reference", REFERENCE_QOS)

        def on_drive(data: bytes) -> None:
            try:
                k, _, _, x, y, who = wire.unpack_drive(data)
            except ValueError as exc:
                check.fail("finite, within the rails", f"a drive that does not decode: {exc}")
                return
            now = time.monotonic()
            first = k not in check.drives
            check.drive(k, x, y, who, now)
            if not first or k != len(check.drives) - 1 or k >= samples:
                return
            ok = math.isfinite(x) and math.isfinite(y) and limits.drive_ok(x, y)
            vx, vy, dx, dy = instrument.step(x if ok else 0.0, y if ok else 0.0)
            check_d_x[k] = dx
            sec, ns = wire.stamp_of(k, cfg.rate_hz)
            m = wire.pack_measurement(k, sec, ns, vx, vy, dx, dy, sender)
            if instrument.lost:  # an injected loss: sent again as the plant's retransmission
                held.append((now + resend_s, k, m))
                check.lost.append(k)
                return
            if k == check.duplicate_at + 1:
                # quiet after the repeat: a drive answering it as new comes before this one
                held.append((now + DUPLICATE_QUIET_S, k, m))
                return
            pub.publish(m)
            check.sent(k, time.monotonic())
            if k == check.duplicate_at:
                pub.publish(m)  # the same measurement again

        held = []  # (when, sample, bytes): the measurement held back after the repeat

        sub = node.create_subscription(
            DriveCommand, "drive", on_drive, SAMPLE_QOS, raw=True, **LEAN_SUB
        )
        for start in range(0, samples, BLOCK):
            n = min(BLOCK, samples - start)
            rx, ry, _, desired = gen.block(start, n)
            msg = ReferenceBlock(
                start_sample=start, rate_hz=cfg.rate_hz, feedforward=spec.feedforward
            )
            msg.x, msg.y, msg.desired_dx = (wire.float64_array(v) for v in (rx, ry, desired))
            msg.last = start + n >= samples
            msg.sender_id = sender
            ref.publish(msg)
        t0 = time.monotonic()
        topic = node.resolve_topic_name("drive")
        while time.monotonic() - t0 < wait_s:
            names = {i.node_name for i in node.get_publishers_info_by_topic(topic)}
            if node_name in names and pub.get_subscription_count() > 0:
                break
            time.sleep(0.05)
        else:
            raise PiezoScannerError(
                f"parameter 'NODE': no node '{node_name}' publishing {topic} and subscribing "
                f"{node.resolve_topic_name('measurement')} within {wait_s:g} s (accepted: the "
                "name of a running controller node, e.g. pvpf_controller)"
            )
        loop = RawLoop(ctx, [(sub, on_drive)])
        last_progress, last_count = time.monotonic(), -1
        while not check.complete:
            loop.spin_once(0.01 if held else 0.05)
            now = time.monotonic()
            if held and now >= held[0][0]:
                held.sort()
                _, k, m = held.pop(0)
                pub.publish(m)
                check.sent(k, time.monotonic())
            if len(check.drives) != last_count:
                last_count, last_progress = len(check.drives), now
                if progress is not None:
                    progress(last_count)
            elif now - last_progress > max(3 * timeout_s, 2.0):
                break
        # late copies of the last drives: give them a moment to arrive
        t_end = time.monotonic() + 0.2
        while time.monotonic() < t_end:
            loop.spin_once(0.05)
    finally:
        destroy_within([node], ctx)  # (bounded: a Fast DDS teardown can block for ever)
    check.d_x = check_d_x
    check.desired_dx = gen.block(0, samples)[3]
    return check
