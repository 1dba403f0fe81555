"""The lock-step protocol of the graph, as pure logic (no rclpy): what each node does with each
message.

* :class:`PlantSide` (plant_emulator): a drive for sample k advances the instrument one sample and
  answers with the measurement of sample k. NaN/Inf payloads, values outside the physical limits
  (:class:`Limits`) and wrong indices are rejected and counted; they never reach the physics. After
  ``timeout_s`` without a drive (once the loop has started) the plant drives zero for one sample,
  flags a fault, and goes on waiting: the loop resumes when the controller answers again. A plant
  that has not stepped yet joins at the index of the first drive it gets (a restarted plant).
  The scan ends at ``max_samples`` or at the last sample of the reference (``on_reference``).
  A measurement the instrument flags as lost (``inject.dropout_rate``,
  :mod:`piezo_scanner.instrument.injection`) is a lost message: the side counts it as sent
  (``lost_last``, ``lost``), the node does not send it, and the retransmission sends it again after
  ``retransmit_s``.
* :class:`ControllerSide` (pvpf_controller): the measurement of sample k and the reference r[k+1]
  step the control law (:mod:`piezo_scanner.core.law`) to the drive of sample k+1 (``u = z + r``,
  eq. 12, for the built-in laws), as soon as r[k+1] is there. Switching the
  controller on or off takes effect at the next drive, a sample boundary, and the sample is kept.
  A controller that has no measurement yet, or none for ``retransmit_s``, joins at the index of the
  newest measurement (a restarted controller, or a plant that drove zero without it).
* **Retransmission** (both sides, ``poll(now)``): a side that has sent nothing for ``retransmit_s``
  while the loop does not move sends its last message again. A message from behind (a duplicate,
  or a restarted peer's) is answered with the last message only when that was sent at least
  ``retransmit_s / 2`` ago: a duplicate that crossed the answer on its way is not answered, so a
  resend never starts an exchange of resends, and once the loop moves no duplicate is answered.
* **Sender** (both sides, the ``sender`` argument: the message's ``sender_id``): a side locks onto
  the peer whose message it takes or answers first (the first valid drive or measurement, or the one
  it joins with), and rejects and counts the messages of any other sender, unanswered, so a second
  node or a rogue one can neither change the loop's samples nor slow it. A new sender (a restarted
  peer draws a new id) is accepted once the locked one has been silent for ``timeout_s``.
  ``sender=None`` (the tests of the protocol alone) skips the check.
* **Pause and step** (plant side, :meth:`PlantSide.pause`, :meth:`PlantSide.resume`,
  :meth:`PlantSide.step`): a paused plant holds the drive of its next sample instead of stepping
  with it (the gate closes at a sample boundary), sends nothing and does not time out; ``step(n)``
  lets n more samples through, one per drive, and holds the loop again; ``resume`` steps with the
  drive it holds. The instrument, the controller and the reference do not move meanwhile, so a
  paused and resumed run gives the samples of an unpaused one bit for bit. The controller side
  learns from the plant's status (:meth:`ControllerSide.plant_paused`): while its plant is paused
  it neither times out nor sends again (a paused loop is not a stalled one).
* **Reset** (:meth:`PlantSide.reset`, :meth:`ControllerSide.reset`): the loop starts again at
  sample 0 from rest (the tube, the amplifiers, the sensors and the control law at zero state, the
  reference from its start), paused or playing as it was; what either side held of the run before
  is dropped (the reference blocks excepted: they depend on their start alone), and a message of
  that run still on its way is rejected by its index.
* The offline simulator steps these same two sides
  (:class:`piezo_scanner.loop.simulator.ClosedLoop`), so the graph gives the offline
  simulator's samples bit for bit.
"""

from __future__ import annotations

import math
import time

from piezo_scanner.core.controller import LoopController
from piezo_scanner.instrument.instrument import Instrument
from piezo_scanner.loop.faults import Counters, FaultLog, SenderLock, admit_block
from piezo_scanner.loop.limits import INF, Limits
from piezo_scanner.loop.reference_buffer import ReferenceBuffer


class OwnStall:
    """What a side's own stall means for its timers."""

    last_progress: float

    def own_stall_ended(self, now: float) -> None:
        """This side's process did not run until ``now`` (SIGSTOP, a Ctrl-Z, starvation): that
        time counts against no peer, so the timeout counts from now (a peer whose lease ended
        meanwhile is found again, and sends again, within it)."""
        if self.last_progress != -INF:
            self.last_progress = max(self.last_progress, now)


class PlantSide(OwnStall):
    """Drive in, measurement out; sample k's outputs are those of Instrument.step(u[k]).

    ``now`` (monotonic wall time, s) may be given to every call (tests do); it defaults to the
    clock.
    """

    def __init__(
        self,
        instrument: Instrument,
        max_samples: int = 0,
        retransmit_s: float = 0.25,
        timeout_s: float = 1.0,
        limits: Limits | None = None,
    ):
        self.instrument = instrument
        self.next_sample = 0
        self.last_measurement: tuple | None = None
        self.counters = Counters()
        self.max_samples = max_samples
        self.end_sample: int | None = None  # the reference's last sample (its last block)
        self.retransmit_s, self.timeout_s = retransmit_s, timeout_s
        self.limits = limits or Limits()
        self.log = FaultLog()
        self.started = False
        self.joined_at: int | None = None  # the first sample, when the plant joined a running loop
        self.last_sent = -INF  # wall time the last measurement went out (new or again)
        self.last_progress = -INF  # wall time of the last new sample
        self.events: list[str] = []  # lines for the node's log (taken by the node)
        self.sender = SenderLock("controller", self.log, self.counters, self.events)
        self.generator = SenderLock("generator", self.log, Counters(), self.events)
        self.zero_driven: list[int] = []  # the samples driven zero (no drive within timeout_s)
        self.paused = False
        self.pauses: list[list] = []  # [wall time paused, resumed (None: still)] of each pause
        self.step_budget = 0  # samples a paused plant still lets through (step)
        self.held: tuple | None = None  # (sample, x, y, sender): the drive a paused plant holds
        self.lost: list[int] = []  # the samples whose measurement was lost (injected losses)
        self.lost_last = False  # the newest measurement is lost: not to be sent

    @property
    def faults(self) -> list[str]:
        return list(self.log.active)

    def paused_wall_s(self, now: float, since: float | None = None) -> float:
        """Wall time (s) the plant was paused, the pause still on counted up to ``now``, only
        from ``since`` on (the loop's first sample; None: all)."""
        lo = -INF if since is None else since
        return sum(max(0.0, (now if b is None else b) - max(a, lo)) for a, b in self.pauses)

    @property
    def gate_open(self) -> bool:
        """Whether the next drive steps the instrument: playing, or paused with steps left."""
        return not self.paused or self.step_budget > 0

    def pause(self, now: float | None = None) -> tuple[bool, str]:
        """Hold the loop at its next sample (the drive of that sample is kept, not stepped with);
        (done, message). Refused once the scan has finished; pausing a paused plant changes
        nothing (steps granted are withdrawn)."""
        if self.finished:
            return False, f"the scan has finished ({self.next_sample} samples): nothing to pause"
        was, self.paused, self.step_budget = self.paused, True, 0
        if was:
            return True, f"already paused at sample {self.next_sample}"
        self.pauses.append([time.monotonic() if now is None else now, None])
        self.events.append(f"paused before sample {self.next_sample}")
        return True, f"paused before sample {self.next_sample}"

    def resume(self, now: float | None = None) -> tuple[bool, str, tuple | None]:
        """Play again: (done, message, (measurement, drive) of the held drive, or None). The
        timeout and the retransmission count from now."""
        now = time.monotonic() if now is None else now
        if not self.paused:
            return True, f"not paused (at sample {self.next_sample})", None
        self.paused, self.step_budget = False, 0
        self.last_progress = self.last_sent = now
        if self.pauses:
            self.pauses[-1][1] = now
        self.events.append(f"resumed at sample {self.next_sample}")
        return True, f"resumed at sample {self.next_sample}", self._release(now)

    def step(self, n: int, now: float | None = None) -> tuple[bool, str, int, tuple | None]:
        """Let ``n`` more samples of a paused loop through, then hold it again: (done, message,
        the first sample they run, (measurement, drive) of the held drive or None). Refused while
        playing (pause first), for ``n`` < 1 and once the scan has finished; the steps are cut to
        the samples left in the scan."""
        now = time.monotonic() if now is None else now
        k = self.next_sample + (self.step_budget if self.paused else 0)
        if not self.paused:
            return False, "not paused: pause the loop first, then step it", k, None
        if n < 1:
            return False, f"steps {n}: at least 1", k, None
        end = self.end
        left = None if end is None else end - k
        if left is not None and left <= 0:
            return False, f"the scan ends at sample {end - 1}: no sample left to step", k, None
        grant = n if left is None else min(n, left)
        self.step_budget += grant
        self.last_progress = self.last_sent = now
        what = f"{grant} samples from sample {k}" + (
            f" (cut from {n}: the scan ends at sample {end - 1})" if grant < n else ""
        )
        self.events.append(f"stepping {what}")
        return True, f"stepping {what}", k, self._release(now)

    def reset(self, now: float | None = None) -> tuple[bool, str]:
        """Start the scan again at sample 0 with the instrument at rest (zero state), paused or
        playing as before (a paused plant stays paused at sample 0; steps granted are withdrawn);
        (done, message). A plant that has stepped stays started: a drive of the run before (its
        index ahead of 0) is rejected, and without a drive 0 it drives zero after its timeout, as
        at any sample; one that has not changes nothing. ``resets`` counts them."""
        now = time.monotonic() if now is None else now
        was = self.next_sample
        self.instrument.reset()
        self.next_sample = 0
        self.last_measurement = self.held = None
        self.lost_last, self.lost = False, []
        self.step_budget = 0
        self.joined_at = None
        self.last_progress = self.last_sent = now
        self.resets += 1
        # (the interval: the samples driven zero, the last of them was - 1)
        for line in self.log.clear("controller not answering", was - 1, now):
            self.events.append(f"reset: {line}")
        text = f"reset at sample {was}: the scan starts again at sample 0 from rest" + (
            " (paused)" if self.paused else ""
        )
        self.events.append(text)
        return True, text

    resets = 0  # times the loop was reset

    def _release(self, now: float) -> tuple | None:
        """Step with the held drive, if there is one and the gate is open: (measurement, drive)."""
        held = self.held
        if held is None or not self.gate_open or held[0] != self.next_sample or self.finished:
            return None
        self.held = None
        if self.paused:
            self.step_budget -= 1
        m = self._advance(held[1], held[2], now)
        self.sender.take(held[3], held[0], now)
        return m, (held[1], held[2])

    @property
    def finished(self) -> bool:
        end = self.end
        return end is not None and self.next_sample >= end

    @property
    def end(self) -> int | None:
        """Samples in the scan (the first index not run), or None: endless (on the hot path: kept
        cheap)."""
        m, e = self.max_samples, self.end_sample
        if e is None:
            return m or None
        return min(m, e + 1) if m else e + 1

    def on_reference(
        self,
        start: int,
        n: int,
        last: bool,
        sender: int | None = None,
        now: float | None = None,
    ) -> bool:
        """A reference block (start sample, length, last flag, the generator's id): its last sample
        ends the scan. False: a block of a generator that is not the loop's (rejected, counted)."""
        if not admit_block(self.generator, self.counters, sender, start, now, self.timeout_s):
            return False
        if last:
            self.end_sample = start + n - 1
        return True

    def on_drive(
        self,
        sample: int,
        x_plus: float,
        y_plus: float,
        now: float | None = None,
        sender: int | None = None,
    ) -> tuple | None:
        """The measurement (sample, vx, vy, dx, dy) to publish: a new one, the last one again, or
        None."""
        now = time.monotonic() if now is None else now
        if not self.sender.admit(sender, sample, now, self.timeout_s):
            return None
        m = self._on_drive(sample, x_plus, y_plus, now, sender)
        if m is not None:
            self.sender.take(sender, sample, now)
        return m

    def _on_drive(
        self, sample: int, x_plus: float, y_plus: float, now: float, sender: int | None = None
    ) -> tuple | None:
        if not (math.isfinite(x_plus) and math.isfinite(y_plus)):
            self.counters.rejected_nonfinite += 1
            return None
        if not self.limits.drive_ok(x_plus, y_plus):
            self.counters.rejected_range += 1
            return None
        if (
            not self.started
            and sample > self.next_sample
            and (self.end is None or sample < self.end)
        ):
            # a plant that has not stepped yet joins the loop where the controller stands (a
            # restarted plant)
            self.next_sample = self.joined_at = sample
            self.events.append(
                f"joined a running loop at sample {sample} (the tube starts at rest)"
            )
        if sample < self.next_sample:
            self.counters.rejected_duplicate += 1
            # the controller did not get our last measurement, or it does not know where the loop
            # stands (restarted): answer with the last measurement, unless that went out less than
            # half a retransmission period ago (it crossed this drive on its way)
            if (
                self.last_measurement is not None
                and now - self.last_sent >= 0.5 * self.retransmit_s
            ):
                return self._again(now)
            return None
        if sample > self.next_sample:
            self.counters.rejected_index += 1
            return None
        if self.finished:
            return None
        if self.paused:
            if self.step_budget <= 0:  # held: stepped with on resume or step
                self.held = (sample, x_plus, y_plus, sender)
                return None
            self.step_budget -= 1
        return self._advance(x_plus, y_plus, now)

    def poll(self, now: float | None = None) -> tuple | None:
        """Timer: zero drive after ``timeout_s`` without one, else the last measurement again after
        ``retransmit_s`` without sending; None when there is nothing to send."""
        now = time.monotonic() if now is None else now
        self.sender.expire(self.next_sample, now, self.timeout_s)
        if not self.started or self.finished or not self.gate_open:
            return None  # (paused: nothing is late, nothing is sent again)
        if now - self.last_progress > self.timeout_s:
            return self.on_timeout(now)
        if now - self.last_sent > self.retransmit_s and self.last_measurement is not None:
            return self._again(now)
        return None

    def on_timeout(self, now: float | None = None) -> tuple | None:
        """No drive within the timeout: drive zero for this sample (after the loop has started)."""
        now = time.monotonic() if now is None else now
        if not self.started or self.finished or not self.gate_open:
            return None
        self.counters.timeouts += 1
        self.zero_driven.append(self.next_sample)
        if self.log.raise_("controller not answering: driving zero", self.next_sample, now):
            self.events.append(
                f"no drive for sample {self.next_sample} within {self.timeout_s:g} s: "
                "driving zero (fault)"
            )
        return self._advance(0.0, 0.0, now, fault=True)

    def _again(self, now: float) -> tuple:
        self.counters.retransmissions += 1
        self.last_sent = now
        return self.last_measurement

    def _advance(self, x_plus: float, y_plus: float, now: float, fault: bool = False) -> tuple:
        if not fault and self.log.active:
            # the interval names the samples driven zero: up to the one before this drive's
            for line in self.log.clear("controller not answering", self.next_sample - 1, now):
                self.events.append(
                    f"drive is back at sample {self.next_sample}: loop resumed ({line})"
                )
        self.started = True
        vx, vy, dx, dy = self.instrument.step(x_plus, y_plus)
        m = (self.next_sample, vx, vy, dx, dy)
        self.lost_last = self.instrument.lost
        if self.lost_last:
            self.lost.append(self.next_sample)
        self.last_measurement = m
        self.next_sample += 1
        self.last_sent = self.last_progress = now
        if self.finished:
            self.events.append(f"scan finished: {self.next_sample} samples")
        return m


class ControllerSide(OwnStall):
    """Measurement of sample k in, drive of sample k+1 out (``now`` as for :class:`PlantSide`)."""

    def __init__(
        self,
        controller: LoopController,
        retransmit_s: float = 0.25,
        timeout_s: float = 1.0,
        limits: Limits | None = None,
    ):
        self.controller = controller
        self.refs = ReferenceBuffer()
        self.next_drive = 0  # the sample of the next drive to send
        self.last_drive: tuple | None = None
        self.counters = Counters()
        self.pending_enable: bool | None = None
        self.switch_sample = 0
        self.waiting_for_reference = False
        self.retransmit_s, self.timeout_s = retransmit_s, timeout_s
        self.limits = limits or Limits()
        self.log = FaultLog()
        self.joined_at: int | None = None
        self.last_sent = -INF
        self.last_progress = -INF  # wall time of the last new measurement (or of the first drive)
        self.events: list[str] = []
        self.sender = SenderLock("plant", self.log, self.counters, self.events)
        self.generator = SenderLock("generator", self.log, Counters(), self.events)
        self._measured = -1
        self._v: tuple[float, float] | None = None  # the measurement the next drive steps with
        self.peer_paused = False  # the plant's status says paused (plant_paused)

    def reset(self, now: float | None = None) -> None:
        """The plant was reset: start again at drive 0, the law at rest, the switch state kept.
        The reference buffer is kept: a block depends on its start alone, and the generator sends
        the scan again from its start, whether before or after this side hears of the reset."""
        now = time.monotonic() if now is None else now
        was = self.next_drive
        self.controller.reset()
        self.next_drive = 0
        self.last_drive = self._v = None
        self._measured = -1
        self.waiting_for_reference = False
        self.joined_at = None
        self.last_sent = self.last_progress = -INF
        self.after_reset = True  # until measurement 0 comes: no joining at a stale index
        self.resets += 1
        for line in self.log.clear("plant not answering", 0, now) + self.log.clear(
            "no reference", 0, now
        ):
            self.events.append(f"reset: {line}")
        self.events.append(f"the plant was reset: drive {was} dropped, starting again at drive 0")

    resets = 0  # times the plant's reset was followed
    after_reset = False

    def plant_paused(self, paused: bool, now: float | None = None) -> None:
        """The plant's status says it is paused (True) or not: while it is, this side neither
        times out nor sends again, and a 'plant not answering' fault raised meanwhile ends (the
        plant is there, it holds the loop); from its resume on, the timeout and the retransmission
        count anew."""
        now = time.monotonic() if now is None else now
        paused = bool(paused)
        if paused == self.peer_paused:
            return
        self.peer_paused = paused
        if paused:
            for line in self.log.clear("plant not answering", self._measured + 1, now):
                self.events.append(f"the plant is paused: not a stall ({line})")
        elif self.last_drive is not None:
            self.last_progress = max(self.last_progress, now)
            self.last_sent = max(self.last_sent, now)

    def on_reference(
        self,
        start: int,
        x,
        y,
        last: bool = False,
        sender: int | None = None,
        now: float | None = None,
    ) -> bool:
        """A reference block (eq. 12's r from sample ``start``) of the generator ``sender``; False:
        one of a generator that is not the loop's (rejected, counted in rejected_reference)."""
        if not admit_block(self.generator, self.counters, sender, start, now, self.timeout_s):
            return False
        self.refs.add(start, x, y, last=last)
        return True

    @property
    def faults(self) -> list[str]:
        return list(self.log.active)

    @property
    def finished(self) -> bool:
        return self.refs.last_sample is not None and self.next_drive > self.refs.last_sample

    def request_enabled(self, on: bool) -> None:
        """Switch the controller on or off at the next drive (a sample boundary)."""
        self.pending_enable = bool(on)

    def start(self, now: float | None = None) -> tuple | None:
        """The drive of sample 0, once r[0] is there."""
        if self.next_drive != 0:
            return None
        now = time.monotonic() if now is None else now
        d = self._drive(now)
        if d is not None:
            self.last_progress = now
        return d

    def on_measurement(
        self,
        sample: int,
        vx: float,
        vy: float,
        now: float | None = None,
        dx: float = 0.0,
        dy: float = 0.0,
        sender: int | None = None,
    ) -> tuple | None:
        """The drive (sample, x, y) to publish: a new one, the last one again, or None."""
        now = time.monotonic() if now is None else now
        if not self.sender.admit(sender, sample, now, self.timeout_s):
            return None
        before = self._measured
        d = self._on_measurement(sample, vx, vy, now, dx, dy)
        if (
            d is not None or self._measured != before
        ):  # taken (a drive that waits for its reference too)
            self.sender.take(sender, sample, now)
        return d

    def _on_measurement(
        self, sample: int, vx: float, vy: float, now: float, dx: float, dy: float
    ) -> tuple | None:
        if not (
            math.isfinite(vx) and math.isfinite(vy) and math.isfinite(dx) and math.isfinite(dy)
        ):
            self.counters.rejected_nonfinite += 1
            return None
        if not self.limits.measurement_ok(vx, vy, dx, dy):
            self.counters.rejected_range += 1
            return None
        if sample <= self._measured:
            self.counters.rejected_duplicate += 1
            # the plant did not get our drive: send it again, unless it went out less than half a
            # retransmission period ago (it crossed this measurement on its way)
            if (
                self.last_drive is not None
                and self.last_drive[0] == self._measured + 1
                and now - self.last_sent >= 0.5 * self.retransmit_s
            ):
                return self._again(now)
            return None
        if self.after_reset:
            if sample != 0:  # a measurement of the run before the reset, still on its way
                self.counters.rejected_index += 1
                return None
            self.after_reset = False
        if sample != self.next_drive - 1:
            stalled = self._measured < 0 or now - self.last_progress >= self.retransmit_s
            if not stalled or sample < self.next_drive - 1:
                self.counters.rejected_index += 1
                return None
            # the loop stands further on than this controller knows: a restarted controller (its
            # state starts at zero), or a plant that drove zero without it: join at the plant's
            # sample
            self.joined_at = sample + 1
            self.events.append(
                f"joined the loop at sample {sample + 1} (measurement {sample}; "
                f"{'controller state from zero' if self._measured < 0 else 'samples skipped'})"
            )
            if (
                self._measured >= 0 and sample - 1 > self._measured
            ):  # (else: the plant drove `sample` with zero)
                self.log.raise_(
                    f"measurements {self._measured + 1}-{sample - 1} missed",
                    self._measured + 1,
                    now,
                )
                self.log.clear("measurements", sample, now)
            self.next_drive = sample + 1
        # the laws step with it once the drive's reference is there (switched off: not at all)
        self._v = (vx, vy) if self.controller.enabled else None
        self._measured = sample
        self.last_progress = now
        if self.log.active:
            for line in self.log.clear("plant not answering", sample, now):
                self.events.append(f"measurements are back at sample {sample} ({line})")
        return self._drive(now)

    def poll(self, now: float | None = None) -> tuple | None:
        """Timer: the last drive again after ``retransmit_s`` without sending; faults after
        ``timeout_s`` without a measurement or a reference."""
        now = time.monotonic() if now is None else now
        self.sender.expire(self._measured + 1, now, self.timeout_s)
        if self.last_drive is None or self.finished or self.peer_paused:
            return None
        quiet = now - self.last_progress > self.timeout_s
        if self.waiting_for_reference:
            if quiet and self.log.raise_(
                "no reference: waiting for the raster generator", self.next_drive, now
            ):
                self.events.append(
                    f"no reference for sample {self.next_drive} within {self.timeout_s:g} s (fault)"
                )
            return None
        if quiet and self.log.raise_("plant not answering", self._measured + 1, now):
            self.events.append(
                f"no measurement for sample {self._measured + 1} within {self.timeout_s:g} s "
                "(fault)"
            )
        if now - self.last_sent > self.retransmit_s:
            return self._again(now)
        return None

    def resume(self, now: float | None = None) -> tuple | None:
        """Try again to send the drive that waited for its reference."""
        if not self.waiting_for_reference:
            return None
        return self._drive(time.monotonic() if now is None else now)

    def _again(self, now: float) -> tuple:
        self.counters.retransmissions += 1
        self.last_sent = now
        return self.last_drive

    def _drive(self, now: float) -> tuple | None:
        k = self.next_drive
        if self.finished:
            return None
        r = self.refs.get(k)
        if r is None:
            self.waiting_for_reference = True
            return None
        if self.waiting_for_reference:
            self.waiting_for_reference = False
            for line in self.log.clear("no reference", k, now):
                self.events.append(f"reference is back at sample {k} ({line})")
        if self.pending_enable is not None:
            if self.pending_enable != self.controller.enabled:
                self.controller.set_enabled(self.pending_enable)
                self.switch_sample = k
                self._v = None  # switched on: the laws start from rest
            self.pending_enable = None
        v = self._v
        if v is None:  # the first drive, or the first after a switch
            u_x, u_y = self.controller.start(r[0], r[1])
        else:
            self._v = None
            u_x, u_y = self.controller.step(v[0], v[1], r[0], r[1])
        d = (k, u_x, u_y)
        self.last_drive = d
        self.next_drive = k + 1
        self.last_sent = now
        if self.last_progress == -INF:  # the first drive (sent once its reference came) starts
            self.last_progress = now  # the wait for a measurement
        if k % 4096 == 0:
            self.refs.drop_before(k - 1)
        if self.finished:
            self.events.append(f"scan finished: last drive {k}")
        return d
