"""One PVPF/PPF design with its continuous and sampled-loop analysis: the data behind
`piezo-scanner design`."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from piezo_scanner.core.closed_loop import LoopAnalysis, analyse
from piezo_scanner.core.discretize import check_rate, discretize, zoh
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
    poles: Sequence[complex],
    rate_hz: float = 20000.0,
    method: str = "zoh",
    rate_name: str = "rate",
) -> dict:
    """Design, closed-loop analysis (continuous; sampled with and without a one-sample delay) as
    a dict."""
    rate_hz = check_rate(rate_hz, rate_name)
    des: PVPFDesign = design(plant, kind, poles)
    dt = 1.0 / rate_hz
    cont = analyse(plant, plant.state_space(), des.state_space())
    plant_d = zoh(plant.state_space(), dt)
    ctrl_d = discretize(des.state_space(), dt, method)
    samp = analyse(plant, plant_d, ctrl_d)
    samp_delay = analyse(plant, plant_d, ctrl_d, delay=True)
    discrete = {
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


def format_summary(s: dict) -> str:
    """The readable text of a design summary."""
    gy, gd = s["channels"]
    num, den = s["controller"]["num"], s["controller"]["den"]
    d = s["discrete"]
    dd = d["with_one_sample_delay"]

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
    return "\n".join(lines)


def refuse_unstable(s: dict, option: str) -> None:
    """A PiezoScannerError naming ``option`` when the closed loop of the design summary ``s`` is
    unstable: the continuous interconnection (a pole with real part >= 0 rad/s) or the sampled loop
    without delay, as the simulator and the graph run it (a pole with |z| >= 1). Both figures are in
    the message."""
    d = s["discrete"]
    if s["stable"] and d["stable"]:
        return
    from piezo_scanner.core.errors import PiezoScannerError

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
