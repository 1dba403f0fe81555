"""pvpf_controller: the damping controller in the sampled loop: any control law (core:
:mod:`piezo_scanner.core.law`, :mod:`piezo_scanner.loop.lockstep`).

Subscribes ``measurement`` (uses V_x-, V_y-: eq. 13) and ``reference`` (ReferenceBlock), publishes
``drive`` one sample ahead (controller output + reference, eq. 12, for the built-in laws), and
``status``. The law is ``law`` (a built-in name, or a law's class ``MODULE:CLASS`` /
``FILE.py:CLASS``), else ``controller.type`` (PVPF by default: pole placement, eqs. 29-50; PPF;
IRC); its parameters are ``law.*`` (and ``controller.shift_rad_s`` for PVPF and PPF), declared once
the law is known. It is designed at start from the plant model of the parameters;
``controller.enabled`` switches it in or out at run time, at a sample boundary. A controller started
while a loop runs joins it at the plant's sample, with its state at zero; faults (no measurement or
no reference for ``timeout_s``, rogue values): docs/faults.md. Every drive carries this controller's
random ``sender_id``; measurements of a plant other than the one it follows are rejected. It
follows the plant's ``status``: while that says ``paused`` (the plant's pause service), it neither
times out nor sends again, and its own status says ``paused``; when it says ``reset``, it starts
again at drive 0 with the law at rest (docs/protocol.md).
"""

from __future__ import annotations

import time

from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock, ScannerStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node

from piezo_scanner.core.controller import LoopController
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.loop.lockstep import ControllerSide
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.ros.cpu import IDLE_RELEASE_S
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.loop_node import (
    LoopNodeMixin,
    RateMeter,
    StartGate,
    fill_status,
    follow_plant,
    peer_faults,
    pin_senders,
)
from piezo_scanner.ros.node_params import declare_all, declare_law
from piezo_scanner.ros.parameters import node_defaults
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS, STATUS_QOS


class PVPFController(LoopNodeMixin, Node):
    NODE_NAME = "pvpf_controller"

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, node_defaults("pvpf_controller"))
        self.params = p
        self.cfg = InstrumentConfig.from_params(p)
        self.rate = self.cfg.rate_hz
        self.law, make = declare_law(self, p, self.cfg)
        loop = LoopController(make, enabled=bool(p["controller.enabled"]))
        self.design = loop.design
        self.limits = limits_for(self.cfg)
        self.side = ControllerSide(
            loop, retransmit_s=p["retransmit_s"], timeout_s=p["timeout_s"], limits=self.limits
        )
        self.status_period = p["status_period_s"]
        self.peer_faults: list[str] = []
        self.init_cpu(p)
        self._progress = (
            0,
            0.0,
        )  # (next drive, when it last moved): the CPU latency request follows the loop
        self.pub = self.create_publisher(DriveCommand, "drive", SAMPLE_QOS, **LEAN_PUB)
        self.gate = StartGate(self, self.pub, p["min_subscribers"], p["start_settle_s"])
        self._held = None  # a measurement that came before its drive could go out (StartGate)
        self.sub = self.create_subscription(
            Measurement, "measurement", self.on_measurement_bytes, SAMPLE_QOS, raw=True, **LEAN_SUB
        )
        self.sub_ref = self.create_subscription(
            ReferenceBlock,
            "reference",
            self.on_reference_bytes,
            REFERENCE_QOS,
            raw=True,
            **LEAN_SUB,
        )
        self.pub_status = self.create_publisher(ScannerStatus, "status", STATUS_QOS)
        self.sub_plant = follow_plant(self, self._on_plant_mode)
        self.diagnostics = Diagnostics(self)
        self.add_on_set_parameters_callback(self._on_set)
        self.last_status = 0.0
        self.meter = RateMeter(self.rate)
        self._stamp = wire.stamper(self.rate)
        self.malformed = 0
        self.old_layout = 0  # measurements without sender_id (an older piezo_scanner's plant)
        # in every drive; the plant keeps to it
        self.sender_id = int(p["senders.controller_id"]) or wire.new_sender_id()
        pin_senders(self.side, p["senders.plant_id"], p["senders.generator_id"])
        if loop.axes:
            self.get_logger().info(
                f"{loop.summary()} at {self.rate:g} Hz, {'on' if loop.enabled else 'off'}; "
                f"sender 0x{self.sender_id:016x}"
            )

    def _on_set(self, params):
        bad = self._refuse_set(params)
        if bad:
            return bad
        for q in params:
            if q.name == "controller.enabled":
                if q.value and not self.side.controller.axes:
                    return SetParametersResult(
                        successful=False,
                        reason="controller.type is 'off': there is no controller to switch on",
                    )
                self.side.request_enabled(bool(q.value))
                if bool(q.value) != self.side.controller.enabled:
                    self.get_logger().info(
                        f"controller.enabled {bool(q.value)}: the controller is switched "
                        f"{'on' if q.value else 'off'} from drive {self.side.next_drive} on"
                    )
            elif q.name == "retransmit_s":
                self.side.retransmit_s = q.value
            elif q.name == "timeout_s":
                self.side.timeout_s = q.value
            elif q.name == "status_period_s":
                self.status_period = q.value
        return SetParametersResult(successful=True)

    def fast_subs(self):
        return [(self.sub, self.on_measurement_bytes), (self.sub_ref, self.on_reference_bytes)]

    def _on_plant_mode(self, mode: str) -> None:
        """The plant's mode: ``reset`` starts this side again at drive 0 (unless it stands there
        already); else whether it is ``paused``."""
        side, now = self.side, time.monotonic()
        if mode == "reset":
            if side.next_drive == 0:
                return
            side.reset(now)
            self._held = None
        elif (mode == "paused") != side.peer_paused:
            side.plant_paused(mode == "paused", now)
        else:
            return
        if side.events:
            self._log_events()
        self.publish_status(now)

    @property
    def done(self) -> bool:
        return self.side.finished

    def on_measurement_bytes(self, data: bytes) -> None:
        try:
            sample, _, _, vx, vy, dx, dy, sender = wire.unpack_measurement(data)
        except wire.OldLayout as exc:
            self.malformed += 1
            if not self.old_layout:
                self.get_logger().error(
                    f"{exc}: a plant of an older piezo_scanner; its measurements are rejected"
                )
            self.old_layout += 1
            return
        except ValueError:
            self.malformed += 1
            return
        if self.side.last_drive is None and not self.gate.ready():
            # a controller that joins a running loop (restarted) answers once everyone hears its
            # drives, as at the start: the newest measurement is held and answered then (poll)
            self._held = data
            return
        self._send(self.side.on_measurement(sample, vx, vy, dx=dx, dy=dy, sender=sender))
        if self.side.events:
            self._log_events()

    def on_reference_bytes(self, data: bytes) -> None:
        try:
            msg = unpack_reference_block(data)
        except ValueError:
            self.malformed += 1
            return
        if msg.rate_hz != self.rate:
            self.get_logger().error(
                f"reference block at {msg.rate_hz:g} Hz ignored: the loop runs at {self.rate:g} Hz"
            )
            return
        taken = self.side.on_reference(
            msg.start_sample, msg.x, msg.y, last=msg.last, sender=msg.sender_id or None
        )
        if self.side.events:
            self._log_events()
        if taken:
            self._send(self.side.resume())

    def _send(self, d) -> None:
        if d is None:
            return
        sec, ns = self._stamp(d[0])
        self.publish_sample(wire.pack_drive(d[0], sec, ns, d[1], d[2], self.sender_id))

    def poll(self, now: float) -> None:
        side = self.side
        if side.next_drive != self._progress[0]:
            self._progress = (side.next_drive, now)
        self.hold_cpu_latency(
            side.next_drive > 1 and not side.finished and now - self._progress[1] < IDLE_RELEASE_S
        )
        if self._held is not None and self.gate.ready(now):
            held, self._held = self._held, None
            self.on_measurement_bytes(held)
        if side.next_drive == 0 and self.gate.ready(now):
            self._send(side.start(now))
        else:
            self._send(side.poll(now))
        if side.events:
            self._log_events()
        if now - self.last_status > self.status_period:
            self.publish_status(now)

    def publish_status(self, now: float) -> None:
        self.last_status = now
        side = self.side
        self.peer_faults = peer_faults(
            self,
            [(self.sub, "measurement", "plant"), (self.pub, "drive", "controller")],
            self.peer_faults,
        )
        mode = (
            "finished"
            if side.finished
            else "paused"  # its plant is (active faults stay in the list)
            if side.peer_paused
            else (
                "fault"
                if side.faults or self.peer_faults
                else "waiting"
                if side.waiting_for_reference or side.next_drive == 0
                else "running"
            )
        )
        msg = fill_status(
            ScannerStatus(),
            self.get_name(),
            mode,
            max(side.next_drive - 1, 0),
            self.rate,
            side.counters,
            self.peer_faults + side.log.status_lines() + self.refused_lines(),
            self.meter.update(side.next_drive),
            controller_enabled=side.controller.enabled,
            switch_sample=side.switch_sample,
        )
        msg.rejected_index += self.malformed
        self.pub_status.publish(msg)
        self.diagnostics.publish_status(now, msg, controller_enabled=msg.controller_enabled)


def main(args=None):
    run_node(PVPFController, args)


if __name__ == "__main__":
    main()
