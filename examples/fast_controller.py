#!/usr/bin/env python3
"""The controller of plain_rclpy_controller.py through piezo_scanner's fast path: raw CDR bytes
packed and unpacked with ``struct`` (piezo_scanner.loop.wire) and a wait set of its own
(piezo_scanner.ros.spin.RawLoop) instead of rclpy's executor and typed messages. The control law
and the contract are the same, line for line; the loop rate it reaches is printed at the end, to be
compared with the plain one's.

    piezo-scanner design --json > pvpf.json && python examples/fast_controller.py pvpf.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock
from rclpy.node import Node

from piezo_scanner.loop import wire as cdr
from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
from piezo_scanner.ros.lifecycle import init_context
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS
from piezo_scanner.ros.spin import RawLoop

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from plain_rclpy_controller import RETRANSMIT_S, Axis  # noqa: E402 (the same law)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "design", metavar="DESIGN.json", help="the output of piezo-scanner design --json"
    )
    p.add_argument("--min-subscribers", type=int, default=1, help="as plain_rclpy_controller.py")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    with open(a.design, encoding="utf-8") as fh:
        design = json.load(fh)
    ss, rate = design["discrete"]["controller"], float(design["discrete"]["rate_hz"])
    axes = [Axis(ss["A"], ss["B"], ss["C"]) for _ in range(2)]
    ctx = init_context([])
    node = Node("fast_controller", context=ctx)
    pub = node.create_publisher(DriveCommand, "drive", SAMPLE_QOS, **LEAN_PUB)
    sender = cdr.new_sender_id()
    st = {"next": 0, "plant": None, "last": None, "sent": 0.0, "end": None, "done": False}
    st["waiting"] = False
    rx: dict[int, float] = {}
    ry: dict[int, float] = {}

    def send(k: int) -> None:
        sec, ns = cdr.stamp_of(k, rate)
        data = cdr.pack_drive(
            k, sec, ns, axes[0].output() + rx.pop(k), axes[1].output() + ry.pop(k), sender
        )
        pub.publish(data)
        st.update(last=data, sent=time.monotonic(), next=k + 1)

    def on_measurement(data: bytes) -> None:
        k, _, _, vx, vy, _, _, who = cdr.unpack_measurement(data)
        if st["plant"] is None:
            st["plant"] = who
        if who != st["plant"] or k != st["next"] - 1 or st["done"]:
            return
        axes[0].update(vx)
        axes[1].update(vy)
        if st["end"] is not None and k >= st["end"]:
            st["done"] = True
            dt = time.monotonic() - st["t0"]
            node.get_logger().info(f"scan finished: {k + 1} samples, {(k + 1) / dt:,.0f} samples/s")
        elif st["next"] in rx:
            send(st["next"])
        else:  # the reference is late: on_reference sends the drive when it comes
            st["waiting"] = True

    def on_reference(data: bytes) -> None:
        from rclpy.serialization import deserialize_message

        msg = deserialize_message(data, ReferenceBlock)
        for i, (x, y) in enumerate(zip(msg.x, msg.y)):
            rx[msg.start_sample + i], ry[msg.start_sample + i] = x, y
        if msg.last:
            st["end"] = msg.start_sample + len(msg.x) - 1
        if st["waiting"] and st["next"] in rx:
            st["waiting"] = False
            send(st["next"])

    subs = [
        (
            node.create_subscription(
                Measurement, "measurement", on_measurement, SAMPLE_QOS, raw=True, **LEAN_SUB
            ),
            on_measurement,
        ),
        (
            node.create_subscription(
                ReferenceBlock, "reference", on_reference, REFERENCE_QOS, raw=True, **LEAN_SUB
            ),
            on_reference,
        ),
    ]
    loop = RawLoop(ctx, subs)
    try:
        while ctx.ok() and not st["done"]:
            loop.spin_once(0.05)
            now = time.monotonic()
            if st["next"] == 0:
                if 0 in rx and pub.get_subscription_count() >= a.min_subscribers:
                    st["t0"] = now
                    send(0)
            elif now - st["sent"] > RETRANSMIT_S and st["last"] is not None:
                pub.publish(st["last"])  # unanswered: the same drive again
                st["sent"] = now
    except KeyboardInterrupt:
        pass
    finally:
        from rclpy.duration import Duration

        pub.wait_for_all_acked(Duration(seconds=5))
        node.destroy_node()
        ctx.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
