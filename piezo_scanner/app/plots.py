"""PNG plots (matplotlib, headless): scans and hysteresis loops."""
from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path: str, dpi: int = 110) -> str:
    """Lay out, write the PNG (making its directory) and close the figure."""
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_scan(path: str, t, d_x_m, desired_m, title: str, settle_s: float = 0.0, metrics: dict | None = None) -> str:
    """d_x against the desired path (um), and the error (nm). The error panel is scaled to the samples after
    ``settle_s`` (the start transient is shaded and may run off the panel); the title gives the amplitude and,
    with ``metrics``, the RMS and peak tracking error."""
    t = np.asarray(t, float)
    d_x_m, desired_m = np.asarray(d_x_m, float), np.asarray(desired_m, float)
    err_nm = (d_x_m - desired_m) * 1e9
    amp_um = 0.5 * float(np.nanmax(desired_m) - np.nanmin(desired_m)) * 1e6 if np.isfinite(desired_m).any() else 0.0
    head = f"{title}\namplitude {amp_um:.3g} \u00b5m"
    tr = (metrics or {}).get("tracking")
    if tr and tr.get("rms_central80_pct") is not None:
        rms_nm = tr["rms_central80_pct"] / 100 * 2 * amp_um * 1e3
        head += (f", RMS error {tr['rms_central80_pct']:.4f} % ({rms_nm:.3g} nm, central 80 % of {tr['lines']} lines)"
                 f", peak {tr['peak_pct']:.3f} %")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(t * 1e3, desired_m * 1e6, "k--", lw=1, label="desired")
    a1.plot(t * 1e3, d_x_m * 1e6, lw=1, label="d_x")
    a1.set_ylabel("displacement (\u00b5m)")
    a1.legend(loc="upper right")
    a1.set_title(head, fontsize=9)
    a2.plot(t * 1e3, err_nm, lw=1)
    steady = (t >= settle_s) & np.isfinite(err_nm)
    if settle_s > 0 and t.size and settle_s < t[-1]:
        for ax in (a1, a2):
            ax.axvspan(t[0] * 1e3, settle_s * 1e3, color="0.85", lw=0, zorder=0)
        a2.text(t[0] * 1e3, 1.0, " start transient (not scored)", transform=a2.get_xaxis_transform(),
                va="top", fontsize=8, color="0.3")
    if steady.any():
        lo, hi = float(err_nm[steady].min()), float(err_nm[steady].max())
        pad = 0.1 * (hi - lo) or max(abs(hi), 1e-3)
        a2.set_ylim(lo - pad, hi + pad)
    a2.set_ylabel("error (nm)")
    a2.set_xlabel("time (ms)")
    a2.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_loops(path: str, loops: list[tuple[str, np.ndarray, np.ndarray, str]], title: str) -> str:
    """loops: (label, input, d_x in m, input unit)."""
    fig, axes = plt.subplots(1, len(loops), figsize=(4.5 * len(loops), 4.2))
    for ax, (label, u, d, unit) in zip(np.atleast_1d(axes), loops):
        ax.plot(u, d * 1e9, lw=1)
        ax.set_xlabel(f"drive ({unit})")
        ax.set_ylabel("d_x (nm)")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return save_figure(fig, path)
