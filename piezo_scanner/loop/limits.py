"""The physical limits a message of the loop is held to (:class:`Limits`): a drive beyond the
rails with a margin, a measurement beyond what the instrument can give, refused before it reaches
the physics or the law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.instrument.instrument import InstrumentConfig, tube_zoh

INF = float("inf")


DRIVE_MARGIN = 10.0  # a drive command may exceed the rails by this factor (the amplifier clips it)


OUTPUT_MARGIN = 2.0  # on the rigorous bound of the outputs for inputs at the rails


@dataclass(frozen=True)
class Limits:
    """Largest magnitudes a per-sample value can have: drive command (V or uC), V_x-/V_y- (V),
    d_x/d_y (m)."""

    drive: float = INF
    voltage: float = INF
    displacement_m: float = INF

    def drive_ok(self, x: float, y: float) -> bool:
        return abs(x) <= self.drive and abs(y) <= self.drive

    def measurement_ok(self, vx: float, vy: float, dx: float = 0.0, dy: float = 0.0) -> bool:
        v, d = self.voltage, self.displacement_m
        return abs(vx) <= v and abs(vy) <= v and abs(dx) <= d and abs(dy) <= d


def limits_for(cfg: InstrumentConfig) -> Limits:
    """Limits from the model and the rails.

    The tube's input is bounded by the rails (and the hysteresis on top: a play operator's output
    stays within its threshold of the input); each output is then bounded by the l1 norm of the ZOH
    model's impulse response times that input bound (rigorous for any input), times OUTPUT_MARGIN.
    The drive command may exceed the command that reaches the rails by DRIVE_MARGIN.
    """

    rail = cfg.rail_V
    h = cfg.hysteresis
    h_bound = h.h_bound_V(rail) if h else 0.0
    if cfg.drive == "charge":
        u_in = cfg.charge_C_p * (rail + h_bound)  # electrode charge, uC
        drive = DRIVE_MARGIN * cfg.charge_C_p * rail
    else:
        u_in = rail + h_bound  # electrode voltage, V
        drive = DRIVE_MARGIN * rail / cfg.amp_gain
    d = tube_zoh(cfg)
    rho = float(max(abs(np.linalg.eigvals(d.A))))
    n = int(min(400_000, math.ceil(math.log(1e-9) / math.log(rho)))) if 0 < rho < 1 else 400_000
    acc = np.abs(d.D).copy()
    x = d.B.copy()
    for _ in range(n):
        acc += np.abs(d.C @ x)
        x = d.A @ x
    l1 = acc.sum(axis=1) * u_in * OUTPUT_MARGIN  # per output: V_x-, V_y- (V), d_x, d_y (um)
    noise = 10.0 * cfg.sensor_noise_m_per_rtHz * math.sqrt(0.5 * cfg.rate_hz)
    d_m = max(l1[2], l1[3]) * abs(cfg.sensor_gain) * 1e-6 + noise
    return Limits(drive=drive, voltage=float(max(l1[0], l1[1])), displacement_m=float(d_m))
