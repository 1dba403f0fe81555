"""Capacitive displacement sensors (ADE 4810 in the paper): gain, first-order bandwidth, white
noise.

The sensor reads the tube's displacement (um, the unit of Table I's G_dv) and reports it in m.
``bandwidth_hz = 0`` is an ideal sensor; ``noise_m_per_rtHz = 0`` is noise-free. With noise the
samples are reproducible from ``seed``. The noise is white over the sampled band: its standard
deviation per sample is ``density * sqrt(rate / 2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.config import get_float
from piezo_scanner.core.discretize import lag_pole

UM = 1e-6  # m per um


@dataclass
class CapacitiveSensor:
    gain: float = 1.0  # dimensionless calibration factor
    bandwidth_hz: float = 0.0
    noise_m_per_rtHz: float = 0.0
    seed: int = 0
    dt: float = 5e-5

    def __post_init__(self):
        self._a = lag_pole(self.bandwidth_hz, self.dt)
        self._sigma = self.noise_m_per_rtHz * math.sqrt(0.5 / self.dt)
        self.reset()

    def reset(self) -> None:
        self._y = 0.0
        self._rng = np.random.default_rng(self.seed)
        self._buf = np.zeros(0)
        self._i = 0

    def _noise(self) -> float:
        if self._i >= self._buf.size:
            self._buf = self._rng.standard_normal(4096) * self._sigma
            self._i = 0
        n = float(self._buf[self._i])
        self._i += 1
        return n

    def step(self, d_um: float) -> float:
        """The reading (m) for the displacement d_um (um) of this sample."""
        y = self.gain * d_um * UM
        if self._a:
            y = self._y = self._a * self._y + (1.0 - self._a) * y
        if self._sigma:
            y += self._noise()
        return y

    def run(self, d_um: np.ndarray, noise: bool = True) -> np.ndarray:
        """The readings (m) of a whole array of displacements (um) from rest: the samples of
        repeated :meth:`step` (the lag by a filter, the noise in the same blocks of the same
        generator); without the noise when not ``noise``. Leaves the sensor as it is."""
        from scipy.signal import (
            lfilter,
        )  # here: scipy.signal takes 0.5 s to import, and the nodes never need it

        y = self.gain * np.asarray(d_um, float) * UM
        if self._a:
            y = lfilter([1.0 - self._a], [1.0, -self._a], y)
        if self._sigma and noise:
            rng = np.random.default_rng(self.seed)
            blocks = -(-len(y) // 4096)
            y = (
                y
                + np.concatenate([rng.standard_normal(4096) * self._sigma for _ in range(blocks)])[
                    : len(y)
                ]
            )
        return y

    NOISE_BLOCK = 4096  # the noise's samples drawn at a time

    def runner(self):
        """:meth:`run` carried over consecutive arrays: a function that gives the readings (m) of
        each next array of displacements (um), the lag's state and the noise generator going on
        from one array to the next (from rest). Arrays of whole NOISE_BLOCKs (but the last) give
        the samples of one :meth:`run` over them all, bit for bit."""
        from scipy.signal import lfilter

        a, sigma, gain = self._a, self._sigma, self.gain
        rng = np.random.default_rng(self.seed)
        zi = [np.zeros(1)]

        def run(d_um: np.ndarray) -> np.ndarray:
            y = gain * np.asarray(d_um, float) * UM
            if a:
                y, zi[0] = lfilter([1.0 - a], [1.0, -a], y, zi=zi[0])
            if sigma:
                blocks = -(-len(y) // self.NOISE_BLOCK)
                noise = [rng.standard_normal(self.NOISE_BLOCK) * sigma for _ in range(blocks)]
                y = y + np.concatenate(noise)[: len(y)]
            return y

        return run

    @staticmethod
    def from_params(params, dt: float, axis: str) -> "CapacitiveSensor":
        seed = params.get("sensor.seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            from piezo_scanner.core.errors import ConfigError

            raise ConfigError("sensor.seed", f"{seed!r}", "an integer >= 0")
        return CapacitiveSensor(
            gain=get_float(params, "sensor.gain", low=0.0, low_open=True, high=10.0),
            bandwidth_hz=get_float(params, "sensor.bandwidth_hz", low=0.0, high=1e7, unit="Hz"),
            noise_m_per_rtHz=get_float(
                params, "sensor.noise_m_per_rtHz", low=0.0, high=1e-6, unit="m/sqrt(Hz)"
            ),
            seed=seed + (0 if axis == "x" else 1),
            dt=dt,
        )
