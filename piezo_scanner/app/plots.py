"""PNG plots (matplotlib, headless): scans, hysteresis loops, FRFs with their fits, recordings."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from piezo_scanner.core.errors import PiezoScannerError  # noqa: E402


def save_figure(fig, path: str, dpi: int = 110) -> str:
    """Lay out, write the PNG (making its directory) and close the figure."""
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_scan(
    path: str, t, d_x_m, desired_m, title: str, settle_s: float = 0.0, metrics: dict | None = None
) -> str:
    """d_x against the desired path (um), and the error (nm). The error panel is scaled to the
    samples after ``settle_s`` (the start transient is shaded and may run off the panel); the title
    gives the amplitude and, with ``metrics``, the RMS and peak tracking error."""
    t = np.asarray(t, float)
    d_x_m, desired_m = np.asarray(d_x_m, float), np.asarray(desired_m, float)
    err_nm = (d_x_m - desired_m) * 1e9
    amp_um = (
        0.5 * float(np.nanmax(desired_m) - np.nanmin(desired_m)) * 1e6
        if np.isfinite(desired_m).any()
        else 0.0
    )
    head = f"{title}\namplitude {amp_um:.3g} \u00b5m"
    tr = (metrics or {}).get("tracking")
    if tr and tr.get("rms_central80_pct") is not None:
        rms_nm = tr["rms_central80_pct"] / 100 * 2 * amp_um * 1e3
        head += (
            f", RMS error {tr['rms_central80_pct']:.4f} % ({rms_nm:.3g} nm, central 80 % of "
            f"{tr['lines']} lines), peak {tr['peak_pct']:.3f} %"
        )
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
        a2.text(
            t[0] * 1e3,
            1.0,
            " start transient (not scored)",
            transform=a2.get_xaxis_transform(),
            va="top",
            fontsize=8,
            color="0.3",
        )
    if steady.any():
        lo, hi = float(err_nm[steady].min()), float(err_nm[steady].max())
        pad = 0.1 * (hi - lo) or max(abs(hi), 1e-3)
        a2.set_ylim(lo - pad, hi + pad)
    a2.set_ylabel("error (nm)")
    a2.set_xlabel("time (ms)")
    a2.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_envelope(
    path: str, env: dict, title: str, settle_s: float = 0.0, metrics: dict | None = None
) -> str:
    """A scan too long to plot sample by sample: the band between the min and the max of d_x and of
    the desired path (um), and of the error (nm), per bin of ``env['step']`` samples
    (run_record.Envelope); the title as :func:`plot_scan`'s."""
    t, lo, hi = (np.asarray(env[k], float) for k in ("t", "lo", "hi"))
    amp_um = 0.5 * float(np.nanmax(hi[:, 1]) - np.nanmin(lo[:, 1])) * 1e6 if t.size else 0.0
    head = f"{title}\namplitude {amp_um:.3g} \u00b5m, min-max per {env['step']} samples"
    tr = (metrics or {}).get("tracking")
    if tr and tr.get("rms_central80_pct") is not None:
        head += (
            f", RMS error {tr['rms_central80_pct']:.4f} % (central 80 % of {tr['lines']} lines), "
            f"peak {tr['peak_pct']:.3f} %"
        )
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.fill_between(t, lo[:, 1] * 1e6, hi[:, 1] * 1e6, color="0.6", lw=0, label="desired")
    a1.fill_between(t, lo[:, 0] * 1e6, hi[:, 0] * 1e6, alpha=0.5, lw=0, label="d_x")
    a1.set_ylabel("displacement (\u00b5m)")
    a1.legend(loc="upper right")
    a1.set_title(head, fontsize=9)
    a2.fill_between(t, lo[:, 2] * 1e9, hi[:, 2] * 1e9, lw=0)
    steady = t >= settle_s
    if steady.any():
        lo_e, hi_e = float(lo[steady, 2].min() * 1e9), float(hi[steady, 2].max() * 1e9)
        pad = 0.1 * (hi_e - lo_e) or max(abs(hi_e), 1e-3)
        a2.set_ylim(lo_e - pad, hi_e + pad)
    if 0 < settle_s < (t[-1] if t.size else 0):
        for ax in (a1, a2):
            ax.axvspan(0.0, settle_s, color="0.85", lw=0, zorder=0)
    a2.set_ylabel("error (nm)")
    a2.set_xlabel("time (s)")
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


def plot_frf(ident, path: str, title: str = "") -> str:
    """Figs. 4-5 (22-23): the measured FRFs (direct and cross) with the fitted models."""
    frf = ident.frf
    fitted = {}  # axis -> (f, the fitted model's response): once per axis, for both rows
    for i in (0, 1):
        fit = ident.fits.get("xy"[i])
        if fit is not None:
            f = frf.term(i, i)[0]
            fitted[i] = (f, fit.response(2 * np.pi * f, ident.dt), fit.method.split(":")[0])
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    names = ("V", "d")
    for row, name in enumerate(names):
        for i in (0, 1):
            if not np.isfinite(frf.H[:, i, i]).any():
                continue
            for out, style in ((2 * row + i, "-"), (2 * row + 1 - i, ":")):
                f, h, _ = frf.term(out, i)
                head, sign = ("V_", "-") if row == 0 else ("d_", "")
                label = f"{head}{'xy'[out % 2]}{sign} / {'xy'[i]}+"
                axes[row, 0].semilogx(
                    f, 20 * np.log10(np.abs(h)), style, lw=1, label=f"data {label}"
                )
                axes[row, 1].semilogx(f, np.degrees(np.unwrap(np.angle(h))), style, lw=1)
            if i in fitted:
                f, Hm, how = fitted[i]
                axes[row, 0].semilogx(
                    f, 20 * np.log10(np.abs(Hm[:, row])), "k--", lw=1, label=f"fit ({how})"
                )
                axes[row, 1].semilogx(f, np.degrees(np.unwrap(np.angle(Hm[:, row]))), "k--", lw=1)
        axes[row, 0].set_ylabel(
            ("|G_vv| (dB, V/V)" if row == 0 else "|G_dv| (dB, um/V)")
            if ident.drive == "voltage"
            else ("|G_qq| (dB)" if row == 0 else "|G_dq| (dB)")
        )
        axes[row, 1].set_ylabel("phase (deg)")
        axes[row, 0].legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("frequency (Hz)")
    for ax in axes.flat:
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        title
        or f"{ident.drive} drive, {'closed' if ident.closed_loop else 'open'} loop: H1 FRFs and "
        "fits"
    )
    return save_figure(fig, path)


def plot_recording(path: str, out_dir: str, allow_gaps: bool = False) -> list[str]:
    """PNGs of a recording: d_x against the desired path with the error (scaled to the steady
    state), and the x-y path. The samples are joined by index, as :func:`analyze` joins them. A
    recording longer than traces.PLOT_KEEP samples is read chunk by chunk: the whole scan as the
    band between the min and the max per bin, a few periods of the steady state in full, and the
    x-y path sampled (recordings/traces.py)."""
    from piezo_scanner.recordings.analysis import analyze
    from piezo_scanner.recordings.traces import recording_traces

    try:
        m = analyze(path, allow_gaps=allow_gaps)
    except PiezoScannerError:
        m = {}  # a gap: plot the samples as they are (NaN where missing), with no metrics
    # the metrics' window starts this long after the first sample they cover
    first = (m.get("skipped") or {}).get("kept", [0])[0]
    tr = recording_traces(path, m.get("window", {}).get("start_s", 0.0), first)
    settle = tr.steady_from / tr.rate_hz
    if tr.n == 0:
        raise PiezoScannerError(f"parameter 'FILE': {path} holds no drive and measurement samples")
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.splitext(os.path.basename(path))[0]
    files = []
    if tr.envelope is not None:
        a, b = tr.stretch
        what = f"samples {a}-{b - 1} of {tr.n}" if (a, b) != (0, tr.n) else f"{tr.n} samples"
        files.append(
            plot_envelope(
                os.path.join(out_dir, f"{base}_dx.png"),
                tr.envelope,
                f"{base}: d_x against the desired path, and the error ({what})",
                settle_s=settle,
                metrics=m,
            )
        )
        title = f"{base}: the steady state from {tr.t_s[0] if tr.t_s.size else 0:.3f} s, in full"
        files.append(
            plot_scan(
                os.path.join(out_dir, f"{base}_dx_steady.png"),
                tr.t_s,
                tr.d_x,
                tr.desired,
                title,
                metrics=m,
            )
        )
    else:
        files.append(
            plot_scan(
                os.path.join(out_dir, f"{base}_dx.png"),
                tr.t_s,
                tr.d_x,
                tr.desired,
                f"{base}: d_x against the desired path, and the error",
                settle_s=settle,
                metrics=m,
            )
        )
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.plot(tr.xy[0] * 1e6, tr.xy[1] * 1e6, lw=0.6)
    ax.set_xlabel("d_x (\u00b5m)")
    ax.set_ylabel("d_y (\u00b5m)")
    every = f" (every {tr.xy_every}th sample)" if tr.xy_every > 1 else ""
    ax.set_title(f"{base}: x-y raster path{every}")
    ax.grid(alpha=0.3)
    files.append(save_figure(fig, os.path.join(out_dir, f"{base}_xy.png")))
    return files
