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


def plot_scan(path: str, t, d_x_m, desired_m, title: str) -> str:
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(t * 1e3, desired_m * 1e6, "k--", lw=1, label="desired")
    a1.plot(t * 1e3, d_x_m * 1e6, lw=1, label="d_x")
    a1.set_ylabel("displacement (um)")
    a1.legend(loc="upper right")
    a1.set_title(title)
    a2.plot(t * 1e3, (d_x_m - desired_m) * 1e9, lw=1)
    a2.set_ylabel("error (nm)")
    a2.set_xlabel("time (ms)")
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
