"""The offline simulator: the instrument, the controller and the raster generator in the sampled
loop.

One sample k of the loop, as the plant and controller nodes step it (:class:`ClosedLoop` runs their
lock-step sides, :mod:`piezo_scanner.instrument.lockstep`, offline):

    V[k], d[k] = instrument.step(u[k])   plant: amplifiers, hysteresis, tube, sensors
    u[k+1] = law.step(V[k], r[k+1])      the control law (:mod:`piezo_scanner.core.law`): for the
                                         built-in laws xc[k+1] = A xc[k] + B V[k] (eq. 13) and
                                         u[k+1] = C xc[k+1] + r[k+1] (eq. 12)

:func:`simulate` runs it over whole arrays. When the law has a linear form and the chain is linear
for the run (no rail reached and no hysteresis threshold crossed) the loop is an LTI system and is
computed by blocks (:mod:`piezo_scanner.core.lti`); otherwise the loop is stepped sample by sample.
Both give the same samples to round-off (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import numpy as np

from piezo_scanner.core.closed_loop import block_diag_ss, interconnect, series
from piezo_scanner.core.controller import MODES, LoopController, law_factory
from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import ConfigError, PiezoScannerError, not_a_file_text, refuse
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig, tube_zoh
from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.metrics_stream import metrics_of
from piezo_scanner.core.plant import StateSpace
from piezo_scanner.instrument.raster import ramp, shaped_triangle, sine, triangle
from piezo_scanner.instrument.sensors import UM

FEEDFORWARDS = ("none", "open-loop", "closed-loop")
WAVEFORMS = ("triangle", "sine", "sweep", "multisine")
EXCITATIONS = (
    "sweep",
    "multisine",
)  # frequency-response experiments (:mod:`piezo_scanner.instrument.excitation`)
FF_MODELS = ("sampled", "continuous", "fitted")


MAX_DURATION_S = 600.0  # the longest scan ScanSpec.check accepts by default, s


@dataclass
class ScanSpec:
    """What to run. Amplitudes in the drive's unit (V, or uC under charge drive)."""

    amplitude: float = 30.0
    frequency_hz: float = 40.0
    duration_s: float = 0.25
    waveform: str = "triangle"
    y_amplitude: float = 0.0  # slow y ramp, from -y_amplitude to +y_amplitude per frame
    frame_s: float | None = None  # y ramp period; default: the duration
    controller: str = "pvpf"  # off | pvpf | ppf | irc, or a law's class MODULE:CLASS, FILE.py:CLASS
    feedforward: str = "none"
    ff_model: str = "sampled"
    shift_rad_s: float = 2000.0
    perturb: float = 1.0
    # frequency-response experiments (waveform sweep | multisine): amplitude is then the peak drive
    band_low_hz: float = 100.0
    band_high_hz: float = 5000.0
    excite: str = "x"  # x | y | xy (xy: the multisine only, on alternate lines)
    period_samples: int = 8192  # the excitation's period; FRF lines every rate / period_samples Hz
    ff_fit_file: str = (
        ""  # ff_model 'fitted': JSON of `piezo-scanner identify` (its closed_loop_G_dx)
    )
    harmonics: int = (
        0  # feed-forward: odd harmonics in the finite sum of eq. (7); 0: all below Nyquist
    )
    # the law's parameters law.NAME, by NAME (those of controller.* are fields: shift_rad_s)
    law_params: dict = field(default_factory=dict)
    # the plant's inject.* values over the config's (instrument/injection.py)
    inject: dict = field(default_factory=dict)

    @property
    def is_excitation(self) -> bool:
        return self.waveform in EXCITATIONS

    def excitation(self, rate_hz: float):
        from piezo_scanner.instrument.excitation import Excitation

        return Excitation(
            self.waveform,
            float(self.amplitude),
            float(self.band_low_hz),
            float(self.band_high_hz),
            int(self.period_samples),
            self.excite,
            rate_hz,
        )

    def check(self, rate_hz: float, rail: float, max_duration_s: float = MAX_DURATION_S) -> None:
        for name, v in (("amplitude", self.amplitude), ("y_amplitude", self.y_amplitude)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 10 * rail):
                refuse(name, v, f"[0, {10 * rail:g}] in the drive's unit")
        if not (math.isfinite(self.frequency_hz) and 0 < self.frequency_hz <= rate_hz / 4):
            refuse("frequency", self.frequency_hz, f"(0, {rate_hz / 4:g}] Hz")
        per = rate_hz / self.frequency_hz
        if abs(per - round(per)) > 1e-9 * per:
            refuse(
                "frequency",
                self.frequency_hz,
                f"a frequency that divides the loop rate {rate_hz:g} Hz "
                "(an integer number of samples per period)",
            )
        if not (
            math.isfinite(self.duration_s)
            and 1.0 / self.frequency_hz <= self.duration_s <= max_duration_s
        ):
            refuse(
                "duration",
                self.duration_s,
                f"[{1.0 / self.frequency_hz:g}, {max_duration_s:g}] s: at least one period",
            )
        if self.frame_s is not None and not (math.isfinite(self.frame_s) and self.frame_s > 0):
            refuse("frame", self.frame_s, "a duration > 0 s")
        if self.waveform not in WAVEFORMS:
            refuse("waveform", self.waveform, " | ".join(WAVEFORMS))
        if not isinstance(self.controller, str) or (
            self.controller not in MODES and ":" not in self.controller
        ):
            refuse(
                "controller",
                self.controller,
                " | ".join(MODES) + ", or a law's class MODULE:CLASS / FILE.py:CLASS",
            )
        if self.controller not in ("off", "pvpf", "ppf"):  # irc or a law's class: its parameters
            from piezo_scanner.core.controller import law_class, values_of
            from piezo_scanner.core.law import law_values

            cls = law_class(self.controller)
            law_values(cls, values_of(cls, self.shift_rad_s, self.law_params), self.controller)
        elif self.law_params:
            name = next(iter(self.law_params))
            raise ConfigError(
                f"law.{name}",
                f"given with the controller {self.controller!r}, which has no law.* parameters",
                "law.* parameters with a law that has them (irc, or a law's class)",
            )
        if self.feedforward not in FEEDFORWARDS:
            refuse("feedforward", self.feedforward, " | ".join(FEEDFORWARDS))
        if not (
            isinstance(self.harmonics, int)
            and not isinstance(self.harmonics, bool)
            and self.harmonics >= 0
        ):
            refuse(
                "harmonics",
                self.harmonics,
                "a whole number >= 0 (0: every odd harmonic below Nyquist)",
            )
        if self.ff_model not in FF_MODELS:
            refuse("ff_model", self.ff_model, " | ".join(FF_MODELS))
        if self.feedforward == "closed-loop" and self.controller == "off":
            refuse(
                "feedforward",
                self.feedforward,
                "'closed-loop' needs a controller (pvpf, ppf, irc or a law's class)",
            )
        if self.feedforward != "none" and self.waveform != "triangle":
            refuse(
                "feedforward",
                self.feedforward,
                f"'none' with a {self.waveform}; shaping is for the triangle",
            )
        if self.ff_model == "fitted" and self.feedforward != "none" and not self.ff_fit_file:
            refuse(
                "ff_fit_file",
                self.ff_fit_file,
                "the JSON written by `piezo-scanner identify --json` of a "
                "closed-loop recording, with ff_model 'fitted'",
            )
        if self.is_excitation:
            if self.y_amplitude:
                refuse(
                    "y_amplitude",
                    self.y_amplitude,
                    f"0 with a {self.waveform}: the excitation drives both axes",
                )
            self.excitation(rate_hz).check()


class ClosedLoop:
    """The loop offline: the plant's and the controller's sides of the lock-step protocol
    (:class:`~piezo_scanner.instrument.lockstep.PlantSide`,
    :class:`~piezo_scanner.instrument.lockstep.ControllerSide`), the same objects the plant_emulator
    and pvpf_controller nodes step, exchanging their messages directly. One sample per :meth:`step`
    (the references given as they come), or a whole reference with :meth:`run`."""

    def __init__(
        self,
        cfg: InstrumentConfig,
        controller: str = "pvpf",
        shift_rad_s: float = 2000.0,
        law_params: dict | None = None,
    ):
        from piezo_scanner.instrument.lockstep import ControllerSide, PlantSide, limits_for

        self.cfg = cfg
        self.instrument = Instrument(cfg)
        self.controller = LoopController(law_factory(cfg, controller, shift_rad_s, law_params))
        self.design = self.controller.design
        limits = limits_for(cfg)
        self.plant = PlantSide(self.instrument, limits=limits)
        self.ctrl = ControllerSide(self.controller, limits=limits)
        self._k = 0
        self._t = 0.0  # simulated wall time, s (advanced where the graph would wait)

    def step(self, r_x: float, r_y: float) -> tuple[float, float, float, float, float, float]:
        """(u_x, u_y, V_x-, V_y-, d_x, d_y) of the next sample for the references r_x, r_y: the
        law's drive (u = z + r, eq. 12, for the built-in laws) and the plant's measurement, which
        the law steps with at the next sample (eq. 13)."""
        k, ctrl = self._k, self.ctrl
        ctrl.refs.add(k, (r_x,), (r_y,))
        t = self._t
        d = ctrl.start(now=t) if k == 0 else ctrl.resume(now=t)
        m = self.plant.on_drive(*d, now=t)
        if self.plant.lost_last:  # lost: the plant's retransmission delivers it
            t = self._t = t + 1.01 * self.plant.retransmit_s
            m = self.plant.poll(now=t)
        ctrl.on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4])  # waits for r[k + 1]: None
        self._k = k + 1
        return d[1], d[2], m[1], m[2], m[3], m[4]

    # reference samples handed to the controller's buffer at a time by :meth:`run`, as the
    # generator's blocks reach the node (the buffer drops the blocks behind the loop)
    REF_BLOCK = 4096

    def run(self, r: np.ndarray) -> np.ndarray:
        """(N, 6) rows of :meth:`step` for the reference r (N, 2), the whole scan.

        The scan's last sample is known from the start; its references reach the controller's
        buffer REF_BLOCK samples at a time, each block before the loop needs it.

        When a side refuses a message (a value beyond the physical limits: an unstable loop), the
        offline loop does what the graph does: the plant drives zero for the sample after its
        timeout (the row's drive is then 0), and the controller joins again at the next measurement
        it accepts. Time (s) is then simulated wall time, advanced by the plant's timeout at each
        such sample. A lost measurement (``inject.dropout_rate``) is sent again by the plant's
        retransmission, ``retransmit_s`` later, as in the graph."""
        n = len(r)
        k0 = self._k
        refs = self.ctrl.refs
        fed = min(n, self.REF_BLOCK)  # samples of r in the buffer so far
        refs.add(k0, r[:fed, 0], r[:fed, 1])
        refs.last_sample = k0 + n - 1  # (where the scan ends, whatever blocks are in)
        self.plant.on_reference(k0, n, True)
        out = np.full((n, 6), np.nan)
        plant, on_drive, on_measurement = self.plant, self.plant.on_drive, self.ctrl.on_measurement
        t = 0.0
        d = self.ctrl.start(now=t) if k0 == 0 else self.ctrl.resume(now=t)
        while not plant.finished:
            m = on_drive(*d, now=t) if d is not None else None
            if m is None:  # no drive, or one the plant refused: it drives zero after its timeout
                t += 1.01 * plant.timeout_s
                m = plant.on_timeout(now=t)
                if m is None:
                    break
                d = (m[0], 0.0, 0.0)
            if plant.lost_last:  # lost on its way: the plant sends it again after retransmit_s
                t += 1.01 * plant.retransmit_s
                m = plant.poll(now=t)
            out[m[0] - k0] = (d[1], d[2], m[1], m[2], m[3], m[4])
            if fed < n and m[0] + 1 - k0 >= fed:  # the next drive's reference: the next block
                end = min(n, fed + self.REF_BLOCK)
                refs.add(k0 + fed, r[fed:end, 0], r[fed:end, 1])
                fed = end
            d = on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4])
        self._k += n
        return out


@dataclass
class References:
    t: np.ndarray  # s
    r: np.ndarray  # (N, 2) reference drive, the drive's unit
    raw_x: np.ndarray  # the unshaped x waveform
    desired_dx_m: np.ndarray  # desired d_x, m
    path_dc_gain: float  # um per drive unit


def loop_law(cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None):
    """One axis's law of ``controller`` for ``cfg`` (designed), or None for 'off'."""
    make = law_factory(cfg, controller, shift_rad_s, law_params)
    return None if make is None else make()


def _axis_drive_model(cfg: InstrumentConfig) -> StateSpace:
    """The nominal single-axis model from the drive command: [y, d] (V, um), the voltage amplifier's
    gain included."""
    gain = cfg.amp_gain if cfg.drive == "voltage" else 1.0
    ss_c = cfg.axis.state_space()
    return StateSpace(ss_c.A, ss_c.B * gain, ss_c.C, ss_c.D * gain)


def path_models(cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None):
    """The nominal single-axis model of the path r_x -> d_x: (continuous response fn, sampled
    response fn, DC gain).

    The generator knows the model, not the emulated tube: no coupling, no perturbation. A law
    without a linear form has no response functions (None, None); its DC gain is that of the law
    stepped on the sampled model (:func:`stepped_path`). A law with a discrete form only has no
    continuous response (None).
    """
    ss_c = _axis_drive_model(cfg)
    law = loop_law(cfg, controller, shift_rad_s, law_params)
    if law is None:
        cont, samp = ss_c, zoh(ss_c, cfg.dt)
    elif law.linear_form() is None:
        return None, None, stepped_path(cfg, controller, shift_rad_s, law_params)[0]
    else:
        k_c = law.continuous_form()
        cont = interconnect(ss_c, k_c) if k_c is not None else None
        samp = interconnect(zoh(ss_c, cfg.dt), law.linear_form())

    def resp(sys):
        return None if sys is None else (lambda w: sys.freqresp(w)[:, 1, 0])

    ref = cont if cont is not None else samp
    dc = float(np.real(ref.freqresp(np.array([0.0]))[0, 1, 0]))
    return resp(cont), resp(samp), dc


SETTLE_MAX_S = 20.0  # the longest a stepped law's nominal loop may take to settle (stepped_path), s


def stepped_path(
    cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None
) -> tuple[float, float]:
    """(DC gain of r_x -> d_x in um per drive unit, settling time in s) of a law stepped on the
    nominal single-axis sampled model (no coupling, no rails, no hysteresis) for a unit step of the
    reference: the path the desired d_x scales with, for a law without a linear form.

    The response counts as settled once a block of 4096 samples stays within 1e-9 of its largest
    swing; the settling time is where it last leaves e^-5 of its largest deviation from its final
    value (five time constants of a decaying exponential)."""
    sys = zoh(_axis_drive_model(cfg), cfg.dt)
    A = tuple(map(float, sys.A.ravel()))
    B = tuple(map(float, sys.B.ravel()))
    Cy, Cd = tuple(map(float, sys.C[0])), tuple(map(float, sys.C[1]))
    Dy, Dd = float(sys.D[0, 0]), float(sys.D[1, 0])
    law = loop_law(cfg, controller, shift_rad_s, law_params)
    block, cap = 4096, int(SETTLE_MAX_S * cfg.rate_hz)
    out: list[float] = []
    x0 = x1 = 0.0
    u = law.start(1.0)
    while len(out) < cap:
        for _ in range(block):
            y = Cy[0] * x0 + Cy[1] * x1 + Dy * u
            out.append(Cd[0] * x0 + Cd[1] * x1 + Dd * u)
            x0, x1 = A[0] * x0 + A[1] * x1 + B[0] * u, A[2] * x0 + A[3] * x1 + B[1] * u
            u = law.step(y, 1.0)
        d = np.asarray(out)
        if not np.all(np.isfinite(d)):
            break
        last = d[-block:]
        swing = float(np.max(np.abs(d))) or 1.0
        if len(out) >= 2 * block and float(np.ptp(last)) <= 1e-9 * swing:
            final = float(last[-1])
            dev = np.abs(d - final)
            above = np.flatnonzero(dev > math.exp(-5.0) * dev.max()) if dev.max() > 0 else []
            settle = (int(above[-1]) + 1 if len(above) else 0) / cfg.rate_hz
            return final, settle
    raise PiezoScannerError(
        f"parameter 'law': {controller} on the nominal model (no rails, no hysteresis) does not "
        f"settle to a DC gain within {SETTLE_MAX_S:g} s of a step of the reference (accepted: a "
        "law under which the nominal loop is stable: the desired d_x scales with its DC gain)"
    )


def _memo_response(response):
    """``response(w)`` computed once per frequency vector: every block of a scan asks for the same
    harmonics (the same values, so blocks stay bit for bit the whole-run arrays)."""
    cache: dict[bytes, np.ndarray] = {}

    def memo(w):
        w = np.asarray(w, float)
        key = w.tobytes()
        got = cache.get(key)
        if got is None:
            got = cache[key] = np.asarray(response(w))
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return got

    return memo


class ReferenceGenerator:
    """The reference of a scan, sample by absolute index: any block [start, start + n) on demand.

    Values depend only on the sample index, so blocks and whole-run arrays agree bit for bit.
    """

    def __init__(self, cfg: InstrumentConfig, spec: ScanSpec):
        self.cfg, self.spec = cfg, spec
        self.wave = sine if spec.waveform == "sine" else triangle
        ff_ctrl = "off" if spec.feedforward == "open-loop" else spec.controller
        cont, samp, dc = path_models(cfg, ff_ctrl, spec.shift_rad_s, spec.law_params)
        if spec.feedforward == "none":
            _, _, dc = path_models(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
        self.model = samp if spec.ff_model == "sampled" else cont
        if spec.ff_model == "fitted" and spec.feedforward != "none":
            fitted = load_fitted_model(spec.ff_fit_file, cfg.dt)
            self.model, dc = fitted.response, fitted.dc_gain
        elif spec.feedforward != "none" and self.model is None:
            raise PiezoScannerError(
                f"parameter 'feedforward': {spec.feedforward!r} with the law {spec.controller} "
                f"needs its {'linear' if samp is None else 'continuous'} form, which it does not "
                "give (accepted: 'none', 'open-loop', or ff_model 'fitted'; 'closed-loop' with a "
                "law that has one: pvpf, ppf, irc)"
            )
        self.model = _memo_response(self.model) if self.model is not None else None
        self.dc = dc
        self.frame_s = spec.frame_s or spec.duration_s
        self.excitation = spec.excitation(cfg.rate_hz) if spec.is_excitation else None

    # a scan period of at most this many samples is computed once, as a table (at 20 kHz, a scan
    # of 0.4 Hz and faster)
    PERIOD_TABLE_MAX = 50_000

    def _shaped(self, start: int, n: int) -> np.ndarray:
        """The shaped input (7) of samples start .. start + n - 1. When a scan period is a whole
        number P of samples, sample k is computed at the time (k mod P) / rate: the sum of sines
        is periodic in P, and its phases stay small however long the scan runs. Its value depends
        on the sample alone, whatever the block: a period of up to PERIOD_TABLE_MAX samples is
        computed once and looked up (a block of the main job: 125 sines a sample otherwise)."""
        spec, cfg = self.spec, self.cfg
        k = np.arange(start, start + n)
        period = cfg.rate_hz / spec.frequency_hz
        whole = abs(period - round(period)) < 1e-9 * period
        if whole:
            k = k % int(round(period))

        def shaped(samples: np.ndarray) -> np.ndarray:
            return shaped_triangle(
                samples / cfg.rate_hz,
                spec.amplitude,
                spec.frequency_hz,
                self.model,
                self.dc,
                cfg.rate_hz / 2.0,
                spec.harmonics,
            )

        if not whole or round(period) > self.PERIOD_TABLE_MAX:
            return shaped(k)
        if self._table is None:
            self._table = shaped(np.arange(int(round(period))))
        return self._table[k]

    _table = None  # the shaped input over one period, when tabulated

    def block(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(r_x, r_y, raw x waveform, desired d_x in m) of samples start .. start + n - 1."""
        spec, cfg = self.spec, self.cfg
        t = np.arange(start, start + n) / cfg.rate_hz
        if self.excitation is not None:
            rx, ry = self.excitation.block(start, n)
            return rx, ry, rx, np.zeros(n)
        raw = self.wave(t, spec.amplitude, spec.frequency_hz)
        rx = raw if spec.feedforward == "none" else self._shaped(start, n)
        ry = ramp(t, spec.y_amplitude, self.frame_s)
        return rx, ry, raw, self.dc * raw * UM


def load_fitted_model(path: str, dt: float):
    """The closed-loop G_dx fitted by `piezo-scanner identify` (a JSON file), for the shaping of
    eq. (54)."""
    import json
    import os

    from piezo_scanner.core.rational import RationalZ

    if not path or not os.path.isfile(path):
        raise PiezoScannerError(
            not_a_file_text(
                path or "''",
                "ff_fit_file",
                "the JSON written by `piezo-scanner identify --json` of a closed-loop recording",
                ".json",
            )
        )
    with open(path, encoding="utf-8") as fh:
        try:
            doc = json.load(fh)
        except ValueError as exc:
            raise PiezoScannerError(
                f"parameter 'ff_fit_file': {path} is not JSON ({exc})"
            ) from None
    model = RationalZ.from_dict(doc.get("closed_loop_G_dx", doc) if isinstance(doc, dict) else {})
    if abs(model.dt - dt) > 1e-12 * dt:
        raise PiezoScannerError(
            f"parameter 'ff_fit_file': fitted at {1 / model.dt:g} Hz (accepted: a model "
            f"fitted at the loop rate {1 / dt:g} Hz)"
        )
    return model


def make_references(cfg: InstrumentConfig, spec: ScanSpec) -> References:
    n = int(round(spec.duration_s * cfg.rate_hz))
    gen = ReferenceGenerator(cfg, spec)
    rx, ry, raw, desired = gen.block(0, n)
    return References(np.arange(n) / cfg.rate_hz, np.column_stack([rx, ry]), raw, desired, gen.dc)


@dataclass
class RunResult:
    t: np.ndarray
    r: np.ndarray  # (N, 2)
    u: np.ndarray  # (N, 2) drive command
    V: np.ndarray  # (N, 2) V_x-, V_y-
    d: np.ndarray  # (N, 2) d_x, d_y, m
    desired_dx_m: np.ndarray
    raw_x: np.ndarray
    saturated_samples: int
    rejected_inputs: int
    method: str  # 'block' or 'stepped'
    meta: dict = field(default_factory=dict)


def run_stepped(cfg: InstrumentConfig, spec: ScanSpec, refs: References) -> RunResult:
    """The loop stepped sample by sample through the lock-step sides the nodes use
    (:class:`ClosedLoop`)."""
    loop = ClosedLoop(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
    out = loop.run(refs.r)
    ins = loop.instrument
    return RunResult(
        refs.t,
        refs.r,
        out[:, 0:2],
        out[:, 2:4],
        out[:, 4:6],
        refs.desired_dx_m,
        refs.raw_x,
        ins.saturated_samples,
        ins.rejected_inputs,
        "stepped",
    )


def linear_loop(
    cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None
) -> StateSpace | None:
    """r (2) -> [V_x, V_y, d_x(um), d_y(um), tube input u_eff (2), drive u (2)] of the linear chain
    (no rails, no hysteresis) closed by ``controller`` ('off': r is the drive); None for a law
    without a linear form."""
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
    law = loop_law(cfg, controller, shift_rad_s, law_params)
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


def _sensor_array(
    cfg: InstrumentConfig, d_um: np.ndarray, axis: int, noise: bool = True
) -> np.ndarray:
    """The capacitive sensor of axis ``axis`` (0: x, 1: y) over a whole array (the samples of
    stepping; without its noise when not ``noise``)."""
    from piezo_scanner.instrument.sensors import CapacitiveSensor

    return CapacitiveSensor(
        cfg.sensor_gain,
        cfg.sensor_bandwidth_hz,
        cfg.sensor_noise_m_per_rtHz,
        cfg.sensor_seed + axis,
        cfg.dt,
    ).run(d_um, noise)


def run_block(cfg: InstrumentConfig, spec: ScanSpec, refs: References) -> RunResult | None:
    """The loop as one LTI system; None when the run leaves the linear range (then it must be
    stepped)."""
    if cfg.injecting:  # injected imperfections (noise, delay, drift, ...): stepped
        return None
    sys = linear_loop(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
    if sys is None:  # a law without a linear form: stepped
        return None
    y = BlockSimulator(sys, 64).outputs(refs.r)  # (run's y, by chunks)
    u_eff, u = y[:, 4:6], y[:, 6:8]
    if not (np.all(np.isfinite(refs.r))):
        return None
    level = np.max(np.abs(u_eff)) if u_eff.size else 0.0
    if cfg.drive == "charge":
        level /= cfg.charge_C_p  # the compliance voltage q / C_p
    if level >= cfg.rail_V:
        return None
    # a play operator that starts at 0 stays at 0 while |v| <= its threshold
    if cfg.hysteresis is not None and level > cfg.hysteresis.linear_below_V:
        return None
    d = np.column_stack([_sensor_array(cfg, y[:, 2], 0), _sensor_array(cfg, y[:, 3], 1)])
    return RunResult(refs.t, refs.r, u, y[:, 0:2], d, refs.desired_dx_m, refs.raw_x, 0, 0, "block")


def linear_dx(cfg: InstrumentConfig, u: np.ndarray) -> np.ndarray:
    """d_x (m) of the linear instrument (amplifier without rails, no hysteresis, noise-free sensor)
    for the drive commands ``u`` (N, 2): the reference of ``hysteresis_width_pct``
    (:mod:`piezo_scanner.instrument.metrics`)."""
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
        from piezo_scanner.core.discretize import lag_pole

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


def excitation_summary(spec: ScanSpec, rate_hz: float) -> dict:
    ex = spec.excitation(rate_hz)
    return {
        "waveform": ex.kind,
        "excite": ex.excite,
        "amplitude": ex.amplitude,
        "band_hz": [ex.band_low_hz, ex.band_high_hz],
        "period_samples": ex.period_samples,
        "line_spacing_hz": ex.line_spacing_hz,
        "lines": int(len(ex.lines())),
    }


def settle_time_s(cfg: InstrumentConfig, spec: ScanSpec) -> float:
    """Five time constants of the slowest pole of the sampled loop (open loop: 5 / 30.1 s = 166 ms;
    a law without a linear form: the settling of :func:`stepped_path`); under charge drive with
    hysteresis, also five of the charge amplifier's leak, tau = 1 / (2 pi f_c) (400 ms at 2 Hz)."""
    sys = linear_loop(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
    if sys is None:
        settle = stepped_path(cfg, spec.controller, spec.shift_rad_s, spec.law_params)[1]
    else:
        poles = sys.poles()
        poles = poles[np.abs(poles) > 0]
        rate = -np.log(np.abs(poles)) * cfg.rate_hz  # decay rates, 1/s
        settle = float(5.0 / rate.min())
    extra = 0.0
    if cfg.drive == "charge":
        extra = 5.0 / (2 * math.pi * cfg.charge_f_c_hz) if cfg.hysteresis is not None else 0.0
    return max(settle, extra)


def simulate(cfg: InstrumentConfig, spec: ScanSpec, method: str = "auto") -> tuple[RunResult, dict]:
    """Run the scan; return the samples and the metrics of
    :mod:`piezo_scanner.instrument.metrics`."""
    spec.check(cfg.rate_hz, cfg.rail_V)
    if method not in ("auto", "stepped", "block"):
        raise PiezoScannerError(
            f"parameter 'method': {method!r} (accepted: auto | stepped | block)"
        )
    refs = make_references(cfg, spec)
    res = None
    if method in ("auto", "block"):
        res = run_block(cfg, spec, refs)
        if res is None and method == "block":
            raise PiezoScannerError(
                "parameter 'method': 'block' needs a law with a linear form and a run inside the "
                "linear range (no rail reached, no hysteresis threshold crossed)"
            )
    if res is None:
        res = run_stepped(cfg, spec, refs)
    settle = settle_time_s(cfg, spec)
    if spec.is_excitation:
        metrics = {
            "excitation": excitation_summary(spec, cfg.rate_hz),
            "saturated_samples": res.saturated_samples,
        }
    else:
        metrics = metrics_of(
            res.d[:, 0],
            res.desired_dx_m,
            res.u,
            cfg.rate_hz,
            spec.frequency_hz,
            settle,
            res.saturated_samples,
            spec.waveform,
            LinearDx(cfg),
        )
    metrics["rejected_inputs"] = res.rejected_inputs
    metrics["method"] = res.method
    metrics["samples"] = int(len(res.t))
    res.meta = {
        "spec": asdict(spec),
        "drive": cfg.drive,
        "rate_hz": cfg.rate_hz,
        "path_dc_gain_um": refs.path_dc_gain,
        "settle_s": settle,
    }
    return res, metrics
