"""Drive electronics: the voltage amplifier and the DC-accurate grounded-load charge amplifier
(Section VI-A, Fig. 20).

Both are stepped once per sample with plain floats (they sit in the per-sample loop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezo_scanner.core.config import get_float
from piezo_scanner.core.discretize import lag_pole, lag_state_space


@dataclass
class VoltageAmplifier:
    """Output ``v = clip(LPF(gain * command), -rail_V, rail_V)``; saturated samples are counted.

    ``bandwidth_hz = 0`` means an ideal (infinitely fast) amplifier; otherwise a first-order
    low-pass, discretized exactly for a command held over the sample.
    """

    gain: float = 1.0  # V/V
    rail_V: float = 200.0
    bandwidth_hz: float = 0.0
    dt: float = 5e-5

    def __post_init__(self):
        self._a = lag_pole(self.bandwidth_hz, self.dt)
        self.reset()

    def linear_model(self, n: int = 2):
        """The amplifier without its rails, on ``n`` channels: gain times its first-order lag (a
        StateSpace)."""
        return lag_state_space(self.bandwidth_hz, self.dt, self.gain, n)

    def reset(self) -> None:
        self._v = 0.0
        self.saturated_samples = 0

    def step(self, command: float) -> float:
        a = self._a
        v = a * self._v + (1.0 - a) * self.gain * command if a else self.gain * command
        self._v = v
        rail = self.rail_V
        if v > rail:
            self.saturated_samples += 1
            return rail
        if v < -rail:
            self.saturated_samples += 1
            return -rail
        return v

    @staticmethod
    def from_params(params, dt: float) -> "VoltageAmplifier":
        return VoltageAmplifier(
            gain=get_float(
                params, "voltage_amplifier.gain", low=0.0, low_open=True, high=1000.0, unit="V/V"
            ),
            rail_V=get_float(
                params, "voltage_amplifier.rail_V", low=0.0, low_open=True, high=2000.0, unit="V"
            ),
            bandwidth_hz=get_float(
                params, "voltage_amplifier.bandwidth_hz", low=0.0, high=1e7, unit="Hz"
            ),
            dt=dt,
        )


@dataclass
class ChargeAmplifier:
    """The DC-accurate charge source of Fig. 20 driving one electrode.

    The amplifier forces the load current ``i = C_s dv_ref/dt + v_ref/R_s`` with the reference
    ``v_ref = q_cmd / C_s`` (gain C_s, charge per volt). Part of it leaks through the parallel
    resistance R_p as ``v_L / R_p``; the rest charges the electrode. With ``R_p C_p = R_s C_s =
    tau`` (eq. 55) and the electrode voltage ``v_L = q / C_p - H``, where H is the hysteresis
    voltage of :mod:`piezo_scanner.instrument.hysteresis`, the charge error ``e = q - q_cmd`` obeys

        de/dt = -(e - C_p H) / tau.

    Above ``f_c = 1 / (2 pi tau)`` e stays small: the tube is charge-driven and free of
    hysteresis. Below f_c, ``q -> q_cmd + C_p H``: voltage-dominant, hysteresis returns. The
    compliance voltage ``v_L`` is limited by the rails; a saturated sample is counted and the
    charge held at what the rail allows. Charge is in the unit of Table II (uC), C_p in uC/V.
    """

    C_p: float = 2.42  # uC/V, the electrode's capacitance in Table II's charge unit
    C_s: float = 2.42  # uC/V, the gain
    f_c_hz: float = 2.0
    rail_V: float = 200.0
    dt: float = 5e-5

    def __post_init__(self):
        self._a = lag_pole(self.f_c_hz, self.dt)
        self.reset()

    @property
    def R_p_ohm(self) -> float:
        """R_p from f_c = 1 / (2 pi R_p C_p), with C_p in uF."""
        return 1.0 / (2 * math.pi * self.f_c_hz * self.C_p * 1e-6)

    @property
    def R_s_ohm(self) -> float:
        """R_s from R_s C_s = R_p C_p (eq. 55)."""
        return self.R_p_ohm * self.C_p / self.C_s

    def reset(self) -> None:
        self._e = 0.0
        self.v_load = 0.0
        self.saturated_samples = 0

    def step(self, q_cmd: float, h_prev: float) -> float:
        """The electrode charge q for this sample, given the hysteresis voltage of the last one."""
        q = q_cmd + self._e
        v = q / self.C_p - h_prev
        rail = self.rail_V
        if v > rail or v < -rail:
            self.saturated_samples += 1
            v = rail if v > 0 else -rail
            q = self.C_p * (v + h_prev)
        self.v_load = v
        return q

    def advance(self, q: float, q_cmd: float, h: float) -> None:
        """Exact update of the charge error over one sample, H held."""
        a = self._a
        self._e = a * (q - q_cmd) + (1.0 - a) * self.C_p * h

    @staticmethod
    def from_params(params, dt: float) -> "ChargeAmplifier":
        return ChargeAmplifier(
            C_p=get_float(params, "charge_amplifier.C_p_uF", low=0.0, low_open=True, unit="uF"),
            C_s=get_float(params, "charge_amplifier.C_s_uF", low=0.0, low_open=True, unit="uF"),
            f_c_hz=get_float(params, "charge_amplifier.f_c_hz", low=1e-4, high=1e4, unit="Hz"),
            rail_V=get_float(
                params, "charge_amplifier.rail_V", low=0.0, low_open=True, high=2000.0, unit="V"
            ),
            dt=dt,
        )
