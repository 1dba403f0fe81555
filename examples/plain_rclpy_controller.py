#!/usr/bin/env python3
"""A PVPF damping controller written as a plain rclpy node, against the lock-step contract alone.

It uses nothing of piezo_scanner but the message types (piezo_scanner_msgs) and the numbers of a
design (the discrete controller's A, B, C, from `piezo-scanner design --json`): rclpy's
SingleThreadedExecutor, typed messages, one callback per message. The contract it keeps is
docs/protocol.md: drive 0 once the reference and the plant are there; drive k + 1 = z[k + 1] +
r[k + 1] after measurement k, once; a duplicate measurement ignored; the last drive again after
0.25 s without an answer; one random sender_id; the end at the reference's last sample.

With the plant and the generator running (`ros2 run piezo_scanner plant_emulator ...`,
`ros2 run piezo_scanner raster_generator ...`, or the venv's console scripts):

    piezo-scanner design --json > pvpf.json && python examples/plain_rclpy_controller.py pvpf.json

(`--min-subscribers 2` when a recorder listens, so that it hears drive 0 too.)
"""

from __future__ import annotations

import json
import random
import sys
import time

import rclpy
from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

SAMPLES = QoSProfile(  # drive and measurement (docs/protocol.md, "Topics")
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
REFERENCE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=64,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
RETRANSMIT_S = 0.25


class Axis:
    """z[k] = C x[k]; x[k+1] = A x[k] + B v[k] (the strictly proper discrete PVPF)."""

    def __init__(self, a, b, c):
        self.a = (a[0][0], a[0][1], a[1][0], a[1][1])
        self.b = (b[0][0], b[1][0])
        self.c = (c[0][0], c[0][1])
        self.x0 = self.x1 = 0.0

    def output(self) -> float:
        return self.c[0] * self.x0 + self.c[1] * self.x1

    def update(self, v: float) -> None:
        a, b, x0, x1 = self.a, self.b, self.x0, self.x1
        self.x0 = a[0] * x0 + a[1] * x1 + b[0] * v
        self.x1 = a[2] * x0 + a[3] * x1 + b[1] * v


class PlainController(Node):
    def __init__(self, design: dict, min_subscribers: int = 1):
        super().__init__("plain_controller")
        self.min_subscribers = min_subscribers  # 2 with a recorder: it must hear drive 0 too
        ss = design["discrete"]["controller"]
        self.rate_hz = float(design["discrete"]["rate_hz"])
        self.axes = [Axis(ss["A"], ss["B"], ss["C"]) for _ in range(2)]
        self.sender_id = random.SystemRandom().getrandbits(64) | 1
        self.rx: dict[int, float] = {}
        self.ry: dict[int, float] = {}
        self.last_sample: int | None = None  # the scan's last sample (the block marked last)
        self.next_drive = 0
        self.plant = None  # the sender_id of the plant this controller follows
        self.last_drive: DriveCommand | None = None
        self.last_sent = 0.0
        self.done = False
        self.waiting = False
        self.t_first = None
        self.pub = self.create_publisher(DriveCommand, "drive", SAMPLES)
        self.create_subscription(Measurement, "measurement", self.on_measurement, SAMPLES)
        self.create_subscription(ReferenceBlock, "reference", self.on_reference, REFERENCE)
        self.create_timer(0.05, self.on_timer)
        self.get_logger().info(
            f"waiting for the reference and the plant; sender {self.sender_id:#x}"
        )

    def on_reference(self, msg: ReferenceBlock) -> None:
        for i, (x, y) in enumerate(zip(msg.x, msg.y)):
            self.rx[msg.start_sample + i] = x
            self.ry[msg.start_sample + i] = y
        if msg.last:
            self.last_sample = msg.start_sample + len(msg.x) - 1
        if self.waiting and self.next_drive in self.rx:
            self.waiting = False
            self.send(self.next_drive)

    def send(self, k: int) -> None:
        msg = DriveCommand(sample=k, sender_id=self.sender_id)
        msg.stamp.sec, msg.stamp.nanosec = divmod(k * 1_000_000_000 // int(self.rate_hz), 10**9)
        msg.x_plus = self.axes[0].output() + self.rx.pop(k)
        msg.y_plus = self.axes[1].output() + self.ry.pop(k)
        self.pub.publish(msg)
        self.last_drive, self.last_sent = msg, time.monotonic()
        self.next_drive = k + 1

    def on_timer(self) -> None:
        if self.next_drive == 0:
            if 0 in self.rx and self.pub.get_subscription_count() >= self.min_subscribers:
                self.t_first = time.monotonic()
                self.send(0)
        elif not self.done and time.monotonic() - self.last_sent > RETRANSMIT_S:
            self.pub.publish(self.last_drive)  # unanswered: the same drive again
            self.last_sent = time.monotonic()

    def on_measurement(self, msg: Measurement) -> None:
        if self.plant is None:
            self.plant = msg.sender_id
        if msg.sender_id != self.plant or msg.sample != self.next_drive - 1 or self.done:
            return  # another plant, a duplicate, or not the answer to our last drive
        self.axes[0].update(msg.v_x_minus)
        self.axes[1].update(msg.v_y_minus)
        if self.last_sample is not None and msg.sample >= self.last_sample:
            self.done = True
            dt = time.monotonic() - self.t_first
            self.get_logger().info(
                f"scan finished: {msg.sample + 1} samples, {(msg.sample + 1) / dt:,.0f} samples/s"
            )
            return
        if self.next_drive in self.rx:
            self.send(self.next_drive)
        else:  # the reference is late: on_reference sends the drive when it comes
            self.waiting = True


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "design", metavar="DESIGN.json", help="the output of piezo-scanner design --json"
    )
    p.add_argument(
        "--min-subscribers",
        type=int,
        default=1,
        help="subscribers of drive before drive 0 (the plant; 2 with a recorder); default 1",
    )
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    with open(a.design, encoding="utf-8") as fh:
        design = json.load(fh)
    rclpy.init()
    node = PlainController(design, a.min_subscribers)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not node.done:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # after a Ctrl-C rclpy has shut its context down: nothing more can be sent or acknowledged
        if rclpy.ok():
            node.pub.wait_for_all_acked(Duration(seconds=5))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
