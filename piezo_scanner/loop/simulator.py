"""The offline simulator: the instrument, the controller and the raster generator in the sampled
loop.

One sample k of the loop, as the plant and controller nodes step it (:class:`ClosedLoop` runs their
lock-step sides, :mod:`piezo_scanner.loop.lockstep`, offline):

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

from dataclasses import asdict

import numpy as np

from piezo_scanner.core.controller import LoopController, law_factory
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.instrument.sensors import CapacitiveSensor
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.loop.lockstep import ControllerSide, PlantSide
from piezo_scanner.loop.run_record import RunResult
from piezo_scanner.loop.stepping import step_rows
from piezo_scanner.scan.metrics_stream import metrics_of
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.reference import References
from piezo_scanner.scan.spec import ScanSpec, excitation_summary


class ClosedLoop:
    """The loop offline: the plant's and the controller's sides of the lock-step protocol
    (:class:`~piezo_scanner.loop.lockstep.PlantSide`,
    :class:`~piezo_scanner.loop.lockstep.ControllerSide`), the same objects the plant_emulator
    and pvpf_controller nodes step, exchanging their messages directly. One sample per :meth:`step`
    (the references given as they come), or a whole reference with :meth:`run`."""

    def __init__(
        self,
        cfg: InstrumentConfig,
        controller: str = "pvpf",
        shift_rad_s: float = 2000.0,
        law_params: dict | None = None,
        laws=None,
    ):
        """The law of ``controller``, designed here, or ``laws``: the pair of that law a run's
        plan gives (:meth:`piezo_scanner.scan.plan.RunPlan.axis_laws`)."""

        self.cfg = cfg
        self.instrument = Instrument(cfg)
        if laws is None:
            laws = law_factory(cfg, controller, shift_rad_s, law_params)
        self.controller = LoopController(laws)
        self.design = self.controller.design
        limits = limits_for(cfg)
        self.plant = PlantSide(self.instrument, limits=limits)
        self.ctrl = ControllerSide(self.controller, limits=limits)
        self._k = 0
        self._t = 0.0  # simulated wall time, s (advanced where the graph would wait)

    @classmethod
    def of(cls, plan: RunPlan) -> ClosedLoop:
        """The loop of a run's plan, its laws copies of the plan's."""
        spec = plan.spec
        return cls(plan.cfg, spec.controller, spec.shift_rad_s, spec.law_params, plan.axis_laws())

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

        out = np.full((0, 6), np.nan)
        for _, out in step_rows(self, len(r), lambda a, m: (r[a : a + m, 0], r[a : a + m, 1])):
            pass  # (one chunk: the whole scan)
        return out


def run_stepped(
    cfg: InstrumentConfig, spec: ScanSpec, refs: References, plan: RunPlan | None = None
) -> RunResult:
    """The loop stepped sample by sample through the lock-step sides the nodes use
    (:class:`ClosedLoop`), its laws those of ``plan`` (None: designed here)."""
    loop = ClosedLoop.of(plan or RunPlan.build(cfg, spec))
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


def _sensor_array(
    cfg: InstrumentConfig, d_um: np.ndarray, axis: int, noise: bool = True
) -> np.ndarray:
    """The capacitive sensor of axis ``axis`` (0: x, 1: y) over a whole array (the samples of
    stepping; without its noise when not ``noise``)."""
    return sensor_of(cfg, axis).run(d_um, noise)


def sensor_of(cfg: InstrumentConfig, axis: int) -> CapacitiveSensor:
    """The capacitive sensor of axis ``axis`` (0: x, 1: y) of ``cfg``, its noise seeded per axis."""
    return CapacitiveSensor(
        cfg.sensor_gain,
        cfg.sensor_bandwidth_hz,
        cfg.sensor_noise_m_per_rtHz,
        cfg.sensor_seed + axis,
        cfg.dt,
    )


def run_block(
    cfg: InstrumentConfig, spec: ScanSpec, refs: References, plan: RunPlan | None = None
) -> RunResult | None:
    """The loop as one LTI system, the linear loop of ``plan`` (None: designed here); None when
    the run leaves the linear range (then it must be stepped)."""
    if cfg.injecting:  # injected imperfections (noise, delay, drift, ...): stepped
        return None
    sys = (plan or RunPlan.build(cfg, spec)).loop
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


def simulate(cfg: InstrumentConfig, spec: ScanSpec, method: str = "auto") -> tuple[RunResult, dict]:
    """Run the scan; return the samples and the metrics of
    :mod:`piezo_scanner.scan.metrics`."""
    spec.check(cfg.rate_hz, cfg.rail_V)
    if method not in ("auto", "stepped", "block"):
        raise PiezoScannerError(
            f"parameter 'method': {method!r} (accepted: auto | stepped | block)"
        )
    plan = RunPlan.build(cfg, spec)
    refs = plan.references()
    res = None
    if method in ("auto", "block"):
        res = run_block(cfg, spec, refs, plan)
        if res is None and method == "block":
            raise PiezoScannerError(
                "parameter 'method': 'block' needs a law with a linear form and a run inside the "
                "linear range (no rail reached, no hysteresis threshold crossed)"
            )
    if res is None:
        res = run_stepped(cfg, spec, refs, plan)
    settle = plan.settle_s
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
