"""The naive baseline of ``bench loop``: the loop's three nodes as a ROS user writes them first.

rclpy's ``SingleThreadedExecutor``, typed messages (``DriveCommand``, ``Measurement``,
``ReferenceBlock``), one callback per message, default reliable QoS of depth 10, and the same
pure core as the package's nodes (:class:`~piezo_scanner.instrument.instrument.Instrument`,
:class:`~piezo_scanner.core.controller.LoopController`,
:class:`~piezo_scanner.instrument.reference.ReferenceGenerator`). No fault handling: no timeouts,
no retransmission, no sender check. It is what the package's raw wait-set loop is measured
against: the ratio of the two rates holds across machines where the rates do not.
"""

from __future__ import annotations

import time

import numpy as np


def run_naive(config: str, spec, block: int = 1000, lead: int = 4, timeout_s: float = 300.0):
    """Run ``spec`` through the three naive nodes in one process; (samples/s of the loop from its
    first drive to its last measurement, the samples as arrays u, V, d)."""
    import rclpy
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from piezo_scanner.core.controller import LoopController, design_for
    from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
    from piezo_scanner.loop.wire import stamp_of
    from piezo_scanner.scan.reference import ReferenceGenerator

    cfg = InstrumentConfig.load(config, perturb=spec.perturb)
    n = int(round(spec.duration_s * cfg.rate_hz))
    u, V, d = (np.full((n, 2), np.nan) for _ in range(3))

    class Plant(Node):
        def __init__(self, context):
            super().__init__("naive_plant", context=context)
            self.instrument = Instrument(cfg)
            self.pub = self.create_publisher(Measurement, "measurement", 10)
            self.create_subscription(DriveCommand, "drive", self.on_drive, 10)

        def on_drive(self, msg: DriveCommand) -> None:
            k = msg.sample
            vx, vy, dx, dy = self.instrument.step(msg.x_plus, msg.y_plus)
            u[k], V[k], d[k] = (msg.x_plus, msg.y_plus), (vx, vy), (dx, dy)
            out = Measurement(sample=k, v_x_minus=vx, v_y_minus=vy, d_x=dx, d_y=dy)
            out.stamp.sec, out.stamp.nanosec = stamp_of(k, cfg.rate_hz)
            self.pub.publish(out)

    class Controller(Node):
        def __init__(self, context):
            super().__init__("naive_controller", context=context)
            design = design_for(cfg.axis, spec.controller, spec.shift_rad_s)
            self.loop = LoopController(design, cfg.dt)
            self.rx: dict[int, float] = {}
            self.ry: dict[int, float] = {}
            self.pub = self.create_publisher(DriveCommand, "drive", 10)
            self.create_subscription(Measurement, "measurement", self.on_measurement, 10)
            self.create_subscription(ReferenceBlock, "reference", self.on_reference, 10)
            self.started = False
            self.timer = self.create_timer(0.05, self.try_start)
            self.t_first = self.t_last = None

        def on_reference(self, msg: ReferenceBlock) -> None:
            for i, (x, y) in enumerate(zip(msg.x, msg.y)):
                self.rx[msg.start_sample + i] = x
                self.ry[msg.start_sample + i] = y

        def try_start(self) -> None:
            if not self.started and 0 in self.rx and self.pub.get_subscription_count() > 0:
                self.started = True
                self.timer.cancel()
                self.t_first = time.perf_counter()
                self.send(0)

        def send(self, k: int, v=None) -> None:
            r = (self.rx.pop(k), self.ry.pop(k))
            u_x, u_y = self.loop.start(*r) if v is None else self.loop.step(*v, *r)
            msg = DriveCommand(sample=k, x_plus=u_x, y_plus=u_y)
            msg.stamp.sec, msg.stamp.nanosec = stamp_of(k, cfg.rate_hz)
            self.pub.publish(msg)

        def on_measurement(self, msg: Measurement) -> None:
            if msg.sample + 1 < n:
                self.send(msg.sample + 1, (msg.v_x_minus, msg.v_y_minus))
            else:
                self.t_last = time.perf_counter()

    class Generator(Node):
        def __init__(self, context):
            super().__init__("naive_generator", context=context)
            self.gen = ReferenceGenerator(cfg, spec)
            self.published = 0
            self.pub = self.create_publisher(ReferenceBlock, "reference", 10)
            self.create_subscription(Measurement, "measurement", self.on_measurement, 10)
            self.timer = self.create_timer(0.05, self.first_blocks)

        def first_blocks(self) -> None:
            if self.pub.get_subscription_count() > 0:
                self.timer.cancel()
                self.fill(0)

        def fill(self, sample: int) -> None:
            while self.published < min(n, sample + lead * block):
                m = min(block, n - self.published)
                rx, ry, _, desired = self.gen.block(self.published, m)
                msg = ReferenceBlock(start_sample=self.published, rate_hz=cfg.rate_hz)
                msg.x, msg.y, msg.desired_dx = rx.tolist(), ry.tolist(), desired.tolist()
                msg.last = self.published + m >= n
                self.pub.publish(msg)
                self.published += m

        def on_measurement(self, msg: Measurement) -> None:
            if msg.sample % block == 0:
                self.fill(msg.sample)

    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    nodes = [Plant(ctx), Controller(ctx), Generator(ctx)]
    for node in nodes:
        executor.add_node(node)
    ctrl = nodes[1]
    t0 = time.monotonic()
    try:
        while ctrl.t_last is None and time.monotonic() - t0 < timeout_s:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown(timeout_sec=0)
        for node in nodes:
            node.destroy_node()
        ctx.try_shutdown()
    if ctrl.t_last is None:
        raise RuntimeError(f"naive graph: not finished within {timeout_s:g} s")
    rate = (n - 1) / (ctrl.t_last - ctrl.t_first)
    return rate, u, V, d
