"""What a run-time parameter change may do to a running loop: the drive a new reference needs, and
the retransmission timing (pure, no rclpy; the loop nodes' parameter callbacks call it).

The peak drive is that of the offline simulator's linear loop
(:func:`piezo_scanner.instrument.linear.linear_loop`: no rails, no hysteresis), ``u = z + r``:
the reference (the shaped input under feed-forward) plus the controller's share. :func:`peak_drive`
is the max |u| of a whole scan from rest, as :func:`simulate` gives it inside the linear range.
:func:`scan_change_refusal` bounds the drive after a change of ``scan.amplitude`` /
``scan.y_amplitude`` at a block boundary of a running scan:

* the periodic part (the x triangle or the excitation, ``y_amplitude`` 0) is simulated: the old
  reference long enough to reach its steady state, at the phase of the switch, then the new one for
  ``2 x settle + 2`` periods; the max |u| from the switch on, transient included;
* the slow y ramp adds at most ``|s(inf)| A_y + (4 A_y / frame) sum_j |s(j) - s(inf)| + |dA_y| max_j
  |s(j) - s(inf)|`` per axis, with s the loop's step response r_y -> u (its DC gain, the ramp's
  slope, and the jump a change of A_y makes at the switch): a bound for any such ramp;
* the same for the loop without the controller (``controller.enabled`` is switchable on the
  controller node: ``u = r``); the larger of the two.

The change is refused when that bound exceeds the rail of the drive command: ``rail_V / gain``
(voltage drive; a first-order amplifier bandwidth never raises the peak) or ``C_p x rail_V`` (charge
drive, uC: the compliance voltage ``q / C_p``). The hysteresis is outside the linear model: above
its thresholds the controller's share differs by the hysteresis's part of the measured voltage.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.linear import linear_loop
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import ScanSpec

# run-time bounds of the retransmission timing (docs/parameters.md says why)
# below: a scheduler slice of a busy machine already looks like a lost message
MIN_RETRANSMIT_S = 0.01
# below: a stall of tens of ms (page faults, a shared CPU) drives the tube with zero
MIN_TIMEOUT_S = 0.05
TIMEOUT_OVER_RETRANSMIT = 2.0  # a lost message is sent again at least once before the peer gives up
MAX_TIMEOUT_S = 3600.0
MAX_RETRANSMIT_S = 60.0


def command_rail(cfg) -> tuple[float, str, str]:
    """(the drive command at the rails, the command's unit, the rail's parameter)."""
    if cfg.drive == "charge":
        return cfg.charge_C_p * cfg.charge_rail_V, "uC", "charge_amplifier.rail_V"
    return cfg.amp_rail_V / cfg.amp_gain, "V", "voltage_amplifier.rail_V"


def _samples(cfg, spec) -> int:
    return int(round(spec.duration_s * cfg.rate_hz))


def _period(cfg, spec) -> int:
    """Samples per period of the periodic part of the reference (the x triangle or the
    excitation)."""
    if spec.is_excitation:
        return int(spec.period_samples)
    return int(round(cfg.rate_hz / spec.frequency_hz))


def _loop_u(cfg, controller: str, shift_rad_s: float, r: np.ndarray) -> np.ndarray:
    """The drive u (N, 2) of the linear loop from rest for the references r (N, 2)."""

    if controller == "off":
        return np.asarray(r, float)
    return BlockSimulator(linear_loop(cfg, controller, shift_rad_s), 64).run(r)[0][:, 6:8]


def peak_drive(cfg, spec, samples: int | None = None) -> float:
    """max |u| over both axes of the linear loop from rest, over the scan's first ``samples``
    (default: all): the reference of :class:`reference.ReferenceGenerator` plus the controller's
    share (spec.controller)."""

    n = _samples(cfg, spec) if samples is None else int(samples)
    rx, ry, _, _ = ReferenceGenerator(cfg, spec).block(0, n)
    u = _loop_u(cfg, spec.controller, spec.shift_rad_s, np.column_stack([rx, ry]))
    return float(np.max(np.abs(u))) if u.size else 0.0


def _y_step_terms(
    cfg, controller: str, shift_rad_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The step response s(j) of r_y -> (u_x, u_y): (s(inf), sum_j |s(j) - s(inf)|, max_j |s(j) -
    s(inf)|)."""
    if controller == "off":  # u = r
        return np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)

    sys = linear_loop(cfg, controller, shift_rad_s)
    settle = settle_time_s(cfg, ScanSpec(controller=controller, shift_rad_s=shift_rad_s))
    n = int(
        min(400_000, max(1000, math.ceil(6.0 * settle * cfg.rate_hz)))
    )  # 30 time constants: e^-30
    A, B, C, D = sys.A, sys.B[:, 1], sys.C[6:8], sys.D[6:8, 1]
    s_inf = D + C @ np.linalg.solve(np.eye(A.shape[0]) - A, B)
    x = np.zeros(A.shape[0])
    dev = np.empty((n, 2))
    for j in range(n):
        dev[j] = C @ x + D - s_inf
        x = A @ x + B
    dev = np.abs(dev)
    return s_inf, dev.sum(axis=0), dev.max(axis=0)


def _y_bound(cfg, old, new, controller: str) -> np.ndarray:
    """A bound of |u_x|, |u_y| from the slow y ramp after the switch: with u = s(inf) r + sum_j
    (s(j) - s(inf)) dr(k - j), |r| <= A_new, a slope of at most 4 max(A) per frame, and one jump of
    at most |A_new - A_old| at the switch (the ramp's value scales with the amplitude)."""
    a_new, a_old = abs(new.y_amplitude), abs(old.y_amplitude)
    if not (a_new or a_old):
        return np.zeros(2)
    s_inf, s1, smax = _y_step_terms(cfg, controller, new.shift_rad_s)
    frame = (new.frame_s or new.duration_s) * cfg.rate_hz
    slope = 4.0 * max(a_new, a_old) / frame
    return np.abs(s_inf) * a_new + slope * s1 + abs(a_new - a_old) * smax


def _switch_drive(cfg, old, new, switch_sample: int, controller: str) -> np.ndarray:
    """The drive u (N, 2) of the periodic part (y ramp left out) from the switch on: old reference
    until a sample at the switch's phase in steady state, the new one after it, for 2 x settle + 2
    periods."""

    o, w = (
        replace(old, y_amplitude=0.0, controller=controller),
        replace(new, y_amplitude=0.0, controller=controller),
    )
    period = _period(cfg, new)
    settle = int(math.ceil(settle_time_s(cfg, w) * cfg.rate_hz))
    if switch_sample <= 0:
        s = 0
    else:  # the same phase of the old reference, after its start transient
        phase = switch_sample % period
        s = phase + period * max(1, math.ceil((2 * settle - phase) / period))
    n_after = 2 * settle + 2 * period
    rx_o = ReferenceGenerator(cfg, o).block(0, s)[0] if s else np.zeros(0)
    g = ReferenceGenerator(cfg, w)
    rx_n, ry_n = g.block(s, n_after)[:2]  # ry_n: an excitation on y (excite y | xy); 0 for a scan
    ry_o = ReferenceGenerator(cfg, o).block(0, s)[1] if s else np.zeros(0)
    r = np.column_stack([np.concatenate([rx_o, rx_n]), np.concatenate([ry_o, ry_n])])
    return _loop_u(cfg, controller, new.shift_rad_s, r)[s:]


def scan_change_peak(cfg, old, new, switch_sample: int) -> tuple[float, str]:
    """A bound of the drive command's peak after ``old`` becomes ``new`` at ``switch_sample`` (a
    block boundary; 0: before the loop starts), and which loop gives it ('pvpf', 'ppf' or 'off')."""
    best, which = 0.0, "off"
    for controller in dict.fromkeys((new.controller, "off")):
        u = _switch_drive(cfg, old, new, switch_sample, controller)
        y = _y_bound(cfg, old, new, controller)
        peak = float(np.max(np.abs(u) + y[None, :])) if u.size else float(np.max(y))
        if peak > best:
            best, which = peak, controller
    return best, which


def scan_change_refusal(
    cfg, old, new, switch_sample: int, changed: dict | None = None
) -> str | None:
    """None if the drive stays within the rails after the change; else the reason, naming the
    parameters (``changed``: name -> new value; default: the amplitudes that differ), the peak and
    the rail."""
    peak, loop = scan_change_peak(cfg, old, new, switch_sample)
    rail, unit, rail_name = command_rail(cfg)
    if peak <= rail:
        return None
    if not changed:
        changed = {
            n: b
            for n, a, b in (
                ("scan.amplitude", old.amplitude, new.amplitude),
                ("scan.y_amplitude", old.y_amplitude, new.y_amplitude),
            )
            if a != b
        }
    values = ", ".join(
        f"{n} {v:g}" if isinstance(v, float) else f"{n} {v!r}" for n, v in changed.items()
    )
    share = "with the controller's share" if loop != "off" else "the reference alone"
    return (
        f"{values or 'the scan'} refused while the scan runs: the drive would peak at {peak:.4g} "
        f"{unit} ({share}, from the switch at sample {switch_sample} on), beyond the rail {rail:g} "
        f"{unit} ({rail_name}); accepted: a drive peak within +-{rail:g} {unit}"
    )


def timing_refusal(current: dict, changes: dict) -> str | None:
    """None if ``timeout_s`` and ``retransmit_s`` (current values updated by ``changes``) are within
    their run-time bounds; else the reason, naming the parameter and the range it accepts."""
    t = float(changes.get("timeout_s", current["timeout_s"]))
    r = float(changes.get("retransmit_s", current["retransmit_s"]))
    if "retransmit_s" in changes:
        hi = min(MAX_RETRANSMIT_S, t / TIMEOUT_OVER_RETRANSMIT)
        if not MIN_RETRANSMIT_S <= r <= hi:
            return (
                f"retransmit_s: {r:g} refused while the loop runs (accepted: "
                f"[{MIN_RETRANSMIT_S:g}, {hi:g}] s: at least {MIN_RETRANSMIT_S:g} s, and at most "
                f"timeout_s / {TIMEOUT_OVER_RETRANSMIT:g} with timeout_s {t:g} s)"
            )
    if "timeout_s" in changes:
        lo = max(MIN_TIMEOUT_S, TIMEOUT_OVER_RETRANSMIT * r)
        if not lo <= t <= MAX_TIMEOUT_S:
            return (
                f"timeout_s: {t:g} refused while the loop runs (accepted: [{lo:g}, "
                f"{MAX_TIMEOUT_S:g}] s: at least {MIN_TIMEOUT_S:g} s, and at least "
                f"{TIMEOUT_OVER_RETRANSMIT:g} x retransmit_s with retransmit_s {r:g} s)"
            )
    return None
