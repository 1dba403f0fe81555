"""``piezo-scanner report``: the paper's experiments run on the emulator, figures and a markdown
summary.

Each experiment runs through the ROS 2 graph (all nodes composed in one process, lock-step in
simulated time), or with ``offline=True`` through the offline simulator, which gives the same
samples (tested). The steps are those of the paper: identify the tube from swept sines (Figs.
4-5), scan it open loop (6-7) and with the feed-forward of eq. (7) (8-9), design PVPF (11), damp
the resonance (12-13, 15), scan closed loop with the shaping of eq. (54) (14, 16-17), compare
voltage and charge drive for hysteresis (18-19), and repeat under charge drive (22-28). The AFM
images an instrument would record close the report.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field

import matplotlib

matplotlib.use("Agg")

from piezo_scanner.app.plots import plot_frf  # noqa: E402
from piezo_scanner.app.report_figures import (
    MARKS,
    controller_bode,
    damping_figure,
    open_loop_figure,
    rms_pct,
    tracking_figure,
)
from piezo_scanner.core.errors import PiezoScannerError  # noqa: E402
from piezo_scanner.ident.identify import experiment_from_arrays, identify  # noqa: E402
from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import simulate  # noqa: E402
from piezo_scanner.scan.spec import ScanSpec

PERTURB = 0.95  # the added mass: resonance frequency x 0.95 (Figs. 9, 17)
FIGURES = {
    "voltage": (
        "fig04_05_frf_fits_voltage.png",
        "fig06_07_open_loop_triangle.png",
        "fig08_09_feedforward_open_loop.png",
        "fig11_controller_voltage.png",
        "fig12_13_15_closed_loop_frf_voltage.png",
        "fig14_16_17_closed_loop_tracking_voltage.png",
    ),
    "hysteresis": ("fig18_19_hysteresis.png",),
    "charge": (
        "fig22_23_frf_fits_charge.png",
        "fig24_controller_charge.png",
        "fig25_26_27_closed_loop_frf_charge.png",
        "fig28_tracking_charge.png",
    ),
    "images": ("afm_images.png",),
    "sweep": ("sweep_error_vs_line_rate.png", "sweep_error_vs_shift.png"),
}


@dataclass
class Settings:
    """The settings of a report: ``short`` (CI: short sweeps and scans), ``offline`` (the offline
    simulator instead of the graph), the triangle's amplitude (V) and frequency (Hz), and the
    charge-drive amplitude (uC, Fig. 28).
    """

    short: bool = False
    offline: bool = False
    amplitude_V: float = 30.0
    frequency_hz: float = 40.0
    charge_amplitude_uC: float = 95.0  # Fig. 28
    # the results CSV of `piezo-scanner sweep` to take the sweep's figures from ('': run the sweep)
    sweep_results: str = ""

    @property
    def sweep_grid(self) -> dict:
        """The tracking-error sweep's grid (:class:`piezo_scanner.loop.sweep.SweepGrid`):
        3 line rates and 3 masses when short, else the full default grid."""
        if self.short:
            return dict(line_rates_hz=(10.0, 40.0, 160.0), perturbs=(1.0, 0.95, 0.9), periods=2)
        return {}

    @property
    def period_samples(self) -> int:
        """Samples per period of the swept sine: 4096 when short, else 8192."""
        return 4096 if self.short else 8192

    @property
    def sweep_periods(self) -> int:
        """Periods per swept-sine run, the first skipped as the transient: 2 when short, else 4."""
        return 2 if self.short else 4  # the first is skipped as the start transient

    @property
    def scan_s(self) -> float:
        """Duration of a triangle scan, s: 0.2 when short, else 0.35."""
        return 0.2 if self.short else 0.35  # open loop needs 166 ms to settle

    @property
    def image_lines(self) -> int:
        """Rows of the AFM images: 16 when short, else 64."""
        return 16 if self.short else 64


@dataclass
class Report:
    """A report being made: its directory, settings, the rows (figures, the paper's claim, the
    emulator's result) of report.md, the numbers of report.json, the runs and samples so far,
    whether it was interrupted, and its start (time.monotonic(), s).
    """

    out_dir: str
    settings: Settings
    rows: list = field(default_factory=list)  # (figures, claim, ours)
    numbers: dict = field(default_factory=dict)
    runs: int = 0
    samples: int = 0
    interrupted: bool = False
    t0: float = field(default_factory=time.monotonic)
    sections: list = field(default_factory=list)  # markdown after the table of rows

    def path(self, name: str) -> str:
        """The path of the file ``name`` in the report's directory."""
        return os.path.join(self.out_dir, name)

    def claim(self, figs: str, paper: str, ours: str) -> None:
        """Add a row (figures, the paper's claim, ours) to report.md; ours is marked when short."""
        if self.settings.short:
            ours += f" ({SHORT_NOTE})"
        self.rows.append((figs, paper, ours))


class Runner:
    """Runs one experiment: through the graph (composed) or offline, with progress on stderr."""

    def __init__(self, report: Report, configs: dict[str, str], progress=sys.stderr):
        self.report, self.configs, self.progress = report, configs, progress
        self.cfgs = {k: InstrumentConfig.load(v) for k, v in configs.items()}

    def __call__(self, drive: str, spec: ScanSpec, label: str):
        from piezo_scanner.ros.composed import run_composed

        rep = self.report
        cfg = InstrumentConfig.load(self.configs[drive], perturb=spec.perturb)
        n = int(round(spec.duration_s * cfg.rate_hz))
        if self.progress:
            print(
                f"[report {time.monotonic() - rep.t0:6.1f} s] {label}: {n} samples "
                f"({'offline' if rep.settings.offline else 'graph'})",
                file=self.progress,
                flush=True,
            )
        if rep.settings.offline:
            res, m = simulate(cfg, spec)
        else:
            run = run_composed(self.configs[drive], spec, progress=False, log_level="warn")
            if run.interrupted:
                raise KeyboardInterrupt
            res, m = run.result, run.metrics
        rep.runs += 1
        rep.samples += len(res.t)
        return res, m, cfg


def run_mode(rep: Report) -> str:
    """How the report's runs are made, for its text: 'offline simulator' or 'through the graph'."""
    return "offline simulator" if rep.settings.offline else "through the graph"


# the mark of every figure and number of a --short report: they are coarse, and not the README's
SHORT_NOTE = "SHORT setting: coarse, not the full report's figure"


def _sweep(run: Runner, drive: str, controller: str, s: Settings, label: str):
    spec = ScanSpec(
        waveform="sweep",
        amplitude=10.0,
        controller=controller,
        period_samples=s.period_samples,
        duration_s=s.period_samples * s.sweep_periods / run.cfgs[drive].rate_hz,
    )
    res, _, cfg = run(drive, spec, label)
    return identify(experiment_from_arrays(res.r, res.V, res.d, cfg, spec, label)), cfg


def _tri(s: Settings, **kw) -> ScanSpec:
    base = dict(amplitude=s.amplitude_V, frequency_hz=s.frequency_hz, duration_s=s.scan_s)
    base.update(kw)
    return ScanSpec(**base)


def _fit_row(rep: Report, ident, cfg, figs: str, table: str) -> dict:
    fit = ident.fits["x"]
    errs = {
        k: 100 * (getattr(fit.model, k) / getattr(cfg.axis, k) - 1)
        for k in ("k1", "two_zeta_omega", "omega_sq", "d1", "c1", "c2", "c3")
    }
    paper = ident.paper_fits["x"]
    worst = max(errs, key=lambda k: abs(errs[k]))
    rep.claim(
        figs,
        f"second-order models fit the measured FRFs ({table}); cross terms small off resonance",
        f"two-mode fit within {abs(errs[worst]):.2f} % of every parameter ({worst} worst); one "
        f"second-order mode (the paper's) NRMSE {paper.quality['G_v']['nrmse_pct']:.1f} % with 2ζω "
        f"{100 * (paper.model.two_zeta_omega / cfg.axis.two_zeta_omega - 1):+.1f} % (the x/y mode "
        f"split); cross terms {ident.cross['x']['d']['max_below_500Hz_db']:+.0f} dB below 500 Hz, "
        f"{ident.cross['x']['d']['at_resonance_db']:+.0f} dB at resonance",
    )
    return {"errors_pct": errs, "fit": fit.as_dict(), "second_order": paper.as_dict()}


def _identify_open_loop(rep: Report, run: Runner, drive: str, figs: str, table: str, png: str):
    """The open-loop swept sine, its FRFs and fits (Figs. 4-5 / 22-23)."""
    ol, cfg = _sweep(
        run, drive, "off", rep.settings, f"{drive}: open-loop swept sine (Figs. {figs})"
    )
    plot_frf(
        ol, rep.path(png), f"{drive} drive: FRFs of the swept sine and the fits (Figs. {figs})"
    )
    rep.numbers[f"{drive}_fit"] = _fit_row(rep, ol, cfg, figs, table)
    return ol, cfg


def _damping_step(
    rep: Report,
    run: Runner,
    drive: str,
    ol,
    cfg,
    png: str,
    figs: str,
    sweep_figs: str,
    paper: str,
    names: tuple[str, str],
) -> None:
    """The closed-loop swept sine and the damping against the open loop, model and measured."""
    cl, _ = _sweep(
        run, drive, "pvpf", rep.settings, f"{drive}: closed-loop swept sine (Figs. {sweep_figs})"
    )
    dmp = damping_figure(
        rep.path(png), cfg, ol, cl, f"{drive} drive: damping by PVPF (Figs. {figs})"
    )
    rep.numbers[f"{drive}_damping_db"] = dmp
    rep.claim(
        figs,
        paper,
        f"model {dmp['V']['model_peak_db']:.1f} dB; measured ({run_mode(rep)}) "
        f"{dmp['V']['measured_at_resonance_db']:.1f} dB ({names[0]}), "
        f"{dmp['d']['measured_at_resonance_db']:.1f} dB ({names[1]}) at the resonance",
    )


def _voltage(rep: Report, run: Runner) -> None:
    s = rep.settings
    f = FIGURES["voltage"]
    ol, cfg = _identify_open_loop(rep, run, "voltage", "4-5", "Table I", f[0])

    runs = {}
    for key, label, spec in (
        ("ol", "open loop", _tri(s, controller="off")),
        (
            "ol_ff",
            "open loop + feed-forward (7)",
            _tri(s, controller="off", feedforward="open-loop"),
        ),
        (
            "ol_ff_p",
            "open loop + feed-forward (7), perturbed",
            _tri(s, controller="off", feedforward="open-loop", perturb=PERTURB),
        ),
        ("cl", "PVPF", _tri(s)),
        ("cl_ff", "PVPF + feed-forward (54)", _tri(s, feedforward="closed-loop")),
        (
            "cl_ff_p",
            "PVPF + feed-forward (54), perturbed",
            _tri(s, feedforward="closed-loop", perturb=PERTURB),
        ),
    ):
        res, m, c = run(
            "voltage",
            spec,
            f"voltage: {label}, triangle {s.amplitude_V:g} V @ {s.frequency_hz:g} Hz",
        )
        runs[key] = (label, res, c, m, s.frequency_hz)
        rep.numbers.setdefault("voltage_scans", {})[key] = {
            "rms_pct": rms_pct(m),
            "h21_db": m["harmonics_db"]["h21"],
            "h23_db": m["harmonics_db"]["h23"],
        }
    dy_pct = open_loop_figure(rep.path(f[1]), runs["ol"])
    tracking_figure(
        rep.path(f[2]),
        [runs["ol_ff"], runs["ol_ff_p"]],
        "open-loop feed-forward (7): nominal and with the added mass (Figs. 8-9)",
    )
    v = rep.numbers["voltage_scans"]
    v["ol"]["d_y_ptp_pct_of_d_x"] = dy_pct
    rep.claim(
        "6-7",
        "open-loop triangle (30 V, 40 Hz, y+ earthed): d_x corrugated, the harmonics near the "
        "resonance amplified; d_y a triangle of negligible amplitude (weak coupling)",
        f"h21 {v['ol']['h21_db']:+.1f} dB against DC, RMS error {v['ol']['rms_pct']:.2f} % of "
        f"range; d_y peak-to-peak {dy_pct:.2f} % of d_x's, but mostly the 840 Hz ripple on a small "
        "triangle: the coupling we assume at the resonance "
        f"({ol.cross['x']['d']['at_resonance_db']:+.0f} dB) is likely stronger than the paper's "
        "tube had",
    )
    rep.claim(
        "8-9",
        "feed-forward (7) gives a smooth triangle, but the corrugations return when the resonance "
        "moves (added mass)",
        f"RMS {v['ol_ff']['rms_pct']:.3f} % nominal, {v['ol_ff_p']['rms_pct']:.2f} % "
        f"with the resonance x {PERTURB}",
    )
    rep.numbers["voltage_controller"] = controller_bode(
        rep.path(f[3]), cfg, "voltage drive: PVPF controller (Fig. 11)"
    )
    k = rep.numbers["voltage_controller"]
    rep.claim(
        "11",
        "the PVPF controller (53) from the pole placement (29)-(50)",
        f"K(s) = ({k['gamma1']:.4g} s + {k['gamma2']:.4g}) / (s² + {k['two_xi_omega_c']:.5g} s + "
        f"{k['omega_c_sq']:.5g})",
    )
    _damping_step(
        rep,
        run,
        "voltage",
        ol,
        cfg,
        f[4],
        "12-13, 15",
        "13, 15",
        "about 30 dB damping of the resonance, model and experiment, in G_vv and G_dv",
        ("G_vv", "G_dv"),
    )
    tracking_figure(
        rep.path(f[5]),
        [runs["cl"], runs["cl_ff"], runs["cl_ff_p"]],
        "closed loop: PVPF, with the shaping (54), and with the added mass (Figs. 14, 16-17)",
    )
    rep.claim(
        "14",
        "PVPF removes the corrugations; the triangle is still not smooth at the peaks",
        f"h21 {v['cl']['h21_db']:+.1f} dB, RMS {v['cl']['rms_pct']:.2f} %",
    )
    rep.claim(
        "16-17",
        "PVPF + shaped input (54): a smooth triangle, also with the added mass (robust)",
        f"RMS {v['cl_ff']['rms_pct']:.4f} % nominal, {v['cl_ff_p']['rms_pct']:.3f} % with the "
        f"resonance x {PERTURB}",
    )


def _hysteresis(rep: Report, run: Runner) -> None:
    from piezo_scanner.app.hysteresis_comparison import hysteresis_comparison, last_period
    from piezo_scanner.app.plots import plot_loops

    def sim(cfg, spec):
        res, m, _ = run(
            cfg.drive,
            spec,
            f"hysteresis: {cfg.drive} drive, sine {spec.amplitude:.3g} @ {spec.frequency_hz:g} Hz",
        )
        return res, m

    h = hysteresis_comparison(
        run.cfgs["voltage"],
        run.cfgs["charge"],
        amplitude_V=32.0,
        periods=3 if rep.settings.short else 4,
        runner=sim,
        low_frequency=False,
    )
    loops = []
    for key, unit in (("voltage", "V"), ("charge", "uC")):
        r = h[key]
        u, d = last_period(r["run"], r["frequency_hz"], run.cfgs[key].rate_hz)
        loops.append(
            (
                f"{key} drive: hysteresis {r['width_pct']:.1f} %, loop against the drive "
                f"{r['io_width_pct']:.1f} %",
                u,
                d,
                unit,
            )
        )
    plot_loops(
        rep.path(FIGURES["hysteresis"][0]),
        loops,
        "hysteresis: d_x against the drive, closed loop (Figs. 18-19)",
    )
    rep.numbers["hysteresis_width_pct"] = {k: h[k]["width_pct"] for k in ("voltage", "charge")}
    rep.numbers["io_loop_width_pct"] = {k: h[k]["io_width_pct"] for k in ("voltage", "charge")}
    rep.claim(
        "18-19",
        "voltage drive shows hysteresis at higher amplitude; charge drive removes most of it",
        f"hysteresis (d_x against the linear instrument's) {h['voltage']['width_pct']:.1f} % "
        f"(voltage) against {h['charge']['width_pct']:.2f} % (charge) of the range, same "
        "displacement; the loop of d_x against the drive, as Fig. 18 plots it, "
        f"{h['voltage']['io_width_pct']:.1f} % against {h['charge']['io_width_pct']:.1f} % (with "
        "the linear phase lag)",
    )


def _charge(rep: Report, run: Runner) -> None:
    s = rep.settings
    f = FIGURES["charge"]
    ol, cfg = _identify_open_loop(rep, run, "charge", "22-23", "Table II", f[0])
    rep.numbers["charge_controller"] = controller_bode(
        rep.path(f[1]), cfg, "charge drive: PVPF controller (Fig. 24)"
    )
    _damping_step(
        rep,
        run,
        "charge",
        ol,
        cfg,
        f[2],
        "25-27",
        "26-27",
        "about 30 dB damping under charge drive too",
        ("G_qq", "G_dq"),
    )
    q = s.charge_amplitude_uC
    panels = []
    for key, label, spec in (
        (
            "cl_ff",
            f"PVPF + feed-forward (54), {q:g} uC",
            _tri(s, amplitude=q, feedforward="closed-loop"),
        ),
        (
            "cl_ff_p",
            f"PVPF + feed-forward (54), {q:g} uC, perturbed",
            _tri(s, amplitude=q, feedforward="closed-loop", perturb=PERTURB),
        ),
    ):
        # under charge drive the leak of the amplifier (f_c) settles slowly: scan longer
        spec.duration_s = max(spec.duration_s, 0.3 if s.short else 0.6)
        res, m, c = run("charge", spec, f"charge: {label}")
        panels.append((label, res, c, m, s.frequency_hz))
        rep.numbers.setdefault("charge_scans", {})[key] = {
            "rms_pct": rms_pct(m),
            "hysteresis_width_pct": m["hysteresis_width_pct"],
        }
    tracking_figure(rep.path(f[3]), panels, "charge drive, closed loop with the shaping (Fig. 28)")
    c = rep.numbers["charge_scans"]
    rep.claim(
        "28",
        "charge drive + PVPF + shaping: a smooth triangle at large amplitude, free of hysteresis",
        f"RMS {c['cl_ff']['rms_pct']:.3f} % at {q:g} uC, {c['cl_ff_p']['rms_pct']:.3f} % "
        "perturbed: smooth, but "
        f"{c['cl_ff']['rms_pct'] / rep.numbers['voltage_scans']['cl_ff']['rms_pct']:.0f} times the "
        f"voltage-drive figure at {s.amplitude_V:g} V; at {q:g} uC the electrode passes the "
        "hysteresis thresholds and the emulator's compliance voltage leaves out the tube's strain "
        "voltage (README)",
    )


def _images(rep: Report, run: Runner) -> None:
    from piezo_scanner.app import afm_image

    s = rep.settings
    path = rep.path(FIGURES["images"][0])
    out = afm_image.report_images(
        run.cfgs["voltage"],
        path,
        lines=s.image_lines,
        amplitude_V=s.amplitude_V,
        frequency_hz=s.frequency_hz,
        runner=(None if s.offline else lambda spec, label: run("voltage", spec, label)[:2]),
    )
    rep.numbers["afm_images"] = out
    rep.claim(
        "(beyond the paper)",
        "what the corrugations do to an AFM image",
        "; ".join(
            f"{k}: edge ripple {_nm(v['edge_ripple_nm'])}, RMS height error "
            f"{_nm(v['rms_error_nm'])}"
            for k, v in out.items()
        )
        + " (a diagonal 20 nm step; the error includes the pixel size)",
    )


def _tracking_sweep(rep: Report, run: Runner) -> None:
    """The tracking-error sweep (:mod:`piezo_scanner.loop.sweep`, offline runs over this
    machine's cores, or the rows of ``settings.sweep_results``): its two figures and the laws side
    by side."""
    from piezo_scanner.app import sweep_report
    from piezo_scanner.app.cli.sweep import Progress, cores, one_blas_thread, process_pool
    from piezo_scanner.core.config import load_params
    from piezo_scanner.loop import sweep

    s, cfg = rep.settings, run.cfgs["voltage"]
    if s.sweep_results:
        rows = sweep.read_results(s.sweep_results)
    else:
        grid = sweep.SweepGrid(load_params(run.configs["voltage"]), **s.sweep_grid)
        with one_blas_thread(), process_pool(cores()) as pool:
            rows = sweep.run_sweep(
                grid, pool, rep.path("sweep.csv"), Progress() if run.progress else None
            )
        rep.runs += len(rows)
        rep.samples += sum(r["samples"] for r in rows)
    table = sweep.laws_table(rows, cfg)
    at = table[0]["at_line_rate_hz"]
    f = FIGURES["sweep"]
    note = "; ".join(MARKS)
    sweep_report.plot_error_vs_line_rate(rep.path(f[0]), rows, note=note)
    sweep_report.plot_error_vs_shift(rep.path(f[1]), rows, at, note=note)
    rep.numbers["sweep"] = {"cells": len(rows), "laws": table}
    rep.sections.append(
        f"## The laws side by side ({len(rows)} offline cells, docs/sweep.md)\n\n"
        + sweep_report.laws_markdown(table)
    )

    def text(e):
        v = e.get("closed-loop") or next(x for x in e.values() if isinstance(x, dict))
        lr, sh = v["line_rate_at_threshold"], v["largest_tolerated_shift"]
        return (
            f"{e['law']}: {sweep.bound_text(lr['hz'], lr['bound'], 'Hz')}, shift "
            f"{sweep.bound_text(sh['shift_pct'], sh['bound'], '%')}"
        )

    rep.claim(
        "(beyond the paper)",
        "tracking error against line rate and resonance shift: the line rate at 1 % e_max and the "
        f"largest resonance shift under 1 % at {at:g} Hz, with the shaping",
        "; ".join(text(e) for e in table),
    )


def _nm(v) -> str:
    return "n/a" if v is None else f"{v:.1f} nm"


def write_markdown(rep: Report) -> str:
    """Write report.md (header, the table of rows, the figures by group) in the report's
    directory; returns its path.
    """
    s = rep.settings
    lines = [
        "# piezo_scanner: the paper's experiments on the emulator",
        "",
        "Bhikkaji, Ratnam, Fleming, Moheimani, *High-performance control of piezoelectric tube "
        "scanners*, IEEE TCST 15(5), 2007, reproduced on the emulated instrument.",
        "",
        f"- runs: {rep.runs} "
        f"({'offline simulator' if s.offline else 'ROS 2 graph, nodes composed, lock-step'}), "
        f"{rep.samples} samples in all, {time.monotonic() - rep.t0:.0f} s wall"
        + (" - SHORT setting (CI): short sweeps and scans, coarse figures" if s.short else "")
        + (
            " - **INTERRUPTED**: only the experiments above the break are in"
            if rep.interrupted
            else ""
        ),
        "- figures: the PNG files next to this file, named after the paper's figure numbers",
        "",
        "| Figs. | the paper | the emulator |",
        "|---|---|---|",
    ]
    for figs, paper, ours in rep.rows:
        lines.append(f"| {figs} | {paper} | {ours} |")
    lines += [
        "",
        "All numbers are in `report.json`. The emulator's cross-coupling and hysteresis parameters "
        "are our assumptions (see `config/voltage.yaml`); the paper gives no fits for them.",
        "",
    ]
    for text in rep.sections:
        lines += [text, ""]
    for group, names in FIGURES.items():
        lines.append(f"## {group}")
        lines += [f"![{n}]({n})" for n in names]
        lines.append("")
    path = rep.path("report.md")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    return path


def make_report(
    out_dir: str,
    settings: Settings | None = None,
    voltage: str = "config/voltage.yaml",
    charge: str = "config/charge.yaml",
    progress=sys.stderr,
) -> Report:
    """Run the paper's experiments (voltage drive, hysteresis, charge drive, AFM images) with the
    configs ``voltage`` and ``charge``; the PNGs, report.json and report.md go to ``out_dir``.
    Progress lines go to ``progress`` (None: none). A PiezoScannerError for an amplitude
    outside (0, 35] V. report.json and report.md are written even when a step fails; on
    Ctrl-C ``interrupted`` is set and the KeyboardInterrupt raised again. Returns the Report.
    """
    settings = settings or Settings()
    if not (math.isfinite(settings.amplitude_V) and 0 < settings.amplitude_V <= 35):
        raise PiezoScannerError(
            f"parameter '--amplitude': {settings.amplitude_V} (accepted: (0, 35] V: the "
            "paper's scans stay below the hysteresis of the amplifier)"
        )
    os.makedirs(out_dir, exist_ok=True)
    rep = Report(out_dir, settings)
    rep.numbers["settings"] = {"short": settings.short, "offline": settings.offline}
    run = Runner(rep, {"voltage": voltage, "charge": charge}, progress)
    MARKS[:] = [SHORT_NOTE] if settings.short else []
    try:
        for step in (_voltage, _hysteresis, _charge, _images, _tracking_sweep):
            step(rep, run)
    except KeyboardInterrupt:
        # Ctrl-C: keep what is done (figures, numbers), say so, and let the caller exit 130
        rep.interrupted = True
        raise
    finally:
        MARKS.clear()
        with open(rep.path("report.json"), "w", encoding="utf-8") as fh:
            json.dump(rep.numbers, fh, indent=1, default=float)
        write_markdown(rep)
    return rep
