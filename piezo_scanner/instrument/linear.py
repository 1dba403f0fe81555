"""The linear instrument and the linear loop: the chain without rails and hysteresis, closed by a
law's linear form, as one LTI system (:func:`linear_loop`), and d_x of the linear instrument for
any drive (:class:`LinearDx`, the reference of the hysteresis width).
"""

from __future__ import annotations

import numpy as np

from piezo_scanner.core.closed_loop import block_diag_ss, interconnect, series
from piezo_scanner.core.controller import law_factory
from piezo_scanner.core.discretize import lag_pole
from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.core.plant import StateSpace
from piezo_scanner.instrument.instrument import InstrumentConfig, tube_zoh
from piezo_scanner.instrument.sensors import UM


def loop_law(cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None):
    """One axis's law of ``controller`` for ``cfg`` (designed), or None for 'off'."""
    make = law_factory(cfg, controller, shift_rad_s, law_params)
    return None if make is None else make()


def linear_loop(
    cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None
) -> StateSpace | None:
    """:func:`closed_loop_of` the law of ``controller``, designed here ('off': r is the drive)."""
    return closed_loop_of(cfg, loop_law(cfg, controller, shift_rad_s, law_params))


def closed_loop_of(cfg: InstrumentConfig, law) -> StateSpace | None:
    """r (2) -> [V_x, V_y, d_x(um), d_y(um), tube input u_eff (2), drive u (2)] of the linear chain
    (no rails, no hysteresis) closed by the designed ``law`` on both axes (None: no law, r is the
    drive); None for a law without a linear form."""
    tube = tube_zoh(cfg)
    # the tube also reports its own inputs, to check rails and thresholds afterwards
    tube = StateSpace(
        tube.A,
        tube.B,
        np.vstack([tube.C, np.zeros((2, 4))]),
        np.vstack([tube.D, np.eye(2)]),
        tube.dt,
    )
    if cfg.drive == "voltage":
        from piezo_scanner.instrument.amplifiers import VoltageAmplifier

        amp = VoltageAmplifier(
            cfg.amp_gain, cfg.amp_rail_V, cfg.amp_bandwidth_hz, cfg.dt
        ).linear_model(2)
        plant = series(amp, tube)
    else:
        plant = tube  # no hysteresis: the charge amplifier delivers q = q_cmd exactly
    if law is None:
        n = plant.A.shape[0]
        return StateSpace(
            plant.A,
            plant.B,
            np.vstack([plant.C, np.zeros((2, n))]),
            np.vstack([plant.D, np.eye(2)]),
            cfg.dt,
        )
    kd = law.linear_form()
    if kd is None:
        return None
    return interconnect(plant, block_diag_ss(kd, kd), feedback=(0, 1))


def linear_dx(cfg: InstrumentConfig, u: np.ndarray) -> np.ndarray:
    """d_x (m) of the linear instrument (amplifier without rails, no hysteresis, noise-free sensor)
    for the drive commands ``u`` (N, 2): the reference of ``hysteresis_width_pct``
    (:mod:`piezo_scanner.scan.metrics`)."""
    u = np.asarray(u, float)
    if len(u) == 0:
        return np.zeros(0)
    lin = LinearDx(cfg)
    return np.concatenate([lin.feed(u), lin.flush()])


class LinearDx:
    """:func:`linear_dx` stepped along a run: ``feed(u)`` takes the next drives (m, 2) and returns
    the outputs of the whole groups of GROUP samples now complete; ``flush()`` returns the rest.
    Groups of a fixed length, each computed by the same block products, make the outputs the same
    however the drives are chunked. NaN drives count as 0."""

    GROUP = BlockSimulator.CHUNK_BLOCKS * 64

    def __init__(self, cfg: InstrumentConfig):

        self.sim = BlockSimulator(linear_loop(cfg, "off", 0.0), 64)
        self.x = np.zeros(self.sim.n)
        self.gain = cfg.sensor_gain
        self.a = lag_pole(cfg.sensor_bandwidth_hz, cfg.dt)  # the sensor's lag (0: none)
        self.zi = np.zeros(1)
        self._pending: list[np.ndarray] = []
        self._count = 0

    def feed(self, u: np.ndarray) -> np.ndarray:
        u = np.nan_to_num(np.asarray(u, float).reshape(-1, 2))
        self._pending.append(u)
        self._count += len(u)
        if self._count < self.GROUP:
            return np.zeros(0)
        u = np.concatenate(self._pending)
        whole = len(u) // self.GROUP * self.GROUP
        self._pending, self._count = [u[whole:]], len(u) - whole
        return np.concatenate(
            [self._group(u[i : i + self.GROUP]) for i in range(0, whole, self.GROUP)]
        )

    def flush(self) -> np.ndarray:
        u = np.concatenate(self._pending) if self._pending else np.zeros((0, 2))
        self._pending, self._count = [], 0
        return self._group(u) if len(u) else np.zeros(0)

    def _group(self, u: np.ndarray) -> np.ndarray:
        """d_x (m) of the drives ``u`` from the state so far (a whole number of blocks, or the
        run's last, shorter group), the state carried on."""
        d_um, self.x = self.sim.run_blocks(u, self.x, 2)
        y = self.gain * d_um * UM
        if self.a:
            from scipy.signal import lfilter

            y, self.zi = lfilter([1.0 - self.a], [1.0, -self.a], y, zi=self.zi)
        return y
