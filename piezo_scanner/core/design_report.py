"""One PVPF, PPF or IRC design with its continuous and sampled-loop analysis: the data behind
`piezo-scanner design`. The closed-loop poles and the damping come from the state-space
interconnection of plant and controller (:mod:`piezo_scanner.core.closed_loop`), not from the
design formulas."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from piezo_scanner.core.closed_loop import LoopAnalysis, analyse
from piezo_scanner.core.controller import IRCLaw
from piezo_scanner.core.discretize import check_rate, discretize, zoh
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.irc import design_irc
from piezo_scanner.core.law import law_values
from piezo_scanner.core.plant import AxisModel
from piezo_scanner.core.pvpf import PVPFDesign, design


def _pairs(values: np.ndarray) -> list[list[float]]:
    order = np.lexsort((values.imag, values.real))
    return [[float(v.real), float(v.imag)] for v in np.asarray(values)[order]]


def _s_equivalent(z_poles: np.ndarray, dt: float) -> np.ndarray:
    """z-plane poles mapped back to the s-plane, s = ln(z)/T (rad/s), for reading against the
    design."""
    return np.log(z_poles.astype(complex)) / dt


def _loop_dict(a: LoopAnalysis, dt: float | None) -> dict:
    out = {
        "closed_loop_poles": _pairs(a.poles),
        "damping_db": {"vv": a.damping_vv.at_resonance_db, "dv": a.damping_dv.at_resonance_db},
        "damping_peak_to_peak_db": {
            "vv": a.damping_vv.peak_to_peak_db,
            "dv": a.damping_dv.peak_to_peak_db,
        },
        "stable": a.stable,
    }
    if dt:
        out["closed_loop_poles_s_equivalent"] = _pairs(_s_equivalent(a.poles, dt))
        out["max_pole_radius"] = float(np.max(np.abs(a.poles)))
    return out


def design_summary(
    plant: AxisModel,
    kind: str,
    poles: Sequence[complex] | None,
    rate_hz: float = 20000.0,
    method: str = "zoh",
    rate_name: str = "rate",
    law_params: dict | None = None,
) -> dict:
    """Design, closed-loop analysis (continuous; sampled with and without a one-sample delay) as
    a dict. ``poles``: PVPF and PPF; ``law_params``: IRC's law.* values (by name)."""
    rate_hz = check_rate(rate_hz, rate_name)
    if kind == "irc":
        return _irc_summary(plant, rate_hz, method, law_params or {})
    des: PVPFDesign = design(plant, kind, poles)
    cont = analyse(plant, plant.state_space(), des.state_space())
    discrete = _discrete(plant, des.state_space(), rate_hz, method)
    return {
        "drive": plant.drive,
        "controller_type": kind,
        "channels": list(plant.channel_names),
        "open_loop_poles": _pairs(plant.poles()),
        "requested_poles": _pairs(np.array(des.requested_poles)),
        "K": list(des.K),
        "two_xi1_omega1": des.two_xi1_omega1,
        "omega1_sq": des.omega1_sq,
        "gamma1": des.gamma1,
        "gamma2": des.gamma2,
        "two_xi_omega_c": des.two_xi_omega_c,
        "omega_c_sq": des.omega_c_sq,
        "xi": des.xi,
        "omega_c": des.omega_c,
        "controller": {"num": des.num.tolist(), "den": des.den.tolist()},
        **_loop_dict(cont, None),
        "discrete": discrete,
    }


def _irc_summary(plant: AxisModel, rate_hz: float, method: str, law_params: dict) -> dict:
    """:func:`design_summary` of IRC (:mod:`piezo_scanner.core.irc`)."""

    values = law_values(IRCLaw, {f"law.{k}": v for k, v in law_params.items()}, "irc")
    des = design_irc(plant, **values)
    cont = analyse(plant, plant.state_space(), des.state_space())
    return {
        "drive": plant.drive,
        "controller_type": "irc",
        "channels": list(plant.channel_names),
        "open_loop_poles": _pairs(plant.poles()),
        "G0": des.G0,
        "feedthrough_factor": des.feedthrough_factor,
        "D": des.D,
        "zero_rad_s": des.zero_rad_s,
        "gamma": des.gamma,
        "gain_given": values["gain_rad_s"] > 0,
        "design_damping_ratio": des.damping_ratio,
        "dc_gain_r_to_u": 1.0 / (1.0 - des.G0 / abs(des.D)),
        "controller": {"num": des.num.tolist(), "den": des.den.tolist()},
        **_loop_dict(cont, None),
        "discrete": _discrete(plant, des.state_space(), rate_hz, method),
    }


def _discrete(plant: AxisModel, ctrl_c, rate_hz: float, method: str) -> dict:
    """The sampled loop at ``rate_hz``: ZOH plant, the controller by ``method``, with and without
    a one-sample delay."""
    dt = 1.0 / rate_hz
    plant_d = zoh(plant.state_space(), dt)
    ctrl_d = discretize(ctrl_c, dt, method)
    samp = analyse(plant, plant_d, ctrl_d)
    samp_delay = analyse(plant, plant_d, ctrl_d, delay=True)
    return {
        "method": method,
        "rate_hz": rate_hz,
        **_loop_dict(samp, dt),
        "with_one_sample_delay": _loop_dict(samp_delay, dt),
        "controller": {
            "A": ctrl_d.A.tolist(),
            "B": ctrl_d.B.tolist(),
            "C": ctrl_d.C.tolist(),
            "D": ctrl_d.D.tolist(),
        },
    }


def _sampled_lines(s: dict) -> list[str]:
    """The lines of the sampled loop, shared by every design."""
    gy, gd = s["channels"]
    d = s["discrete"]
    dd = d["with_one_sample_delay"]

    def poles(ps):
        return ", ".join(f"{re:.1f}{im:+.1f}j" for re, im in ps)

    lines = [
        f"sampled loop: {d['method']} controller, ZOH plant, {d['rate_hz']:.0f} Hz",
        f"  no delay     stable={d['stable']}  max|z|={d['max_pole_radius']:.6f}  damping {gy}: "
        f"{d['damping_db']['vv']:.2f} dB  {gd}: {d['damping_db']['dv']:.2f} dB",
        f"  1-sample delay stable={dd['stable']}  max|z|={dd['max_pole_radius']:.6f}  damping "
        f"{gy}: {dd['damping_db']['vv']:.2f} dB  {gd}: {dd['damping_db']['dv']:.2f} dB",
        f"  poles as s = ln(z)/T (no delay)  {poles(d['closed_loop_poles_s_equivalent'])} rad/s",
    ]
    if not d["stable"] or not dd["stable"]:
        lines.append(
            f"WARNING: the sampled loop at {d['rate_hz']:.0f} Hz is UNSTABLE: raise --rate or ask "
            "for poles nearer the open-loop ones."
        )
    return lines


def format_irc(s: dict) -> str:
    """The readable text of an IRC design summary."""
    gy, gd = s["channels"]
    num, den = s["controller"]["num"], s["controller"]["den"]

    def poles(ps):
        return ", ".join(f"{re:.1f}{im:+.1f}j" for re, im in ps)

    gain = "law.gain_rad_s" if s["gain_given"] else "the largest damping ratio of the root locus"
    lines = [
        f"IRC design, {s['drive']} drive (feedback channel {gy}, displacement {gd})",
        f"  open-loop poles        {poles(s['open_loop_poles'])} rad/s",
        f"  {gy}(0) = {s['G0']:.5g}; feed-through D = -{s['feedthrough_factor']:g} x {gy}(0) = "
        f"{s['D']:.5g}; zeros of {gy} + D at +-j{s['zero_rad_s']:.1f} rad/s "
        f"({s['zero_rad_s'] / (2 * math.pi):.1f} Hz)",
        f"  integral gain Gamma    {s['gamma']:.5g} rad/s ({gain}; design damping ratio "
        f"{s['design_damping_ratio']:.4f})",
        f"  K(s) = {num[0]:.5g} / (s + {den[1]:.5g}) = Gamma / (s - Gamma D),  u = z + r; DC gain "
        f"r -> u {s['dc_gain_r_to_u']:.4g}",
        f"  closed-loop poles (interconnection)  {poles(s['closed_loop_poles'])} rad/s",
        f"  damping at the resonance   {gy}: {s['damping_db']['vv']:.2f} dB   {gd}: "
        f"{s['damping_db']['dv']:.2f} dB",
    ]
    return "\n".join(lines + _sampled_lines(s))


def format_summary(s: dict) -> str:
    """The readable text of a design summary."""
    if s["controller_type"] == "irc":
        return format_irc(s)
    gy, gd = s["channels"]
    num, den = s["controller"]["num"], s["controller"]["den"]

    def poles(ps):
        return ", ".join(f"{re:.1f}{im:+.1f}j" for re, im in ps)

    lines = [
        f"{s['controller_type'].upper()} design, {s['drive']} drive (feedback channel {gy}, "
        f"displacement {gd})",
        f"  open-loop poles        {poles(s['open_loop_poles'])} rad/s",
        f"  requested poles        {poles(s['requested_poles'])} rad/s",
        "  K1..K4 (eq. 28)        " + ", ".join(f"{k:.5g}" for k in s["K"]),
        f"  2 xi1 w1, w1^2 (33-34) {s['two_xi1_omega1']:.5g} rad/s, {s['omega1_sq']:.5g} rad^2/s^2",
        f"  Gamma1, Gamma2 (35-36) {s['gamma1']:.5g}, {s['gamma2']:.5g}",
        f"  2 xi wc, wc^2 (37-38)  {s['two_xi_omega_c']:.5g} rad/s, {s['omega_c_sq']:.5g} "
        f"rad^2/s^2  (xi = {s['xi']:.4f}, wc = {s['omega_c']:.1f} rad/s = "
        f"{s['omega_c'] / (2 * math.pi):.1f} Hz)",
        f"  K(s) = ({num[0]:.5g} s {'-' if num[1] < 0 else '+'} {abs(num[1]):.5g}) / "
        f"(s^2 + {den[1]:.5g} s + {den[2]:.5g}),  u = z + r",
        f"  closed-loop poles (interconnection)  {poles(s['closed_loop_poles'])} rad/s",
        f"  damping at the resonance   {gy}: {s['damping_db']['vv']:.2f} dB   {gd}: "
        f"{s['damping_db']['dv']:.2f} dB",
    ]
    return "\n".join(lines + _sampled_lines(s))


def refuse_unstable(s: dict, option: str) -> None:
    """A PiezoScannerError naming ``option`` when the closed loop of the design summary ``s`` is
    unstable: the continuous interconnection (a pole with real part >= 0 rad/s) or the sampled loop
    without delay, as the simulator and the graph run it (a pole with |z| >= 1). Both figures are in
    the message."""
    d = s["discrete"]
    if s["stable"] and d["stable"]:
        return

    re_max = max(p[0] for p in s["closed_loop_poles"])
    re_z = max(p[0] for p in d["closed_loop_poles_s_equivalent"])
    raise PiezoScannerError(
        f"parameter '{option}': the closed loop is unstable: its poles' max real part is "
        f"{re_max:+.6g} rad/s (continuous, {'stable' if s['stable'] else 'UNSTABLE'}) and max |z| "
        f"is {d['max_pole_radius']:.6f}, s = ln(z)/T with real part {re_z:+.6g} rad/s (sampled at "
        f"{d['rate_hz']:g} Hz, {'stable' if d['stable'] else 'UNSTABLE'}) (accepted: a design with "
        "every closed-loop pole's real part < 0 rad/s and |z| < 1, e.g. a smaller shift, poles "
        "nearer the open-loop ones or a higher rate; or --allow-unstable to go ahead anyway)"
    )
