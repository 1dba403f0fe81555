"""The figures and the table of a tracking-error sweep (:mod:`piezo_scanner.loop.sweep`):
error against line rate at the nominal mass, error against resonance shift at one line rate, and
the laws side by side (damping, line rate at 1 % error, largest tolerated shift)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from piezo_scanner.app.plots import save_figure  # noqa: E402
from piezo_scanner.loop.sweep import bound_text, feedforward_run, select  # noqa: E402

STYLES = {"none": "-", "open-loop": ":", "closed-loop": "--"}
LABELS = {"e_max_pct": "e_max (% of range)", "e_rms_pct": "e_rms (% of range)"}


def _law_name(law: str) -> str:
    return law.rpartition(":")[2] if ":" in law else law


def _series(rows, law, ff, x, **where):
    pts = sorted(
        (r[x], r["e_max_pct"], r["e_rms_pct"])
        for r in select(rows, law=law, feedforward=ff, **where)
        if r["e_max_pct"] is not None
    )
    return [p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts]


def _panels(title: str):
    """Two panels (e_max, e_rms) and a third, blank, for the legend."""
    fig, ax = plt.subplots(
        1, 3, figsize=(11, 3.8), squeeze=False, gridspec_kw={"width_ratios": [1, 1, 0.42]}
    )
    fig.suptitle(title, fontsize=9)
    ax[0, 2].axis("off")
    return fig, ax[0]


def _legend(ax) -> None:
    handles, labels = ax[0].get_legend_handles_labels()
    ax[2].legend(handles, labels, loc="center left", fontsize=7, frameon=False)


def _save(fig, path: str, dpi: int, note: str) -> str:
    if note:  # e.g. the mark of a --short report
        fig.text(0.995, 0.005, note, ha="right", va="bottom", fontsize=8, color="red")
    return save_figure(fig, path, dpi=dpi)


def plot_error_vs_line_rate(
    path: str,
    rows: list[dict],
    threshold_pct: float = 1.0,
    perturb: float = 1.0,
    dpi: int = 80,
    note: str = "",
) -> str:
    """e_max and e_rms (% of range) against the line rate (Hz), log-log, per law (colour) and
    feed-forward (line style), at the mass ``perturb``; the threshold dotted; ``note`` in red at
    the bottom."""
    return _error_figure(
        path,
        rows,
        f"tracking error against line rate, resonance x{perturb:g}",
        ("line_rate_hz", {"perturb": perturb}),
        "line rate (Hz)",
        True,
        threshold_pct,
        dpi,
        note,
    )


def plot_error_vs_shift(
    path: str,
    rows: list[dict],
    line_rate_hz: float,
    threshold_pct: float = 1.0,
    dpi: int = 80,
    note: str = "",
) -> str:
    """e_max and e_rms (% of range) against the resonance shift (% of the resonance frequency:
    the added mass) at ``line_rate_hz``, per law and feed-forward."""
    return _error_figure(
        path,
        rows,
        f"tracking error against resonance shift (added mass), {line_rate_hz:g} Hz",
        ("shift_pct", {"line_rate_hz": line_rate_hz}),
        "resonance shift (% lower: 5 = the paper's x0.95)",
        False,
        threshold_pct,
        dpi,
        note,
    )


def _error_figure(path, rows, title, along, xlabel, log_x, threshold_pct, dpi, note) -> str:
    """e_max and e_rms (% of range) against ``along`` = (field, the other axis's value), per law
    (colour) and feed-forward (line style); the threshold dotted; ``note`` in red at the bottom."""
    laws = list(dict.fromkeys(r["law"] for r in rows))
    ffs = list(dict.fromkeys(r["feedforward"] for r in rows))
    field, at = along
    fig, ax = _panels(title)
    for i, law in enumerate(laws):
        for ff in ffs:
            x, emax, erms = _series(rows, law, ff, field, **at)
            if not x:
                continue
            kw = dict(color=f"C{i}", ls=STYLES.get(ff, "-."), marker=".", lw=1.2)
            plot0, plot1 = (
                (ax[0].loglog, ax[1].loglog) if log_x else (ax[0].semilogy, ax[1].semilogy)
            )
            plot0(x, emax, label=f"{_law_name(law)}, ff {feedforward_run(law, ff)}", **kw)
            plot1(x, erms, **kw)
    for a, metric in zip(ax[:2], ("e_max_pct", "e_rms_pct")):
        a.axhline(threshold_pct, color="k", lw=0.8, ls=":")
        a.set_xlabel(xlabel)
        a.set_ylabel(LABELS[metric])
        a.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return _save(fig, path, dpi, note)


def _rate(v: dict) -> str:
    return "n/a" if v["hz"] is None else bound_text(v["hz"], v["bound"], "Hz")


def laws_markdown(table: list[dict]) -> str:
    """The laws side by side (:func:`piezo_scanner.loop.sweep.laws_table`) as a markdown
    table: one row per law and feed-forward (the one `simulate` runs: open-loop under 'off')."""
    if not table:
        return ""
    t0 = table[0]
    thr, metric, at = t0["threshold_pct"], t0["metric"].replace("_pct", ""), t0["at_line_rate_hz"]
    lines = [
        f"| law | feed-forward | damping (dB) | line rate at {metric} = {thr:g} % | the same at "
        f"x0.95 | largest tolerated shift at {at:g} Hz |",
        "|---|---|---|---|---|---|",
    ]
    for e in table:
        damp = "n/a" if e["damping_db"] is None else f"{e['damping_db']:.1f}"
        for ff in (k for k, v in e.items() if isinstance(v, dict)):
            v = e[ff]
            lr, lr95 = v["line_rate_at_threshold"], v["line_rate_at_threshold_x0.95"]
            sh = v["largest_tolerated_shift"]
            lines.append(
                f"| {_law_name(e['law'])} | {feedforward_run(e['law'], ff)} | {damp} | "
                f"{_rate(lr)} | {_rate(lr95)} | {bound_text(sh['shift_pct'], sh['bound'], '%')} |"
            )
    return "\n".join(lines)
