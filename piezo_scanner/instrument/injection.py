"""Injected imperfections of a real rig, stepped one sample at a time (pure, no rclpy).

The ``inject.*`` parameters of the plant (:data:`PARAMS`: description, range, run-time settable)
add to the instrument what a bench has and the model has not: sensor noise and quantization, a
delayed and band-limited measurement, lost measurements, a resonance that drifts during the scan,
an amplifier gain error, a sensor offset and drift, and more or less cross-coupling. Every one is
off by default, and an instrument with every injection off steps exactly as one without any.

:class:`Injection` is the stepper. The instrument
(:class:`piezo_scanner.instrument.instrument.Instrument`) calls it on every sample, in the offline
simulator and in the plant node alike, so both give the same samples bit for bit:

* ``command(x, y)``: the drive times ``1 + amp_gain_error`` (before the amplifier);
* ``tube(k)``: the added mass alpha(k) and the coupling scale the tube has at sample k, when they
  change (every ``alpha_update_samples`` samples while the resonance drifts): alpha(t) =
  perturb (1 + alpha_drift f(t)), f(t) = min(t / alpha_drift_s, 1) for a ramp, sin(2 pi t /
  alpha_drift_s) for a sine (thermal drift, a tip changed mid-frame: Figs. 9, 17's added mass
  made a function of time);
* ``measure(k, vx, vy, dx, dy)``: on the sensor's d: offset + drift t and white noise of
  ``noise_m_per_rtHz`` (on V: ``noise_V_per_rtHz``; sigma per sample = density sqrt(rate / 2), a
  one-sided PSD of density^2), then on all four channels a first-order lag of ``bandwidth_hz``,
  then d quantized to ``sensor_range_m / 2^quantization_bits`` (clipped to the range), then the
  whole measurement ``delay_samples`` samples late;
* ``lost(k)``: whether the measurement message of sample k is lost on its way (``dropout_rate``:
  the fraction of samples lost, in bursts of ``dropout_burst`` samples). The plant then does what it
  does when a message is lost: it sends the same measurement again after ``retransmit_s``
  (:class:`piezo_scanner.loop.lockstep.PlantSide`), so a lost measurement changes no sample,
  only the loop's timing and its counters.

The random streams (noise of each channel, the losses) are numpy generators seeded from
``inject.seed`` and drawn in blocks of 4096, so a scenario is deterministic under its seed.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from piezo_scanner.core.discretize import lag_pole
from piezo_scanner.core.errors import ConfigError
from piezo_scanner.core.node_param import NodeParam

PREFIX = "inject."
SHAPES = ("ramp", "sine")
BLOCK = 4096  # random draws per block of a stream


def key_of(p: NodeParam) -> str:
    """The parameter's name without ``inject.``."""
    return p.name[len(PREFIX) :]


def accepted(p: NodeParam) -> str:
    """What the parameter accepts, as a refusal says it."""
    if p.choices:
        return " | ".join(p.choices)
    kind = "an integer" if isinstance(p.default, int) else "a number"
    return f"{kind} in [{p.low:g}, {p.high:g}]"


PARAMS: tuple[NodeParam, ...] = (
    NodeParam(
        name="inject.seed",
        text="injection: seed of the injected noise and losses (each channel its own stream)",
        low=0,
        high=2**31 - 1,
        default=0,
    ),
    NodeParam(
        name="inject.noise_m_per_rtHz",
        text="injection: white noise added to d_x and d_y, m/sqrt(Hz) (one-sided PSD density^2)",
        low=0.0,
        high=1.0e-8,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.noise_V_per_rtHz",
        text="injection: white noise added to V_x- and V_y-, V/sqrt(Hz)",
        low=0.0,
        high=1.0e-2,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.quantization_bits",
        text="injection: d_x and d_y quantized to sensor_range_m / 2^bits and clipped to the "
        "range, bits (0: not quantized)",
        low=0,
        high=32,
        settable=True,
        default=0,
    ),
    NodeParam(
        name="inject.sensor_range_m",
        text="injection: the sensor's full range (from -range/2 to +range/2) that "
        "quantization_bits spread over, m",
        low=1.0e-7,
        high=1.0e-3,
        settable=True,
        default=2.0e-5,
    ),
    NodeParam(
        name="inject.delay_samples",
        text="injection: the whole measurement (V and d) this many samples late, samples",
        low=0,
        high=100,
        settable=True,
        default=0,
    ),
    NodeParam(
        name="inject.bandwidth_hz",
        text="injection: first-order lag of the measurement chain (V and d), Hz (0: none)",
        low=0.0,
        high=1.0e6,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.dropout_rate",
        text="injection: fraction of measurement messages lost on their way (resent after "
        "retransmit_s, as any lost message)",
        low=0.0,
        high=0.5,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.dropout_burst",
        text="injection: consecutive measurements each loss takes, samples",
        low=1,
        high=1000,
        settable=True,
        default=1,
    ),
    NodeParam(
        name="inject.alpha_drift",
        text="injection: drift of the resonance: alpha(t) = perturb (1 + alpha_drift f(t)), f of "
        "alpha_drift_shape (relative; -0.05: 5 % lower by the end of a ramp)",
        low=-0.2,
        high=0.2,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.alpha_drift_s",
        text="injection: the ramp's duration (then alpha stays) or the sine's period, s",
        low=1.0e-3,
        high=1.0e6,
        settable=True,
        default=0.25,
    ),
    NodeParam(
        name="inject.alpha_drift_shape",
        text="injection: f(t) of the drift: ramp min(t / alpha_drift_s, 1) | sine sin(2 pi t / "
        "alpha_drift_s)",
        choices=SHAPES,
        settable=True,
        default="ramp",
    ),
    NodeParam(
        name="inject.alpha_update_samples",
        text="injection: the drifting tube is recomputed (its exact ZOH model) every this many "
        "samples, samples",
        low=1,
        high=1_000_000,
        settable=True,
        default=400,
    ),
    NodeParam(
        name="inject.amp_gain_error",
        text="injection: relative error of the amplifier's gain: the drive times (1 + this)",
        low=-0.5,
        high=0.5,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.offset_m",
        text="injection: constant offset added to d_x and d_y, m",
        low=-1.0e-5,
        high=1.0e-5,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.drift_m_per_s",
        text="injection: drift added to d_x and d_y, m/s (t the sample's simulated time; at most "
        "0.6 mm over the longest scan, well inside the limits a controller checks)",
        low=-1.0e-6,
        high=1.0e-6,
        settable=True,
        default=0.0,
    ),
    NodeParam(
        name="inject.coupling_scale",
        text="injection: the cross-coupling's terms (coupling.mode_split, skew_x_rad, skew_y_rad, "
        "actuation_skew) times this (1: as configured, 0: none)",
        low=0.0,
        high=5.0,
        settable=True,
        default=1.0,
    ),
)
BY_NAME = {p.name: p for p in PARAMS}
DEFAULTS = {p.name: p.default for p in PARAMS}


def check(name: str, value):
    """``value`` of the parameter ``name`` checked (a ConfigError naming the key and its accepted
    range); the value in its type."""
    p = BY_NAME.get(name)
    if p is None:
        raise ConfigError(
            name,
            "not an injection",
            "one of " + ", ".join(key_of(q) for q in PARAMS) + " (inject.*)",
        )
    if p.choices:
        if value not in p.choices:
            raise ConfigError(name, repr(value), accepted(p))
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, f"not a number: {value!r}", accepted(p))
    if isinstance(p.default, int):
        if isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(name, f"not an integer: {value!r}", accepted(p))
            value = int(value)
    else:
        value = float(value)
    if not (math.isfinite(value) and p.low <= value <= p.high):
        raise ConfigError(name, f"out of range: {value!r}", accepted(p))
    return value


def values_of(params) -> dict:
    """Every ``inject.*`` value (defaults for those not given), checked."""
    out = dict(DEFAULTS)
    for k, v in params.items():
        if k.startswith(PREFIX):
            out[k] = check(k, v)
    return out


def is_off(values: dict) -> bool:
    """Whether ``values`` inject nothing (every parameter as its default, the seed aside)."""
    return all(values[k] == DEFAULTS[k] for k in DEFAULTS if k != "inject.seed")


class _Stream:
    """Standard normal (or uniform) draws of one seeded generator, in blocks."""

    def __init__(self, seed: int, stream: int, uniform: bool = False):
        self._rng = np.random.default_rng([seed, stream])
        self._uniform = uniform
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            r = self._rng
            self._buf = (r.random(BLOCK) if self._uniform else r.standard_normal(BLOCK)).tolist()
            self._i = 0
        x = self._buf[self._i]
        self._i += 1
        return x


class Injection:
    """The ``inject.*`` values and the state they act with (delay line, lags, random streams).

    ``values``: every ``inject.*`` parameter (:func:`values_of`); ``dt``: the sample time, s;
    ``perturb``: the added mass alpha the scan starts with. :meth:`set` changes one value while the
    loop runs, from the next sample on."""

    def __init__(self, values: dict, dt: float, perturb: float = 1.0):
        self.values = dict(values_of(values))
        self.dt, self.perturb = dt, perturb
        seed = self.values["inject.seed"]
        self._noise_d = [_Stream(seed, 0), _Stream(seed, 1)]
        self._noise_v = [_Stream(seed, 2), _Stream(seed, 3)]
        self._loss = _Stream(seed, 4, uniform=True)
        self._lag = [0.0, 0.0, 0.0, 0.0]
        self._line: deque | None = None
        self._burst_left = 0
        self._tube_now: tuple[float, float] | None = None  # (alpha, coupling scale) in force
        self.lost_samples: list[int] = []
        self._derive()

    @property
    def active(self) -> bool:
        return self._active

    def _set_idle(self) -> None:
        # nothing to do on a sample: every injection off and the tube as configured
        self.idle = not self._active and self._tube_now in (None, (self.perturb, 1.0))

    def set(self, name: str, value) -> None:
        """One ``inject.*`` value, checked (seed: fixed once the streams are drawn)."""
        value = check(name, value)
        if name == "inject.seed" and value != self.values[name]:
            raise ConfigError(name, "fixed while the loop runs", "the value it started with")
        self.values[name] = value
        self._derive()

    def _derive(self) -> None:
        v = self.values
        self._active = not is_off(v)
        self.gain = 1.0 + v["inject.amp_gain_error"]
        root = math.sqrt(0.5 / self.dt)
        self.sigma_d = v["inject.noise_m_per_rtHz"] * root
        self.sigma_v = v["inject.noise_V_per_rtHz"] * root
        self.a = lag_pole(v["inject.bandwidth_hz"], self.dt)
        bits = v["inject.quantization_bits"]
        self.half_range = 0.5 * v["inject.sensor_range_m"]
        self.lsb = v["inject.sensor_range_m"] / 2.0**bits if bits else 0.0
        self.delay = v["inject.delay_samples"]
        self.offset, self.drift = v["inject.offset_m"], v["inject.drift_m_per_s"]
        burst = v["inject.dropout_burst"]
        self.p_start = v["inject.dropout_rate"] / burst  # a loss of `burst` samples begins
        if self.delay and self._line is None:
            self._line = deque()
        self.alpha_drift = v["inject.alpha_drift"]
        self.coupling_scale = v["inject.coupling_scale"]
        self._set_idle()

    def command(self, x: float, y: float) -> tuple[float, float]:
        """The drive the amplifier gets for the command (x, y)."""
        g = self.gain
        return (x * g, y * g) if g != 1.0 else (x, y)

    def alpha(self, k: int) -> float:
        """alpha at sample k: perturb (1 + alpha_drift f(k dt))."""
        if not self.alpha_drift:
            return self.perturb
        v = self.values
        t = k * self.dt / v["inject.alpha_drift_s"]
        f = min(t, 1.0) if v["inject.alpha_drift_shape"] == "ramp" else math.sin(2 * math.pi * t)
        return self.perturb * (1.0 + self.alpha_drift * f)

    def tube(self, k: int) -> tuple[float, float] | None:
        """(alpha, coupling scale) the tube must have from sample k on, when they differ from
        those in force; None: as it is. The drift is sampled every ``alpha_update_samples``."""
        if self.alpha_drift:
            n = self.values["inject.alpha_update_samples"]
            if self._tube_now is not None and k % n:
                want = (self._tube_now[0], self.coupling_scale)
            else:
                want = (self.alpha(k), self.coupling_scale)
        else:
            want = (self.perturb, self.coupling_scale)
        if want == self._tube_now or (self._tube_now is None and want == (self.perturb, 1.0)):
            if self._tube_now is None:
                self._tube_now = want
            return None
        self._tube_now = want
        self._set_idle()
        return want

    def measure(
        self, k: int, vx: float, vy: float, dx: float, dy: float
    ) -> tuple[float, float, float, float]:
        """The measurement of sample k as the controller and the recorder get it."""
        if self.offset or self.drift:
            o = self.offset + self.drift * k * self.dt
            dx += o
            dy += o
        if self.sigma_d:
            dx += self.sigma_d * self._noise_d[0].next()
            dy += self.sigma_d * self._noise_d[1].next()
        if self.sigma_v:
            vx += self.sigma_v * self._noise_v[0].next()
            vy += self.sigma_v * self._noise_v[1].next()
        a = self.a
        if a:
            s, b = self._lag, 1.0 - a
            vx = s[0] = a * s[0] + b * vx
            vy = s[1] = a * s[1] + b * vy
            dx = s[2] = a * s[2] + b * dx
            dy = s[3] = a * s[3] + b * dy
        if self.lsb:
            q, h = self.lsb, self.half_range
            dx = min(max(round(dx / q) * q, -h), h)
            dy = min(max(round(dy / q) * q, -h), h)
        line = self._line
        if line is not None:
            line.append((vx, vy, dx, dy))
            n = self.delay
            while len(line) > n + 1:
                line.popleft()
            while len(line) < n + 1:
                # the first samples: the sensor read 0 before the loop began; a delay set or made
                # longer while the loop runs holds the oldest value it has
                line.appendleft((0.0, 0.0, 0.0, 0.0) if k < n else line[0])
            vx, vy, dx, dy = line[0]
        return vx, vy, dx, dy

    def lost(self, k: int) -> bool:
        """Whether the measurement message of sample k is lost (drawn once per sample while
        dropout_rate > 0)."""
        if self._burst_left:
            self._burst_left -= 1
        elif self.p_start and self._loss.next() < self.p_start:
            self._burst_left = self.values["inject.dropout_burst"] - 1
        else:
            return False
        self.lost_samples.append(k)
        return True


def parse_assignments(text: str) -> dict:
    """``KEY=VALUE,KEY=VALUE`` (``run --inject``; KEY with or without ``inject.``) as checked
    ``inject.*`` values; a ConfigError naming the key and its accepted range."""
    out = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        key, sep, raw = item.partition("=")
        key = key.strip()
        name = key if key.startswith(PREFIX) else PREFIX + key
        if not sep:
            raise ConfigError(
                "inject", f"{item!r} is not KEY=VALUE", "KEY=VALUE,... of the inject.* keys"
            )
        raw = raw.strip()
        p = BY_NAME.get(name)
        value: object = raw
        if p is not None and not p.choices:
            try:
                value = int(raw) if isinstance(p.default, int) else float(raw)
            except ValueError:
                try:
                    value = float(raw)
                except ValueError:
                    raise ConfigError(name, f"not a number: {raw!r}", accepted(p)) from None
        out[name] = check(name, value)
    return out
