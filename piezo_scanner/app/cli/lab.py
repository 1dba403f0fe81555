"""The bench commands: `check-controller`, `report`, `plot-hysteresis` and `image`."""

from __future__ import annotations

import math

from piezo_scanner.app.cli.common import finite_json, refuse_overwrite, scan_spec
from piezo_scanner.app.cli.scenarios import check_scenarios
from piezo_scanner.core.errors import PiezoScannerError, refuse


def cmd_check_controller(args) -> int:
    """Exit 0 when the controller keeps every rule, 1 when it breaks one, 2 on bad arguments or
    no such node."""
    from piezo_scanner.core.config import cfg_path
    from piezo_scanner.ros.check_controller import check_controller

    if args.scenarios is not None:
        return check_scenarios(args, scan_spec(args))
    if args.node is None:
        raise PiezoScannerError(
            "parameter 'NODE': missing (accepted: a running controller node's name, or "
            "--scenarios to run a law through the scenarios)"
        )
    if not 100 <= args.samples <= 60000:
        raise PiezoScannerError(
            f"parameter '--samples': {args.samples} (accepted: 100 to 60000 samples)"
        )
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 60):
        raise PiezoScannerError(f"parameter '--timeout': {args.timeout:g} (accepted: (0, 60] s)")
    if not (math.isfinite(args.wait) and 0 <= args.wait <= 3600):
        raise PiezoScannerError(f"parameter '--wait': {args.wait:g} (accepted: [0, 3600] s)")
    check = check_controller(
        args.node,
        cfg_path(args.config),
        samples=args.samples,
        namespace=args.namespace,
        timeout_s=args.timeout,
        wait_s=args.wait,
    )
    verdicts = check.verdicts()
    for rule, ok, detail in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}  {rule:25s} {detail}")
    from piezo_scanner.app.scenarios import node_figures

    fig = node_figures(check, cfg_path(args.config))
    if fig is not None:
        print(
            f"  scenario {args.config}: e_rms {fig['e_rms_pct']:.3g} %, e_max "
            f"{fig['e_max_pct']:.3g} % of range; faults handled: {fig['lost_resent']} lost "
            "measurements resent"
        )
    rate, loop_hz = check.rate_hz(), check.loop_rate_hz
    print(
        f"{args.node}: {len(check.drives)} of {args.samples} drives, loop rate {rate:,.0f} "
        f"samples/s (real-time factor {rate / loop_hz:.2f} at {loop_hz:g} Hz)"
    )
    return 0 if all(ok for _, ok, _ in verdicts) else 1


def cmd_report(args) -> int:
    """`piezo-scanner report`: the paper's experiments on the emulator, PNG figures, report.json
    and report.md in --out (refused, exit 2, if it holds a report, unless --force). Returns 0.
    """
    import os

    from piezo_scanner.app.report import Settings, make_report

    if os.path.exists(os.path.join(args.out, "report.md")) and not args.force:
        raise PiezoScannerError(
            f"parameter '--out': {args.out} holds a report (accepted: a new directory, or --force)"
        )
    from piezo_scanner.core.config import cfg_path

    paths = [
        cfg_path(path, name)
        for name, path in (
            ("--voltage-config", args.voltage_config),
            ("--charge-config", args.charge_config),
        )
    ]
    settings = Settings(short=args.short, offline=args.offline, sweep_results=args.sweep or "")
    rep = make_report(args.out, settings, *paths)
    for figs, paper, ours in rep.rows:
        print(f"  Figs. {figs}: {ours}")
    print(f"report: {os.path.join(args.out, 'report.md')} ({rep.runs} runs, {rep.samples} samples)")
    return 0


def cmd_plot_hysteresis(args) -> int:
    """`piezo-scanner plot-hysteresis`: voltage against charge drive, closed-loop sine
    (Figs. 18-19): hysteresis widths (%) printed (or JSON), hysteresis.png in --out.
    Returns 0.
    """
    import os

    from piezo_scanner.app.hysteresis_comparison import hysteresis_comparison, last_period
    from piezo_scanner.app.plots import plot_loops
    from piezo_scanner.instrument.instrument import InstrumentConfig

    vc, qc = InstrumentConfig.load(args.voltage_config), InstrumentConfig.load(args.charge_config)
    if vc.drive != "voltage" or qc.drive != "charge":
        raise PiezoScannerError(
            "parameter '--voltage-config'/'--charge-config': need a voltage and a charge config"
        )
    check_hysteresis_args(args, vc)
    out = hysteresis_comparison(vc, qc, args.amplitude, args.frequency, args.low_frequency)
    loops = []
    for key, unit in (("voltage", "V"), ("charge", "uC"), ("charge_below_fc", "uC")):
        e = out[key]
        u, d = last_period(e["run"], e["frequency_hz"], vc.rate_hz)
        loops.append(
            (
                f"{key.replace('_', ' ')}: {e['amplitude']:.1f} {unit} @ {e['frequency_hz']:g} Hz, "
                f"width {e['width_pct']:.1f} %",
                u,
                d,
                unit,
            )
        )
    path = plot_loops(
        os.path.join(args.out, "hysteresis.png"), loops, "PVPF closed loop, sine drive"
    )
    summary = {k: {kk: vv for kk, vv in v.items() if kk != "run"} for k, v in out.items()}
    summary["plot"] = path
    if args.json:
        print(finite_json(summary))
    else:
        for k, v in summary.items():
            if k != "plot":
                print(
                    f"{k:16s} amplitude {v['amplitude']:8.2f}  {v['frequency_hz']:5g} Hz  width "
                    f"{v['width_pct']:.2f} %"
                )
        print(f"plot: {path}")
    return 0


def check_hysteresis_args(args, vc) -> None:
    """A ConfigError naming the option of `plot-hysteresis` whose value no run can take: the
    amplitude within the voltage amplifier's command range, each frequency a divisor of the loop
    rate of at most a quarter of it, the low one long enough for its runs of PERIODS periods."""
    from piezo_scanner.app.hysteresis_comparison import PERIODS
    from piezo_scanner.scan.spec import MAX_DURATION_S

    amp_hi = 10 * vc.rail_V
    if not (math.isfinite(args.amplitude) and 0 < args.amplitude <= amp_hi):
        refuse("--amplitude", args.amplitude, f"(0, {amp_hi:g}] V")
    rate = vc.rate_hz
    for option, f, low in (
        ("--frequency", args.frequency, 0.0),
        ("--low-frequency", args.low_frequency, PERIODS / MAX_DURATION_S),
    ):
        above = f > 0 if low == 0 else f >= low
        if not (math.isfinite(f) and above and f <= rate / 4):
            lo = "(0" if low == 0 else f"[{low:g}"
            refuse(option, f, f"{lo}, {rate / 4:g}] Hz, dividing the loop rate {rate:g} Hz")
        per = rate / f
        if abs(per - round(per)) > 1e-9 * per:
            refuse(option, f, f"a frequency that divides the loop rate {rate:g} Hz")


def add_image_cli(subparsers):
    """Add the `image` subcommand to the subparsers of `piezo-scanner`; returns its parser."""
    from piezo_scanner.app.afm_image import LINES_RANGE

    p = subparsers.add_parser(
        "image",
        help="the AFM image of a synthetic sample as the emulated scanner records it "
        "(open loop, PVPF, PVPF + feed-forward)",
    )
    p.add_argument(
        "--config",
        default="config/voltage.yaml",
        help="ROS 2 params YAML; default config/voltage.yaml",
    )
    p.add_argument(
        "--sample",
        choices=("calibration", "step"),
        default="calibration",
        help="calibration: pillar grating and particles; step: one diagonal step; the edge ripple "
        "is always that of the step on the same scans; default calibration",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        default=30.0,
        help="sets the scan range, x and y: the range of this amplitude in open loop (V, uC under "
        "charge "
        "drive); each case is driven to that range, so all image the same area; default 30",
    )
    p.add_argument(
        "--frequency", type=float, default=40.0, help="x triangle frequency, Hz; default 40"
    )
    p.add_argument(
        "--lines",
        type=int,
        default=64,
        help=f"rows (trace lines), in [{LINES_RANGE[0]}, {LINES_RANGE[1]}]; default 64",
    )
    p.add_argument(
        "--out", default="bags/afm_image.png", help="PNG path; default bags/afm_image.png"
    )
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.set_defaults(func=cmd_image)
    return p


def check_image_args(args, cfg) -> tuple[int, int]:
    """(rows, cols) after checking the options; each error names its option and the accepted
    range."""
    from piezo_scanner.app.afm_image import LINES_RANGE, columns_for, image_spec

    lo, hi = LINES_RANGE
    if not (isinstance(args.lines, int) and lo <= args.lines <= hi):
        refuse("--lines", args.lines, f"[{lo}, {hi}]")
    amp_hi = 10 * cfg.rail_V
    if not (math.isfinite(args.amplitude) and 0 < args.amplitude <= amp_hi):
        refuse("--amplitude", args.amplitude, f"(0, {amp_hi:g}] in the drive's unit")
    f = args.frequency
    if not (math.isfinite(f) and 0 < f <= cfg.rate_hz / 4):
        refuse("--frequency", f, f"(0, {cfg.rate_hz / 4:g}] Hz")
    per = cfg.rate_hz / f
    if abs(per - round(per)) > 1e-9 * per:
        refuse("--frequency", f, f"a frequency that divides the loop rate {cfg.rate_hz:g} Hz")
    from piezo_scanner.app.afm_image import IMAGE_MAX_DURATION_S as MAX_DURATION_S
    from piezo_scanner.scan.spec import ScanSpec

    def duration(rows):
        return image_spec(ScanSpec(amplitude=args.amplitude, frequency_hz=f), rows)[0].duration_s

    if duration(args.lines) > MAX_DURATION_S:
        fits = [r for r in range(lo, hi + 1) if duration(r) <= MAX_DURATION_S]
        accepted = (
            f"[{lo}, {fits[-1]}] at --frequency {f:g} Hz"
            if fits
            else f"none at --frequency {f:g} Hz"
        )
        refuse(
            "--lines",
            args.lines,
            f"{accepted}: the scan takes {duration(args.lines):.0f} s, at most "
            f"{MAX_DURATION_S:g} s",
        )
    cols = columns_for(args.lines, cfg.rate_hz, f)
    if cols < LINES_RANGE[0]:
        refuse(
            "--frequency",
            f,
            f"(0, {cfg.rate_hz / (4 * LINES_RANGE[0]):g}] Hz: at least {2 * LINES_RANGE[0]} "
            "samples per trace line",
        )
    refuse_overwrite(args)
    return args.lines, cols


def cmd_image(args) -> int:
    """`piezo-scanner image`: the images of the three cases, a table (case, RMS error, edge
    ripple), a PNG."""
    from piezo_scanner.app.afm_image import corrugation_hz, image_cases
    from piezo_scanner.instrument.instrument import InstrumentConfig

    cfg = InstrumentConfig.load(args.config)
    rows, cols = check_image_args(args, cfg)
    summary, images, range_m = image_cases(
        cfg, args.out, args.sample, rows, args.amplitude, args.frequency
    )
    f_c = corrugation_hz(cfg, args.frequency)
    unit = "V" if cfg.drive == "voltage" else "uC"
    print(
        f"{args.sample} sample, {cfg.drive} drive, {args.frequency:g} Hz, range "
        f"{range_m * 1e6:.2f} um ({args.amplitude:g} {unit} in open loop), {rows} x {cols} pixels, "
        f"corrugation {f_c:g} Hz"
    )
    print(
        f"  {'case':22s} {'drive':>9s} {'RMS error (nm)':>15s} {'scanner part (nm)':>18s} "
        f"{'edge ripple (nm)':>17s}"
    )
    for label, d in summary.items():
        rip = "n/a" if d["edge_ripple_nm"] is None else f"{d['edge_ripple_nm']:.2f}"
        amp = f"{d['drive']:.2f} {unit}"
        print(
            f"  {label:22s} {amp:>9s} {d['rms_error_nm']:15.2f} {d['scanner_error_nm']:18.2f} "
            f"{rip:>17s}"
        )
    print(
        "  (edge ripple: of a diagonal step imaged on the same scans; scanner part: against a "
        "perfect scanner)"
    )
    if any(im.meta["saturated_samples"] for im in images):
        print("  (some samples reached the amplifier rails)")
    print(f"  image: {args.out}")
    return 0
