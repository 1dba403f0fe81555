"""The report's figures that are more than one plot call: the controller's Bode plot, the damping
(open against closed loop), the tracking panels and the open-loop scan (Figs. 6, 8-9, 12-13,
16-17 of the paper).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from piezo_scanner.core.closed_loop import interconnect
from piezo_scanner.core.controller import design_for
from piezo_scanner.instrument.instrument import InstrumentConfig


def new_figure(rows=1, cols=1, size=(10, 4)):
    """A figure of ``rows`` x ``cols`` axes, ``size`` in inches."""
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    return fig, axes


MARKS: list[str] = []  # the mark make_report puts on every figure it saves ([] for a full report)


def save_marked(fig, path: str) -> str:
    """The figure written at ``path`` with the report's marks (:data:`MARKS`) in its corner."""
    from piezo_scanner.app.plots import save_figure

    for text in MARKS:
        fig.text(0.995, 0.005, text, ha="right", va="bottom", fontsize=8, color="red")
    return save_figure(fig, path, dpi=100)


def last_periods(res, rate_hz: float, f_hz: float, k: int = 2):
    P = int(round(rate_hz / f_hz))
    s = slice(len(res.t) - k * P, len(res.t))
    return (res.t[s] - res.t[s][0]) * 1e3, res.d[s, 0] * 1e6, res.desired_dx_m[s] * 1e6


def rms_pct(m: dict) -> float:
    return float(m["tracking"]["rms_central80_pct"])


def controller_bode(path: str, cfg: InstrumentConfig, title: str) -> dict:
    des = design_for(cfg.axis, "pvpf", 2000.0)
    f = np.logspace(2, np.log10(5000), 400)
    K = des.state_space().freqresp(2 * np.pi * f)[:, 0, 0]
    fig, ax = new_figure(2, 1, (7, 5))
    ax[0, 0].semilogx(f, 20 * np.log10(np.abs(K)))
    ax[0, 0].set_ylabel("|K| (dB)")
    ax[1, 0].semilogx(f, np.degrees(np.angle(K)))
    ax[1, 0].set_ylabel("phase (deg)")
    ax[1, 0].set_xlabel("frequency (Hz)")
    ax[0, 0].set_title(
        f"{title}: K(s) = ({des.gamma1:.4g} s + {des.gamma2:.4g}) / (s^2 + "
        f"{des.two_xi_omega_c:.4g} s + {des.omega_c_sq:.4g})",
        fontsize=9,
    )
    for a in ax[:, 0]:
        a.grid(True, which="both", alpha=0.3)
    save_marked(fig, path)
    return {
        "gamma1": des.gamma1,
        "gamma2": des.gamma2,
        "two_xi_omega_c": des.two_xi_omega_c,
        "omega_c_sq": des.omega_c_sq,
    }


def damping_figure(path: str, cfg: InstrumentConfig, ol, cl, title: str) -> dict:
    """Model (Fig. 12/25) and measured (Figs. 13, 15 / 26, 27) open- and closed-loop FRFs;
    damping in dB."""
    plant = cfg.axis.state_space()
    des = design_for(cfg.axis, "pvpf", 2000.0)
    loop = interconnect(plant, des.state_space())
    f = np.logspace(2, np.log10(5000), 800)
    w = 2 * np.pi * f
    Hol, Hcl = plant.freqresp(w), loop.freqresp(w)
    fig, ax = new_figure(1, 3, (15, 4.2))
    out = {}
    for c, (name, row) in enumerate((("V", 0), ("d", 1))):
        model_db = 20 * np.log10(np.abs(Hol[:, row, 0]).max() / np.abs(Hcl[:, row, 0]).max())
        fo, ho, _ = ol.frf.term(2 * row, 0)
        fc, hc, _ = cl.frf.term(2 * row, 0)
        k = int(np.argmax(np.abs(ho)))
        at_res = 20 * np.log10(np.abs(ho[k]) / np.abs(hc[np.argmin(np.abs(fc - fo[k]))]))
        peak = 20 * np.log10(np.abs(ho).max() / np.abs(hc).max())
        out[name] = {
            "model_peak_db": float(model_db),
            "measured_at_resonance_db": float(at_res),
            "measured_peak_db": float(peak),
        }
        ax[0, c + 1].semilogx(fo, 20 * np.log10(np.abs(ho)), lw=1, label="open loop (measured)")
        ax[0, c + 1].semilogx(
            fc, 20 * np.log10(np.abs(hc)), "-.", lw=1, label="closed loop (measured)"
        )
        _, hxy, _ = cl.frf.term(2 * row + 1, 0)
        ax[0, c + 1].semilogx(
            fc, 20 * np.log10(np.abs(hxy)), ":", lw=1, label="closed loop, cross term y/x"
        )
        ax[0, c + 1].set_title(
            f"measured {'G_vv' if row == 0 else 'G_dv'}: {at_res:.1f} dB at the resonance",
            fontsize=9,
        )
        ax[0, c + 1].legend(fontsize=7)
    ax[0, 0].semilogx(f, 20 * np.log10(np.abs(Hol[:, 0, 0])), lw=1, label="open-loop model")
    ax[0, 0].semilogx(
        f, 20 * np.log10(np.abs(Hcl[:, 0, 0])), ":", lw=1.5, label="closed-loop model (24)"
    )
    ax[0, 0].set_title(f"model: {out['V']['model_peak_db']:.1f} dB damping", fontsize=9)
    ax[0, 0].legend(fontsize=7)
    for a in ax[0]:
        a.set_xlabel("frequency (Hz)")
        a.set_ylabel("magnitude (dB)")
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    save_marked(fig, path)
    return out


def tracking_figure(path: str, panels: list, title: str) -> None:
    fig, ax = new_figure(len(panels), 1, (9, 2.6 * len(panels)))
    for a, (label, res, cfg, m, f_hz) in zip(ax[:, 0], panels):
        t, d, desired = last_periods(res, cfg.rate_hz, f_hz)
        a.plot(t, desired, "k--", lw=1, label="desired")
        a.plot(t, d, lw=1, label="d_x")
        a.set_ylabel("d_x (um)")
        a.set_title(
            f"{label}: RMS error {rms_pct(m):.3f} % of range, "
            f"h21 {m['harmonics_db']['h21']:+.1f} dB",
            fontsize=9,
        )
        a.legend(fontsize=7, loc="upper right")
    ax[-1, 0].set_xlabel("time (ms, last two periods)")
    fig.suptitle(title)
    save_marked(fig, path)


def open_loop_figure(path: str, panel) -> float:
    """Figs. 6-7: d_x (corrugated) and d_y (the cross-coupling) for the x triangle; returns
    ptp(d_y)/ptp(d_x) in %."""
    label, res, cfg, m, f_hz = panel
    t, d, desired = last_periods(res, cfg.rate_hz, f_hz)
    dy = res.d[-len(t) :, 1] * 1e6
    fig, ax = new_figure(2, 1, (9, 5.2))
    ax[0, 0].plot(t, desired, "k--", lw=1, label="desired")
    ax[0, 0].plot(t, d, lw=1, label="d_x")
    ax[0, 0].set_title(
        f"Fig. 6: d_x, {label}: RMS error {rms_pct(m):.2f} % of range, h21 "
        f"{m['harmonics_db']['h21']:+.1f} dB",
        fontsize=9,
    )
    ax[0, 0].legend(fontsize=7, loc="upper right")
    ax[1, 0].plot(t, dy * 1e3, lw=1, color="C2")
    pct = float(100 * np.ptp(dy) / np.ptp(d))
    ax[1, 0].set_title(f"Fig. 7: d_y (y+ earthed): peak-to-peak {pct:.2f} % of d_x's", fontsize=9)
    ax[0, 0].set_ylabel("d_x (um)")
    ax[1, 0].set_ylabel("d_y (nm)")
    ax[1, 0].set_xlabel("time (ms, last two periods)")
    fig.suptitle("open loop: corrugations from the resonance (Figs. 6-7)")
    save_marked(fig, path)
    return pct
