"""Experiments built on the simulator: voltage against charge drive for hysteresis (Figs. 18-19)."""

from __future__ import annotations

import numpy as np

from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.spec import ScanSpec


def last_period(res, frequency_hz: float, rate_hz: float):
    P = int(round(rate_hz / frequency_hz))
    return res.u[-P:, 0], res.d[-P:, 0]


PERIODS = 4  # the periods of each sine run


def hysteresis_comparison(
    voltage_cfg: InstrumentConfig,
    charge_cfg: InstrumentConfig,
    amplitude_V: float = 32.0,
    frequency_hz: float = 40.0,
    low_frequency_hz: float = 0.5,
    controller: str = "pvpf",
    periods: int = PERIODS,
    runner=None,
    low_frequency: bool = True,
) -> dict:
    """Sine scans of the same displacement amplitude under voltage and charge drive (closed loop, as
    Figs. 18-19), and (``low_frequency``) one under charge drive below f_c. Returns the runs, their
    loops and the widths (%): ``width_pct`` the hysteresis itself (d_x against the linear
    instrument's), ``io_width_pct`` the loop of d_x against the drive as Fig. 18 plots it (the
    linear phase lag included).

    ``runner(cfg, spec) -> (RunResult, metrics)`` runs one scan (default: the offline simulator)."""
    runner = runner or simulate

    def run(cfg, amp, f):
        spec = ScanSpec(
            amplitude=amp,
            frequency_hz=f,
            duration_s=periods / f,
            waveform="sine",
            controller=controller,
        )
        return runner(cfg, spec)

    rv, mv = run(voltage_cfg, amplitude_V, frequency_hz)
    span_v = np.ptp(last_period(rv, frequency_hz, voltage_cfg.rate_hz)[1])
    # charge amplitude for the same displacement: start from the DC gains, then correct once on the
    # result
    q_amp = amplitude_V * voltage_cfg.axis.dc_gain_d() / charge_cfg.axis.dc_gain_d()
    for _ in range(2):
        rq, mq = run(charge_cfg, q_amp, frequency_hz)
        span_q = np.ptp(last_period(rq, frequency_hz, charge_cfg.rate_hz)[1])
        q_amp *= span_v / span_q
    out = {
        "voltage": {
            "amplitude": amplitude_V,
            "frequency_hz": frequency_hz,
            "width_pct": mv["hysteresis_width_pct"],
            "io_width_pct": mv["io_loop_width_pct"],
            "run": rv,
            "span_m": float(span_v),
        },
        "charge": {
            "amplitude": q_amp,
            "frequency_hz": frequency_hz,
            "width_pct": mq["hysteresis_width_pct"],
            "io_width_pct": mq["io_loop_width_pct"],
            "run": rq,
            "span_m": float(np.ptp(last_period(rq, frequency_hz, charge_cfg.rate_hz)[1])),
        },
    }
    if low_frequency:
        rl, ml = run(charge_cfg, q_amp, low_frequency_hz)
        out["charge_below_fc"] = {
            "amplitude": q_amp,
            "frequency_hz": low_frequency_hz,
            "width_pct": ml["hysteresis_width_pct"],
            "io_width_pct": ml["io_loop_width_pct"],
            "run": rl,
            "f_c_hz": charge_cfg.charge_f_c_hz,
        }
    return out
