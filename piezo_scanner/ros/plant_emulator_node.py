"""plant_emulator: the emulated tube, amplifiers and sensors (pure core:
:mod:`piezo_scanner.instrument.instrument`).

Subscribes ``drive`` (DriveCommand) and ``reference`` (ReferenceBlock: only where the scan ends),
publishes ``measurement`` (Measurement) one sample per drive, ``/clock`` (simulated time: at start,
every ``clock_every`` samples and at the last sample; transient-local, so a node that starts late
learns where the loop stands) and ``status`` (ScannerStatus). Every measurement carries this plant's
random ``sender_id``; drives of a controller other than the one it follows are rejected
(docs/faults.md: the sender rule). Topics are relative (``clock`` too): ``-r __ns:=/NS`` puts the
node in a graph of its own. Faults: docs/faults.md.

Services (private names: ``/NS/plant_emulator/...``; docs/protocol.md, pause, step and reset):
``~/pause`` and ``~/resume`` (std_srvs/Trigger) hold the loop at its next sample and play it again,
``~/step`` (piezo_scanner_msgs/StepSimulation) runs n samples of a paused loop, ``~/reset``
(std_srvs/Trigger) starts the scan again at sample 0 from rest (``/clock`` goes back to 0). While
paused the status says ``paused`` (published at once), and the controller and the generator, which
follow it, say so too and do not time out; a reset is one status ``reset``, on which they start
again from sample 0 too.

The ``inject.*`` parameters (docs/injection.md) add a rig's imperfections, set at start or while the
loop runs (from the next sample). A measurement the injection loses is not sent: it goes out on
``lost_measurement`` (a DriveCommand of its sample, values 0) for the record, and on ``measurement``
when the retransmission sends it again, as any lost message.
"""

from __future__ import annotations

import time

from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock, ScannerStatus
from piezo_scanner_msgs.srv import StepSimulation
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.injection import check as check_injection
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.loop.lockstep import PlantSide
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.ros.diagnostics import Diagnostics
from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
from piezo_scanner.ros.lifecycle import run_node
from piezo_scanner.ros.loop_node import (
    LoopNodeMixin,
    RateMeter,
    StartGate,
    fill_status,
    peer_faults,
    pin_senders,
)
from piezo_scanner.ros.node_params import declare_all
from piezo_scanner.ros.parameters import node_defaults
from piezo_scanner.ros.qos import (
    CLOCK_STATE_QOS,
    REFERENCE_QOS,
    SAMPLE_QOS,
    STATUS_QOS,
    ZERO_DRIVE_QOS,
)


class PlantEmulator(LoopNodeMixin, Node):
    NODE_NAME = "plant_emulator"

    def __init__(
        self, context=None, parameter_overrides=None, cli_args=None, name: str = NODE_NAME
    ):
        super().__init__(
            name, context=context, parameter_overrides=parameter_overrides or [], cli_args=cli_args
        )
        p = declare_all(self, node_defaults("plant_emulator"))
        self.params = p
        self.cfg = InstrumentConfig.from_params(p, perturb=p["perturb"])
        self.rate = self.cfg.rate_hz
        self.limits = limits_for(self.cfg)
        self.side = PlantSide(
            Instrument(self.cfg, injectable=True),
            max_samples=int(p["max_samples"]),
            retransmit_s=p["retransmit_s"],
            timeout_s=p["timeout_s"],
            limits=self.limits,
        )
        self.clock_every, self.status_period = int(p["clock_every"]), p["status_period_s"]
        self.min_clock_subscribers = int(p["min_clock_subscribers"])
        self._clock_wait_logged = False
        self.init_cpu(p)
        self.pub = self.create_publisher(Measurement, "measurement", SAMPLE_QOS, **LEAN_PUB)
        self.sub = self.create_subscription(
            DriveCommand, "drive", self.on_drive_bytes, SAMPLE_QOS, raw=True, **LEAN_SUB
        )
        self.sub_ref = self.create_subscription(
            ReferenceBlock,
            "reference",
            self.on_reference_bytes,
            REFERENCE_QOS,
            raw=True,
            **LEAN_SUB,
        )
        self.gate = StartGate(self, self.pub, p["min_subscribers"], p["start_settle_s"])
        self._held = None  # a drive that came before the loop could start (StartGate)
        self.pub_clock = self.create_publisher(
            Clock, "clock", CLOCK_STATE_QOS
        )  # /clock, or <namespace>/clock
        self.pub_status = self.create_publisher(ScannerStatus, "status", STATUS_QOS)
        # the samples driven zero for want of a drive: part of the loop's record (docs/faults.md)
        self.pub_zero = self.create_publisher(DriveCommand, "zero_drive", ZERO_DRIVE_QOS)
        self._zero_sent = 0
        # the samples whose measurement an injected loss kept from going out (docs/injection.md)
        self.pub_lost = self.create_publisher(DriveCommand, "lost_measurement", ZERO_DRIVE_QOS)
        self.diagnostics = Diagnostics(self)
        self.add_on_set_parameters_callback(self._on_set)
        self.on_sample = None  # hook(sample, u_x, u_y, vx, vy, dx, dy) for in-process collectors
        self.on_clock = None  # hook(sample) of every /clock it publishes: a generator beside it
        self.t_created = time.monotonic()
        self.last_status = 0.0
        self.meter = RateMeter(self.rate)
        self._stamp = wire.stamper(self.rate)
        self.malformed = 0
        self.old_layout = 0  # drives without sender_id (an older piezo_scanner's controller)
        # in every measurement; the controller keeps to it
        self.sender_id = int(p["senders.plant_id"]) or wire.new_sender_id()
        pin_senders(self.side, p["senders.controller_id"], p["senders.generator_id"])
        self.peer_faults: list[str] = []
        # pause, resume, step: served by the executor's turns (spin.SERVICE_PERIOD_S)
        self.srv_pause = self.create_service(Trigger, "~/pause", self._on_pause)
        self.srv_resume = self.create_service(Trigger, "~/resume", self._on_resume)
        self.srv_step = self.create_service(StepSimulation, "~/step", self._on_step)
        self.srv_reset = self.create_service(Trigger, "~/reset", self._on_reset)
        self._announce_reset = False  # the next status says 'reset' (once)
        self.on_reset = None  # hook() of every reset, for in-process collectors
        # where the loop stands, for a generator that starts after this plant
        self._publish_clock(0)
        self.get_logger().info(
            f"{self.cfg.drive} drive at {self.rate:g} Hz; waiting for 'drive' (timeout "
            f"{self.timeout_s:g} s; drives beyond |{self.limits.drive:.4g}| refused); sender "
            f"0x{self.sender_id:016x}"
        )

    @property
    def timeout_s(self) -> float:
        return self.side.timeout_s

    @property
    def retransmit_s(self) -> float:
        return self.side.retransmit_s

    @timeout_s.setter
    def timeout_s(self, value: float) -> None:
        self.side.timeout_s = value

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        bad = self._refuse_set(params)
        if bad:
            return bad
        inj = self.side.instrument.injection
        for q in params:
            if q.name.startswith("inject."):
                try:  # checked all first: a refused set changes nothing
                    check_injection(q.name, q.value)
                except PiezoScannerError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        for q in params:
            if q.name.startswith("inject."):
                inj.set(q.name, q.value)  # from the next sample on
            if q.name == "timeout_s":
                self.side.timeout_s = q.value
            elif q.name == "retransmit_s":
                self.side.retransmit_s = q.value
            elif q.name == "status_period_s":
                self.status_period = q.value
        return SetParametersResult(successful=True)

    @property
    def done(self) -> bool:
        return self.side.finished

    def _on_pause(self, request, response):
        """``~/pause``: hold the loop before its next sample."""
        response.success, response.message = self.side.pause(time.monotonic())
        self._controlled()
        return response

    def _on_resume(self, request, response):
        """``~/resume``: play again (the held drive is stepped with at once)."""
        response.success, response.message, got = self.side.resume(time.monotonic())
        self._controlled(got)
        return response

    def _on_step(self, request, response):
        """``~/step``: run ``steps`` samples of the paused loop, then hold it again."""
        ok, text, first, got = self.side.step(int(request.steps), time.monotonic())
        response.success, response.status_message, response.first_sample = ok, text, first
        self._controlled(got)
        return response

    def _on_reset(self, request, response):
        """``~/reset``: the scan again from sample 0, the instrument at rest; the status says
        ``reset`` once (the controller and the generator start again on it) and ``/clock`` goes
        back to 0."""
        response.success, response.message = self.side.reset(time.monotonic())
        self.side.zero_driven.clear()
        self._zero_sent = 0
        self._held = None
        if self.on_reset is not None:
            self.on_reset()
        self._publish_clock(0)
        self._announce_reset = True
        self._controlled()
        return response

    def _controlled(self, got=None) -> None:
        """After a pause, resume or step: the measurement of a drive it released, the log lines,
        and the status at once (the controller and the generator follow its mode)."""
        if got is not None:
            self._publish(*got)
        if self.side.events:
            self._log_events()
        self.publish_status(time.monotonic())

    def fast_subs(self):
        return [(self.sub, self.on_drive_bytes), (self.sub_ref, self.on_reference_bytes)]

    def on_reference_bytes(self, data: bytes) -> None:
        try:
            msg = unpack_reference_block(data)
        except ValueError:
            self.malformed += 1
            return
        self.side.on_reference(msg.start_sample, len(msg.x), msg.last, msg.sender_id or None)
        if self.side.events:  # a rejected block's fault, or the end already behind the loop
            self._log_events()

    def on_drive_bytes(self, data: bytes) -> None:
        try:
            sample, _, _, x, y, sender = wire.unpack_drive(data)
        except wire.OldLayout as exc:
            self.malformed += 1
            if not self.old_layout:
                self.get_logger().error(
                    f"{exc}: a controller of an older piezo_scanner; its drives are rejected"
                )
            self.old_layout += 1
            return
        except ValueError:
            self.malformed += 1
            return
        if not self.side.started and not self._may_start():
            # not everyone hears us yet: the newest drive is held and answered once they do (poll);
            # the generator must hear /clock, or it stops 4 blocks ahead and the loop stalls there
            self._held = data
            return
        self._step_drive(sample, x, y, sender)

    def _may_start(self) -> bool:
        return (
            self.pub_clock.get_subscription_count() >= self.min_clock_subscribers
            and self.gate.ready()
        )

    def _step_drive(self, sample, x, y, sender) -> None:
        before = self.side.next_sample
        m = self.side.on_drive(sample, x, y, sender=sender)
        if m is not None:
            self._publish(m, (x, y) if self.side.next_sample != before else None)
        if self.side.events:
            self._log_events()

    def _publish_clock(self, sample: int) -> None:
        c = Clock()
        c.clock.sec, c.clock.nanosec = wire.stamp_of(sample, self.rate)
        self.pub_clock.publish(c)
        if self.on_clock is not None:
            self.on_clock(sample)

    def _publish(self, m, u) -> None:
        sample = m[0]
        sec, ns = self._stamp(sample)
        if u is not None and self.side.lost_last:
            # an injected loss: not sent; the retransmission sends it again (the timer's)
            self.pub_lost.publish(wire.pack_drive(sample, sec, ns, 0.0, 0.0, self.sender_id))
            sent = True
        else:
            sent = self.publish_sample(
                wire.pack_measurement(sample, sec, ns, m[1], m[2], m[3], m[4], self.sender_id)
            )
        if not sent:
            # refused (a subscriber that does not acknowledge, e.g. a killed recorder until its
            # lease ends): no controller could answer a measurement that did not go out, so the
            # timeout starts again from now; the retransmission sends this one again. Driving zero
            # meanwhile would step past a measurement nobody got, a hole in every record
            self.side.last_progress = time.monotonic()
        if u is None:  # a retransmission
            return
        if sample % self.clock_every == 0 or self.side.finished or sample == self.side.joined_at:
            self._publish_clock(sample)
        if self.on_sample is not None:
            self.on_sample(sample, u[0], u[1], m[1], m[2], m[3], m[4])

    def poll(self, now: float) -> None:
        side = self.side
        self.hold_cpu_latency(
            side.started and not side.finished and not side.faults and side.gate_open
        )
        if (
            not side.started
            and not self._clock_wait_logged
            and now - self.t_created > 2.0
            and self.pub_clock.get_subscription_count() < self.min_clock_subscribers
        ):
            self._clock_wait_logged = True
            self.get_logger().info(
                f"waiting for {self.min_clock_subscribers} subscriber(s) of /clock (the raster "
                "generator); min_clock_subscribers: 0 starts without"
            )
        if self._held is not None and self._may_start():
            held, self._held = self._held, None
            sample, _, _, x, y, sender = wire.unpack_drive(held)
            self._step_drive(sample, x, y, sender)
        before = side.next_sample
        m = side.poll(now)
        if m is not None:
            self._publish(m, (0.0, 0.0) if side.next_sample != before else None)
        while self._zero_sent < len(side.zero_driven):
            k = side.zero_driven[self._zero_sent]
            self.pub_zero.publish(wire.pack_drive(k, *self._stamp(k), 0.0, 0.0, self.sender_id))
            self._zero_sent += 1
            if side.faults:
                self.publish_status(now)
        if side.events:
            self._log_events()
        if now - self.last_status > self.status_period:
            self.publish_status(now)

    def publish_status(self, now: float) -> None:
        self.last_status = now
        side = self.side
        self.peer_faults = peer_faults(
            self,
            [(self.sub, "drive", "controller"), (self.pub, "measurement", "plant")],
            self.peer_faults,
        )
        faults = self.peer_faults + side.log.status_lines() + self.refused_lines()
        mode = (
            "reset"  # once, right after a reset: the loop's other nodes start again on it
            if self._announce_reset
            else "finished"
            if side.finished
            else "paused"  # (active faults stay in the list, and /diagnostics says them)
            if side.paused
            else (
                "fault"
                if side.faults or self.peer_faults
                else ("running" if side.started else "waiting")
            )
        )
        msg = fill_status(
            ScannerStatus(),
            self.get_name(),
            mode,
            max(side.next_sample - 1, 0),
            self.rate,
            side.counters,
            faults,
            self.meter.update(side.next_sample),
            saturated=side.instrument.saturated_samples,
        )
        msg.rejected_index += self.malformed
        self._announce_reset = False
        self.pub_status.publish(msg)
        self.diagnostics.publish_status(now, msg)


def main(args=None):
    run_node(PlantEmulator, args)


if __name__ == "__main__":
    main()
