"""The emulated instrument, stepped one sample at a time: amplifier(s), hysteresis, two-axis tube,
sensors.

Signal chain of one sample k (both axes):

* voltage drive: command (V) -> voltage amplifier (gain, bandwidth, rails) -> v;
  hysteresis ``v_eff = v + H[v]`` -> linear tube (Table I);
* charge drive: command (charge, uC) -> charge amplifier (Fig. 20) -> electrode charge q
  (with ``H[v_L]`` leaking in below f_c) -> linear tube (Table II);
* tube outputs ``V_x-, V_y-`` (V) go out as they are; ``d_x, d_y`` (um) through the
  capacitive sensors, which report m;
* with ``inject.*`` set (:mod:`piezo_scanner.instrument.injection`): the command through the
  amplifier's gain error, the tube retuned while its resonance drifts, the measurement through the
  injected noise, lag, quantization and delay, and each lost measurement flagged (``lost``).

The tube is the exact ZOH discretization of :class:`piezo_scanner.instrument.tube.TwoAxisTube`. The
per-sample arithmetic uses plain floats (numpy costs more than it saves on 4 states). A non-finite
command is never passed on: the last valid one is held and the sample counted in
``rejected_inputs``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.config import get_choice, get_float, load_params, resolve_config
from piezo_scanner.core.discretize import check_rate, zoh
from piezo_scanner.core.plant import DRIVES, AxisModel, StateSpace, axis_model_from_params
from piezo_scanner.instrument import injection
from piezo_scanner.instrument.amplifiers import ChargeAmplifier, VoltageAmplifier
from piezo_scanner.instrument.hysteresis import (
    PlayHysteresis,
    PreisachHysteresis,
    hysteresis_from_params,
)
from piezo_scanner.instrument.sensors import CapacitiveSensor
from piezo_scanner.instrument.tube import Coupling, TwoAxisTube


@dataclass
class InstrumentConfig:
    """Everything the instrument is built from; see config/voltage.yaml for the parameters."""

    axis: AxisModel
    rate_hz: float = 20000.0
    coupling: Coupling = field(default_factory=Coupling)
    # added mass (Figs. 9, 17): resonance frequency times this; AxisModel.with_added_mass
    perturb: float = 1.0
    amp_gain: float = 1.0
    amp_rail_V: float = 200.0
    amp_bandwidth_hz: float = 0.0
    charge_C_p: float = 2.42
    charge_C_s: float = 2.42
    charge_f_c_hz: float = 2.0
    charge_rail_V: float = 200.0
    hysteresis: PlayHysteresis | PreisachHysteresis | None = None
    sensor_gain: float = 1.0
    sensor_bandwidth_hz: float = 0.0
    sensor_noise_m_per_rtHz: float = 0.0
    sensor_seed: int = 0
    params: dict = field(default_factory=dict)
    # the inject.* values (injection.values_of): all off by default
    inject: dict = field(default_factory=lambda: dict(injection.DEFAULTS))

    @property
    def injecting(self) -> bool:
        """Whether any ``inject.*`` imperfection is on."""
        return not injection.is_off(self.inject)

    @property
    def drive(self) -> str:
        return self.axis.drive

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def rail_V(self) -> float:
        """The rails of the amplifier in use: the voltage amplifier's output, or the charge
        amplifier's compliance."""
        return self.amp_rail_V if self.drive == "voltage" else self.charge_rail_V

    def tube(self) -> TwoAxisTube:
        """The two-axis tube; with ``perturb`` != 1 the added mass of
        :meth:`AxisModel.with_added_mass`."""
        axis = self.axis if self.perturb == 1.0 else self.axis.with_added_mass(self.perturb)
        return TwoAxisTube(axis, self.coupling)

    @staticmethod
    def from_params(
        params: dict, perturb: float = 1.0, inject: dict | None = None
    ) -> "InstrumentConfig":
        """The config of the parameters ``params``; ``inject``: inject.* values over theirs."""
        if inject:
            params = {**params, **inject}
        drive = get_choice(params, "drive", DRIVES)
        rate = check_rate(
            get_float(params, "loop_rate_hz", low=1000.0, high=1e6, unit="Hz"), "loop_rate_hz"
        )
        if not (math.isfinite(perturb) and 0.5 <= perturb <= 1.5):
            from piezo_scanner.core.errors import ConfigError

            raise ConfigError(
                "perturb", f"{perturb}", "[0.5, 1.5], the factor on the resonance frequency"
            )
        dt = 1.0 / rate
        va = VoltageAmplifier.from_params(params, dt)
        ca = ChargeAmplifier.from_params(params, dt) if drive == "charge" else ChargeAmplifier()
        s = CapacitiveSensor.from_params(params, dt, "x")
        return InstrumentConfig(
            axis=axis_model_from_params(params, drive),
            rate_hz=rate,
            coupling=Coupling.from_params(params),
            perturb=perturb,
            amp_gain=va.gain,
            amp_rail_V=va.rail_V,
            amp_bandwidth_hz=va.bandwidth_hz,
            charge_C_p=ca.C_p,
            charge_C_s=ca.C_s,
            charge_f_c_hz=ca.f_c_hz,
            charge_rail_V=ca.rail_V,
            hysteresis=hysteresis_from_params(params),
            sensor_gain=s.gain,
            sensor_bandwidth_hz=s.bandwidth_hz,
            sensor_noise_m_per_rtHz=s.noise_m_per_rtHz,
            sensor_seed=s.seed,
            params=dict(params),
            inject=injection.values_of(params),
        )

    @staticmethod
    def load(path: str, perturb: float = 1.0, inject: dict | None = None) -> "InstrumentConfig":
        return InstrumentConfig.from_params(load_params(resolve_config(path)), perturb, inject)

    def is_linear(self) -> bool:
        """No hysteresis: the chain is linear as long as no rail is reached."""
        return self.hysteresis is None


def tube_zoh(cfg: InstrumentConfig, tube: TwoAxisTube | None = None) -> StateSpace:
    """The tube's exact ZOH model at the loop rate (``tube``: another tube than the config's, e.g.
    a drifting resonance's), with the modal blocks of A kept exactly decoupled."""
    d = zoh((tube or cfg.tube()).state_space(), cfg.dt)
    A = d.A.copy()
    off = max(np.abs(A[:2, 2:]).max(), np.abs(A[2:, :2]).max())
    if off > 1e-12 * np.abs(A).max():
        raise AssertionError("the unrolled step needs a block-diagonal modal A")
    A[:2, 2:] = 0.0
    A[2:, :2] = 0.0
    return StateSpace(A, d.B, d.C, d.D, d.dt)


def modal_zoh(cfg: InstrumentConfig, tube: TwoAxisTube) -> StateSpace:
    """The exact ZOH model of :func:`tube_zoh` by each mode's eigenvalues, ``A_d = V e^(L dt)
    V^-1``, ``B_d = V (e^(L dt) - 1) L^-1 V^-1 B`` on each 2 x 2 block: the same model to
    round-off (tested), in ~50 us instead of a 6 x 6 expm's milliseconds, for a tube retuned while
    it runs (a drifting resonance)."""
    c = tube.state_space()
    dt = cfg.dt
    if np.any(c.A[:2, 2:]) or np.any(c.A[2:, :2]):
        raise AssertionError("the unrolled step needs a block-diagonal modal A")
    A, B = np.zeros_like(c.A), np.zeros_like(c.B)
    for s in (slice(0, 2), slice(2, 4)):
        lam, V = np.linalg.eig(c.A[s, s])
        Vi = np.linalg.inv(V)
        e = np.exp(lam * dt)
        A[s, s] = ((V * e) @ Vi).real
        B[s, :] = ((V * ((e - 1.0) / lam)) @ (Vi @ c.B[s, :])).real
    return StateSpace(A, B, c.C.copy(), c.D.copy(), dt)


class Instrument:
    """One sample in, one sample out: ``step(x_plus, y_plus) -> (V_x-, V_y-, d_x, d_y)`` in V, V,
    m, m.

    ``injectable``: step through an :class:`~piezo_scanner.instrument.injection.Injection` even
    while every injection is off (the plant node: its ``inject.*`` may be set while it runs);
    otherwise only when the config injects something. ``lost``: the last sample's measurement is
    lost on its way (``inject.dropout_rate``)."""

    def __init__(self, cfg: InstrumentConfig, injectable: bool = False):
        self.cfg = cfg
        self.injectable = injectable or cfg.injecting
        self.tube_d: StateSpace = tube_zoh(cfg)
        self._set_tube(self.tube_d)
        dt = cfg.dt
        self.amps = [
            VoltageAmplifier(cfg.amp_gain, cfg.amp_rail_V, cfg.amp_bandwidth_hz, dt)
            for _ in range(2)
        ]
        self.qamps = [
            ChargeAmplifier(
                cfg.charge_C_p, cfg.charge_C_s, cfg.charge_f_c_hz, cfg.charge_rail_V, dt
            )
            for _ in range(2)
        ]
        h = cfg.hysteresis
        self.hyst = [h.fresh() for _ in range(2)] if h else None
        self.sensors = [
            CapacitiveSensor(
                cfg.sensor_gain,
                cfg.sensor_bandwidth_hz,
                cfg.sensor_noise_m_per_rtHz,
                cfg.sensor_seed + i,
                dt,
            )
            for i in range(2)
        ]
        self.charge = cfg.drive == "charge"
        self.injection: injection.Injection | None = None
        if self.injectable:
            self.step = self._step_injected  # (the plain step stays free of any test)
        self.reset()

    def _set_tube(self, d: StateSpace) -> None:
        A, B, C, D = d.A, d.B, d.C, d.D
        # flattened coefficient tuples for the unrolled step
        self._A = tuple(map(float, A.ravel()))
        self._B = tuple(map(float, B.ravel()))
        self._C = tuple(map(float, C.ravel()))
        self._D = tuple(map(float, D.ravel()))

    def retune(self, alpha: float, coupling_scale: float) -> None:
        """The tube with the added mass ``alpha`` (:meth:`AxisModel.with_added_mass`) and its
        cross-coupling terms times ``coupling_scale``, from the next sample on; the state stays."""
        cfg = self.cfg
        axis = cfg.axis if alpha == 1.0 else cfg.axis.with_added_mass(alpha)
        c = cfg.coupling
        if coupling_scale != 1.0:
            c = dataclasses.replace(
                c,
                mode_split=c.mode_split * coupling_scale,
                skew_x_rad=c.skew_x_rad * coupling_scale,
                skew_y_rad=c.skew_y_rad * coupling_scale,
                actuation_skew=c.actuation_skew * coupling_scale,
            )
        self.tube_d = modal_zoh(cfg, TwoAxisTube(axis, c))
        self._set_tube(self.tube_d)

    def _step_injected(self, x_plus: float, y_plus: float) -> tuple[float, float, float, float]:
        inj = self.injection
        if inj.idle:
            self.lost = False
            return Instrument.step(self, x_plus, y_plus)
        k = self.sample
        tube = inj.tube(k)
        if tube is not None:
            self.retune(*tube)
        if not inj.active:
            self.lost = False
            return Instrument.step(self, x_plus, y_plus)
        x_plus, y_plus = inj.command(x_plus, y_plus)
        vx, vy, dx, dy = Instrument.step(self, x_plus, y_plus)
        self.lost = inj.lost(k)
        return inj.measure(k, vx, vy, dx, dy)

    def reset(self) -> None:
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.sample = 0
        self.rejected_inputs = 0
        self._last = (0.0, 0.0)
        self._h = [0.0, 0.0]
        self.u_eff = (0.0, 0.0)
        self.lost = False
        if self.injectable:
            if self.injection is not None and self.injection._tube_now not in (
                None,
                (self.cfg.perturb, 1.0),
            ):
                self.tube_d = tube_zoh(self.cfg)
                self._set_tube(self.tube_d)
            self.injection = injection.Injection(self.cfg.inject, self.cfg.dt, self.cfg.perturb)
        for part in (*self.amps, *self.qamps, *self.sensors, *(self.hyst or ())):
            part.reset()

    @property
    def saturated_samples(self) -> int:
        parts = self.qamps if self.charge else self.amps
        return sum(p.saturated_samples for p in parts)

    def _drive(self, i: int, cmd: float) -> float:
        """The input of the linear tube on axis i for the command of this sample."""
        if self.charge:
            qa = self.qamps[i]
            q = qa.step(cmd, self._h[i])
            h = self.hyst[i].step(qa.v_load) if self.hyst else 0.0
            qa.advance(q, cmd, h)
            self._h[i] = h
            return q
        v = self.amps[i].step(cmd)
        if self.hyst:
            v += self.hyst[i].step(v)
        return v

    def step(self, x_plus: float, y_plus: float) -> tuple[float, float, float, float]:
        if not (math.isfinite(x_plus) and math.isfinite(y_plus)):
            self.rejected_inputs += 1
            x_plus, y_plus = self._last
        else:
            self._last = (x_plus, y_plus)
        u0 = self._drive(0, x_plus)
        u1 = self._drive(1, y_plus)
        self.u_eff = (u0, u1)
        x0, x1, x2, x3 = self.x
        C, D, A, B = self._C, self._D, self._A, self._B
        vx = C[0] * x0 + C[1] * x1 + C[2] * x2 + C[3] * x3 + D[0] * u0 + D[1] * u1
        vy = C[4] * x0 + C[5] * x1 + C[6] * x2 + C[7] * x3 + D[2] * u0 + D[3] * u1
        dx = C[8] * x0 + C[9] * x1 + C[10] * x2 + C[11] * x3 + D[4] * u0 + D[5] * u1
        dy = C[12] * x0 + C[13] * x1 + C[14] * x2 + C[15] * x3 + D[6] * u0 + D[7] * u1
        # the modes are decoupled: A is block diagonal
        self.x = [
            A[0] * x0 + A[1] * x1 + B[0] * u0 + B[1] * u1,
            A[4] * x0 + A[5] * x1 + B[2] * u0 + B[3] * u1,
            A[10] * x2 + A[11] * x3 + B[4] * u0 + B[5] * u1,
            A[14] * x2 + A[15] * x3 + B[6] * u0 + B[7] * u1,
        ]
        self.sample += 1
        return vx, vy, self.sensors[0].step(dx), self.sensors[1].step(dy)
