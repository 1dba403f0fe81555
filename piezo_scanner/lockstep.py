"""The lock-step protocol of the graph, as pure logic (no rclpy): what each node does with each message.

* :class:`PlantSide` (plant_emulator): a drive for sample k advances the instrument one sample and
  answers with the measurement of sample k. NaN/Inf payloads and wrong or duplicate indices are
  rejected and counted; they never reach the physics. A duplicate drive is the controller
  retransmitting: the last measurement is sent again. After ``timeout_s`` without a drive (once the
  loop has started) the plant drives zero for one sample, flags a fault, and goes on waiting: the
  loop resumes when the controller answers again.
* :class:`ControllerSide` (pvpf_controller): the measurement of sample k updates the controller and
  gives the drive of sample k+1, ``u = z + r`` (eq. 12), as soon as r[k+1] is there. Switching the
  controller on or off takes effect at the next drive, a sample boundary, and the sample is kept.
* Both follow the same order of operations as :class:`piezo_scanner.simulator.ClosedLoop`, so the
  graph gives the offline simulator's samples bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .controller import LoopController
from .instrument import Instrument


@dataclass
class Counters:
    rejected_nonfinite: int = 0
    rejected_duplicate: int = 0
    rejected_index: int = 0
    timeouts: int = 0
    retransmissions: int = 0


class PlantSide:
    """Drive in, measurement out; sample k's outputs are those of Instrument.step(u[k])."""

    def __init__(self, instrument: Instrument, max_samples: int = 0):
        self.instrument = instrument
        self.next_sample = 0
        self.last_measurement: tuple | None = None
        self.counters = Counters()
        self.max_samples = max_samples
        self.faults: list[str] = []
        self.started = False

    @property
    def finished(self) -> bool:
        return bool(self.max_samples) and self.next_sample >= self.max_samples

    def on_drive(self, sample: int, x_plus: float, y_plus: float) -> tuple | None:
        """The measurement (sample, vx, vy, dx, dy) to publish, the last one again for a duplicate, or None."""
        if not (math.isfinite(x_plus) and math.isfinite(y_plus)):
            self.counters.rejected_nonfinite += 1
            return None
        if sample < self.next_sample:
            self.counters.rejected_duplicate += 1
            if sample == self.next_sample - 1 and self.last_measurement is not None:
                self.counters.retransmissions += 1
                return self.last_measurement
            return None
        if sample > self.next_sample:
            self.counters.rejected_index += 1
            return None
        if self.finished:
            return None
        return self._advance(x_plus, y_plus)

    def on_timeout(self) -> tuple | None:
        """No drive within the timeout: drive zero for this sample (after the loop has started)."""
        if not self.started or self.finished:
            return None
        self.counters.timeouts += 1
        if "controller not answering: driving zero" not in self.faults:
            self.faults.append("controller not answering: driving zero")
        return self._advance(0.0, 0.0, fault=True)

    def _advance(self, x_plus: float, y_plus: float, fault: bool = False) -> tuple:
        if not fault and self.faults:
            self.faults = [f for f in self.faults if not f.startswith("controller not answering")]
        self.started = True
        vx, vy, dx, dy = self.instrument.step(x_plus, y_plus)
        m = (self.next_sample, vx, vy, dx, dy)
        self.last_measurement = m
        self.next_sample += 1
        return m


class ReferenceBuffer:
    """Reference samples by absolute index, filled from blocks; later blocks override earlier ones."""

    def __init__(self):
        self._blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._starts: list[int] = []
        self.last_sample: int | None = None  # index of the final sample when the scan is finite

    def add(self, start: int, x, y, last: bool = False) -> None:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if start not in self._blocks:
            self._starts.append(start)
            self._starts.sort()
        self._blocks[start] = (x, y)
        if last:
            self.last_sample = start + len(x) - 1

    def get(self, sample: int) -> tuple[float, float] | None:
        # newest block covering the sample (blocks do not overlap in normal operation)
        for start in reversed(self._starts):
            if start <= sample:
                x, y = self._blocks[start]
                i = sample - start
                if i < len(x):
                    return float(x[i]), float(y[i])
                return None
        return None

    def drop_before(self, sample: int) -> None:
        keep = [s for s in self._starts if s + len(self._blocks[s][0]) > sample]
        for s in self._starts:
            if s not in keep:
                del self._blocks[s]
        self._starts = keep


class ControllerSide:
    """Measurement of sample k in, drive of sample k+1 out."""

    def __init__(self, controller: LoopController):
        self.controller = controller
        self.refs = ReferenceBuffer()
        self.next_drive = 0  # the sample of the next drive to send
        self.last_drive: tuple | None = None
        self.counters = Counters()
        self.pending_enable: bool | None = None
        self.switch_sample = 0
        self.waiting_for_reference = False

    @property
    def finished(self) -> bool:
        return self.refs.last_sample is not None and self.next_drive > self.refs.last_sample

    def request_enabled(self, on: bool) -> None:
        """Switch the controller on or off at the next drive (a sample boundary)."""
        self.pending_enable = bool(on)

    def start(self) -> tuple | None:
        """The drive of sample 0, once r[0] is there."""
        if self.next_drive != 0:
            return None
        return self._drive()

    def on_measurement(self, sample: int, vx: float, vy: float) -> tuple | None:
        """The drive (sample, x, y) to publish, the last one again for a duplicate, or None."""
        if not (math.isfinite(vx) and math.isfinite(vy)):
            self.counters.rejected_nonfinite += 1
            return None
        if sample <= self._measured:
            self.counters.rejected_duplicate += 1
            if sample == self._measured and self.last_drive is not None and self.last_drive[0] == sample + 1:
                # the plant sent it again: it did not get our drive
                self.counters.retransmissions += 1
                return self.last_drive
            return None
        if sample != self.next_drive - 1:
            self.counters.rejected_index += 1
            return None
        self.controller.update(vx, vy)
        self._measured = sample
        return self._drive()

    _measured = -1

    def resume(self) -> tuple | None:
        """Try again to send the drive that waited for its reference."""
        if not self.waiting_for_reference:
            return None
        return self._drive()

    def _drive(self) -> tuple | None:
        k = self.next_drive
        if self.finished:
            return None
        r = self.refs.get(k)
        if r is None:
            self.waiting_for_reference = True
            return None
        self.waiting_for_reference = False
        if self.pending_enable is not None:
            if self.pending_enable != self.controller.enabled:
                self.controller.set_enabled(self.pending_enable)
                self.switch_sample = k
            self.pending_enable = None
        z_x, z_y = self.controller.outputs()
        d = (k, z_x + r[0], z_y + r[1])
        self.last_drive = d
        self.next_drive = k + 1
        if k % 4096 == 0:
            self.refs.drop_before(k - 1)
        return d
