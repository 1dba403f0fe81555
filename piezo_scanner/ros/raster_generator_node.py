"""raster_generator: the raster reference, triangle in x and slow ramp in y, with input shaping
(eqs. 7, 54, 68).

Publishes ``reference`` (ReferenceBlock) blocks ahead of the loop, following the plant's ``/clock``
(transient-local: the first block waits for it, and a generator started while a loop runs starts at
the block of the loop's sample); the block with the scan's last sample says so (``last``), and the
plant and the controller end there. The node exits once the plant's ``/clock`` reaches that sample.
``scan.feedforward`` switches the shaping at run time, from the next block on (a sample boundary).
It has no timeout: a paused loop's ``/clock`` stands still, and so does the reference, ``lead``
blocks ahead; its status says ``paused`` while the plant's does, and when the plant's says
``reset`` it sends the scan again from sample 0 (docs/protocol.md).
"""

from __future__ import annotations

import time

from piezo_scanner_msgs.msg import ReferenceBlock, ScannerStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.intra_process import LEAN_SUB
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.loop_node import fill_status, follow_plant
from piezo_scanner.ros.node_interface import SpunNodeDefaults
from piezo_scanner.ros.node_params import declare_all, declare_law, refuse_read_only
from piezo_scanner.ros.parameters import node_defaults, settable
from piezo_scanner.ros.qos import CLOCK_STATE_QOS, REFERENCE_QOS, STATUS_QOS
from piezo_scanner.scan.params import SETTABLE, spec_from_params, with_full_names
from piezo_scanner.scan.reference import ReferenceGenerator


class RasterGenerator(SpunNodeDefaults, Node):
    NODE_NAME = "raster_generator"

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, node_defaults("raster_generator"))
        self.params = p
        self.cfg = InstrumentConfig.from_params(p)
        # the law the shaping and the desired d_x are designed for: its parameters law.*
        declare_law(self, p, self.cfg)
        self.rate = self.cfg.rate_hz
        self.spec = spec_from_params(p)
        self.spec.check(self.rate, self.cfg.rail_V, max_duration_s=1.0e6)
        if self.spec.frame_s is None and not p["scan.duration_s"]:
            self.spec.frame_s = 1.0  # endless scan: one frame a second
        self.gen = ReferenceGenerator(self.cfg, self.spec)
        self.total = int(round(p["scan.duration_s"] * self.rate))  # 0: endless
        self.block, self.lead = int(p["scan.block_size"]), int(p["scan.lead_blocks"])
        self.published = 0  # samples published (the next block's start)
        self.clock_sample = -1  # the plant's newest /clock, as a sample index (-1: not heard yet)
        self.finished = False
        # in every block; the plant and the controller keep to it
        self.sender_id = int(p["senders.generator_id"]) or wire.new_sender_id()
        self.pub = self.create_publisher(ReferenceBlock, "reference", REFERENCE_QOS)
        self.sub_clock = self.create_subscription(
            Clock, "clock", self.on_clock_bytes, CLOCK_STATE_QOS, raw=True, **LEAN_SUB
        )
        self.pub_status = self.create_publisher(ScannerStatus, "status", STATUS_QOS)
        self.plant_paused = False  # the plant's status says paused
        self.sub_plant = follow_plant(self, self._on_plant_mode)
        self.diagnostics = Diagnostics(self)
        self.add_on_set_parameters_callback(self._on_set)
        self.switches: list[tuple[int, str]] = []
        self.on_block = None  # hook(start, r_x, r_y, desired d_x) for in-process collectors
        # composed with its plant: paced by that plant alone (a second graph's /clock in the same
        # namespace would pace it otherwise: a generator that hears another loop's clock first
        # joins that loop)
        self.local_clock = False
        self.last_status = 0.0
        self.status_period = p["status_period_s"]
        what = (
            f"{self.spec.waveform} on {self.spec.excite}, {self.spec.amplitude:g} peak, "
            f"{self.spec.band_low_hz:g}-{self.spec.band_high_hz:g} Hz, period "
            f"{self.spec.period_samples} samples"
            if self.spec.is_excitation
            else f"{self.spec.waveform} {self.spec.amplitude:g} @ {self.spec.frequency_hz:g} Hz, "
            "feed-forward "
            f"{self.spec.feedforward}"
        )
        self.get_logger().info(
            f"{what}, {'endless' if not self.total else f'{self.total} samples'}; sender "
            f"0x{self.sender_id:016x}"
        )

    def _on_set(self, params):
        bad = refuse_read_only(params, set(self.params) - settable(self.params))
        if bad:
            return bad
        new = dict(self.params)
        for q in params:
            new[q.name] = q.value
        try:
            spec = spec_from_params(new)
            # fixed at start: the y ramp's period, and the controller the shaping and the desired
            # d_x are designed for (a run-time controller.enabled switch leaves the reference as it
            # is)
            spec.frame_s, spec.controller = self.spec.frame_s, self.spec.controller
            spec.law_params = self.spec.law_params
            spec.check(self.rate, self.cfg.rail_V, max_duration_s=1.0e6)
            gen = ReferenceGenerator(self.cfg, spec)
        except PiezoScannerError as exc:
            return SetParametersResult(successful=False, reason=with_full_names(str(exc)))
        changed = {
            q.name: q.value
            for q in params
            if q.name in SETTABLE and q.name.startswith("scan.") and q.value != self.params[q.name]
        }
        if changed:
            # the new reference from the next block on: refused if the drive it needs (the
            # controller's share included, the switch's transient too) would reach the rails
            # (piezo_scanner.loop.drive_limits)
            from piezo_scanner.loop.drive_limits import scan_change_refusal

            why = scan_change_refusal(self.cfg, self.spec, spec, self.published, changed)
            if why:
                self.get_logger().warning(why)
                return SetParametersResult(successful=False, reason=why)
        self.params, self.spec, self.gen = new, spec, gen
        self.status_period = new["status_period_s"]
        self.switches.append((self.published, spec.feedforward))
        self.get_logger().info(
            f"scan changed from sample {self.published} on (feed-forward {spec.feedforward})"
        )
        return SetParametersResult(successful=True)

    def fast_subs(self):
        return [(self.sub_clock, self.on_clock_bytes)]

    def _on_plant_mode(self, mode: str) -> None:
        """The plant's mode: ``reset`` sends the scan again from sample 0; else whether it is
        ``paused``."""
        if mode == "reset":
            if self.published == 0:
                return
            self.get_logger().info(
                f"the plant was reset: the reference again from sample 0 (was at {self.published})"
            )
            self.published, self.clock_sample, self.finished = 0, 0, False
            self.fill()
        elif (mode == "paused") != self.plant_paused:
            self.plant_paused = mode == "paused"
        else:
            return
        self.publish_status(time.monotonic())

    @property
    def done(self) -> bool:
        """The loop reached the scan's last sample (an endless scan: never); until then it serves
        late joiners."""
        return self.finished

    def on_clock_bytes(self, data: bytes) -> None:
        if self.local_clock:
            return  # paced by its plant in this process (on_clock_sample), not by any /clock
        c = deserialize_message(data, Clock)
        self.on_clock_sample(int(round((c.clock.sec + c.clock.nanosec * 1e-9) * self.rate)))

    def on_clock_sample(self, sample: int) -> None:
        """The plant's newest sample (its /clock): the blocks follow it."""
        if self.clock_sample < 0 and self.published == 0 and sample >= self.block:
            # started while a loop runs: from the block of the loop's sample on (a block depends on
            # its index only)
            self.published = sample // self.block * self.block
            self.get_logger().info(
                f"joined a running loop at sample {sample}: reference from sample "
                f"{self.published} on"
            )
        self.clock_sample = max(self.clock_sample, sample)
        if self.total and self.clock_sample >= self.total - 1 and not self.finished:
            self.finished = True
            self.get_logger().info(
                f"scan finished: the loop reached its last sample ({self.total - 1})"
            )
        self.fill()

    def fill(self) -> None:
        """Publish blocks until the reference is ``lead`` blocks ahead of the loop, or the scan is
        complete; nothing before the plant's first /clock (it says where the loop stands)."""
        if self.clock_sample < 0:
            return
        while self.published < self.clock_sample + self.lead * self.block:
            if self.total and self.published >= self.total:
                return
            n = self.block if not self.total else min(self.block, self.total - self.published)
            rx, ry, _, desired = self.gen.block(self.published, n)
            msg = ReferenceBlock(
                start_sample=self.published,
                rate_hz=self.rate,
                feedforward=self.spec.feedforward,
                last=bool(self.total) and self.published + n >= self.total,
                sender_id=self.sender_id,
            )
            msg.x, msg.y, msg.desired_dx = (wire.float64_array(v) for v in (rx, ry, desired))
            self.pub.publish(msg)
            if self.on_block is not None:
                self.on_block(self.published, rx, ry, desired)
            self.published += n

    def poll(self, now: float) -> None:
        self.fill()
        if now - self.last_status > self.status_period:
            self.publish_status(now)

    def publish_status(self, now: float) -> None:
        """Its status and /diagnostics."""
        self.last_status = now
        mode = (
            "finished"
            if self.finished
            else "paused"
            if self.plant_paused
            else "waiting"
            if self.clock_sample < 0
            else "running"
        )
        msg = fill_status(
            ScannerStatus(), self.get_name(), mode, max(self.published - 1, 0), self.rate
        )
        self.pub_status.publish(msg)
        self.diagnostics.publish_status(
            now, msg, feedforward=self.spec.feedforward, scan_changes=len(self.switches)
        )

    def finish(self, wait_for_acks: bool = True) -> None:
        pass


def main(args=None):
    run_node(RasterGenerator, args)


if __name__ == "__main__":
    main()
