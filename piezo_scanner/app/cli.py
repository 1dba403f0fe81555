"""`piezo-scanner`: the command line of the emulated tube scanner.

Every error a user can cause (bad argument, bad config value, infeasible pole
request) ends in one line naming the parameter and the accepted range, and exit
code 2; never in a traceback. `run` exits 3 when its recording misses samples the
loop ran (a full disk included), 4 when a node process of `run --processes` died
mid-scan (without --respawn), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys

from piezo_scanner.core.errors import NodeDied, PiezoScannerError, is_disk_full, refuse
from piezo_scanner.app.scenario_cli import add_scenario_args, check_scenarios

EXIT_USAGE = 2
EXIT_INCOMPLETE = 3  # `run`: the recording misses samples the loop ran
EXIT_NODE_DIED = 4  # `run --processes`: a node of the graph died (a signal, an error) mid-scan


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: same form as ours
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def parse_poles(text: str) -> list[complex]:
    """'-2030.1+5337.3j, -2030.1-5337.3j, ...' -> complex poles (rad/s); 'i' is read as 'j'."""
    poles = []
    for item in text.replace(" ", "").split(","):
        if not item:
            continue
        try:
            poles.append(complex(re.sub(r"(?<=[0-9.])i$", "j", item)))
        except ValueError:
            raise PiezoScannerError(
                f"parameter '--poles': cannot read {item!r} (accepted: comma-separated complex "
                "numbers in rad/s, e.g. "
                "\"-2030.1+5337.3j,-2030.1-5337.3j,-2030.1+5337.3j,-2030.1-5337.3j\")"
            ) from None
    return poles


def _positive_float(name: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0, got {text!r}")
        return v

    return conv


def finite_json(obj, indent: int | None = None) -> str:
    """``obj`` as one line of JSON that every parser reads: a NaN or infinity (not JSON) becomes
    null, and its place is named under ``non_finite`` (a top-level object: path -> 'nan', 'inf' or
    '-inf'), so that no value is silently lost."""
    bad: dict[str, str] = {}

    def clean(v, where: str):
        if isinstance(v, dict):
            return {k: clean(x, f"{where}.{k}" if where else str(k)) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if isinstance(v, float) and not math.isfinite(v):
            bad[where] = repr(float(v))
            return None
        if hasattr(v, "item") and not isinstance(v, (str, bytes)):  # a numpy scalar
            try:
                return clean(v.item(), where)
            except (TypeError, ValueError):
                return v
        return v

    out = clean(obj, "")
    if bad and isinstance(out, dict):
        out["non_finite"] = {**out.get("non_finite", {}), **bad}
    return json.dumps(out, allow_nan=False, default=str, indent=indent)


def _add_scan_args(p, config: str, y_amplitude: float, feedforward: str) -> None:
    """The options of a scan, shared by `simulate` and `run` (their defaults differ)."""
    p.add_argument(
        "--config",
        default=config,
        help=f"ROS 2 params YAML (a path, or voltage | charge | realistic | charge_realistic); "
        f"default {config}",
    )
    p.add_argument(
        "--amplitude",
        type=float,
        default=None,
        help="x amplitude, V (or uC under charge drive); default 30, or 10 for a sweep/multisine "
        "(peak)",
    )
    p.add_argument(
        "--frequency",
        type=float,
        default=40.0,
        help="x scan frequency, Hz; it must divide the loop rate",
    )
    p.add_argument("--duration", type=float, default=0.25, help="simulated time, s; default 0.25")
    p.add_argument(
        "--perturb",
        type=float,
        default=1.0,
        help="added mass: the resonance times this factor, e.g. 0.95 (Figs. 9, 17); default 1",
    )
    p.add_argument(
        "--inject",
        default="",
        metavar="KEY=VALUE,...",
        help="a rig's imperfections on the plant, over the config's inject section, e.g. "
        "delay_samples=2,noise_m_per_rtHz=2e-11 (docs/injection.md)",
    )
    p.add_argument(
        "--waveform",
        choices=("triangle", "sine", "sweep", "multisine"),
        default="triangle",
        help="triangle | sine: a scan; sweep | multisine: an FRF experiment (identify it "
        "afterwards)",
    )
    p.add_argument(
        "--y-amplitude",
        type=float,
        default=None,
        help=f"slow y axis: ramps 0 -> +A -> -A -> 0 over the run (one frame up, one down); "
        f"default {y_amplitude:g} (0 with a sweep/multisine)",
    )
    p.set_defaults(y_amplitude_default=y_amplitude)
    p.add_argument(
        "--band",
        type=float,
        nargs=2,
        metavar=("LOW_HZ", "HIGH_HZ"),
        default=(100.0, 5000.0),
        help="sweep/multisine band, Hz; default 100 5000 (as the paper's analyser)",
    )
    p.add_argument(
        "--excite",
        choices=("x", "y", "xy"),
        default="x",
        help="sweep/multisine: electrodes driven (xy: multisine on alternate lines); default x",
    )
    p.add_argument(
        "--period-samples",
        type=int,
        default=8192,
        help="sweep/multisine period, samples: FRF lines every rate/period Hz; default 8192 (2.44 "
        "Hz)",
    )
    law = p.add_mutually_exclusive_group()
    law.add_argument(
        "--controller",
        choices=("off", "pvpf", "ppf", "irc"),
        default=None,
        help="the built-in law: PVPF (default), PPF, IRC (integral resonant control), or none",
    )
    law.add_argument(
        "--law",
        metavar="MODULE:CLASS",
        help="a control law's class instead: MODULE:CLASS (importable) or FILE.py:CLASS "
        "(docs/laws.md), e.g. examples/velocity_feedback.py:VelocityFeedback",
    )
    _add_law_param(p)
    p.add_argument(
        "--feedforward",
        choices=("none", "open-loop", "closed-loop"),
        default=None,
        help=f"input shaping (eqs. 7, 54); default {feedforward} (none with a sweep/multisine)",
    )
    p.set_defaults(feedforward_default=feedforward)
    p.add_argument(
        "--ff-model",
        choices=("sampled", "continuous"),
        default="sampled",
        help="model the shaping inverts: the ZOH-sampled model (exact for the emulator) or the "
        "paper's "
        "G(jw)",
    )
    p.add_argument(
        "--harmonics",
        type=int,
        default=0,
        help="feed-forward: odd harmonics in the finite sum of eq. (7), 1, 3, ..., 2N-1; default "
        "0: "
        "all below Nyquist",
    )
    p.add_argument(
        "--ff-fit",
        metavar="JSON",
        help="shape with the closed-loop G_dx fitted to data instead (eq. 54): the JSON of "
        "`piezo-scanner identify --json` on a closed-loop sweep",
    )


def _add_law_param(p) -> None:
    """``--law-param NAME=VALUE``, repeatable: the law's parameter law.NAME."""
    p.add_argument(
        "--law-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a parameter of the law (ROS 2 parameter law.NAME), e.g. feedthrough_factor=3 for "
        "irc; repeatable",
    )


def law_params_of(items: list[str]) -> dict:
    """The law.* values of ``--law-param NAME=VALUE`` options, each value read as `ros2 run ... -p
    law.NAME:=VALUE` reads it (a number, true/false, or a string)."""
    from piezo_scanner.core.config import parse_value

    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if name.startswith("law."):
            name = name[4:]
        if not sep or not name.isidentifier():
            raise PiezoScannerError(
                f"parameter '--law-param': {item!r} (accepted: NAME=VALUE, NAME a parameter of the "
                "law)"
            )
        out[name] = parse_value(text)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of `piezo-scanner` and its subcommands; each sets ``func`` to its
    ``cmd_*`` handler. Its own usage errors exit 2.
    """
    p = _Parser(
        prog="piezo-scanner",
        description="Emulated piezoelectric tube scanner (Bhikkaji et al., 2007).",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser(
        "design",
        help="PVPF/PPF pole placement (eqs. 29-50) or IRC, with closed-loop analysis",
    )
    d.add_argument(
        "--drive",
        choices=("voltage", "charge"),
        default=None,
        help="voltage drive (Table I) or charge drive (Table II); default: the config's drive, "
        "else voltage",
    )
    d.add_argument(
        "--config", help="ROS 2 params YAML with the plant (default: config/<drive>.yaml)"
    )
    d.add_argument(
        "--controller",
        choices=("pvpf", "ppf", "irc"),
        default="pvpf",
        help="default pvpf; irc: integral resonant control (its parameters: --law-param)",
    )
    _add_law_param(d)
    g = d.add_mutually_exclusive_group()
    g.add_argument(
        "--shift",
        type=_positive_float("--shift"),
        help="shift the open-loop pole pair left by this much, as a double pair, rad/s "
        "(default: controller.shift_rad_s of the config, else 2000)",
    )
    g.add_argument(
        "--poles", help="four closed-loop poles, rad/s, comma-separated, e.g. -2030.1+5337.3j,..."
    )
    d.add_argument(
        "--rate",
        type=_positive_float("--rate"),
        default=None,
        help="loop rate, Hz, in [1000, 1e6] (default: loop_rate_hz of the config, else 20000)",
    )
    d.add_argument(
        "--method", choices=("zoh", "tustin"), default="zoh", help="controller discretization"
    )
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.add_argument(
        "--allow-unstable",
        action="store_true",
        help="give the design even when its closed loop is unstable (refused otherwise)",
    )
    d.set_defaults(func=cmd_design)

    s = sub.add_parser(
        "simulate", help="offline run of the instrument, controller and raster generator"
    )
    _add_scan_args(s, config="voltage", y_amplitude=0.0, feedforward="none")
    s.add_argument(
        "--shift", type=_positive_float("--shift"), default=2000.0, help="PVPF pole shift, rad/s"
    )
    s.add_argument(
        "--method",
        choices=("auto", "stepped", "block"),
        default="auto",
        help="auto: block-LTI when the run stays linear, else stepped per sample",
    )
    s.add_argument("--out", help="write the samples: a .mcap recording (as the graph's) or .npz")
    s.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    s.add_argument("--plot", help="write a PNG of d_x against the desired path")
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.add_argument(
        "--allow-unstable",
        action="store_true",
        help="simulate even when the closed loop of the design is unstable (refused otherwise)",
    )
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("run", help="the ROS 2 graph doing a scan (lock-step, simulated time)")
    _add_scan_args(r, config="config/voltage.yaml", y_amplitude=10.0, feedforward="closed-loop")
    r.add_argument(
        "--processes",
        action="store_true",
        help="one process per node (as ros2 run starts them) instead of all composed in this one",
    )
    r.add_argument(
        "--respawn",
        action="store_true",
        help="--processes: start a loop node that dies (a signal, an error) again with the same "
        "command, as launch's respawn does; the loop resumes with it (docs/faults.md)",
    )
    r.add_argument(
        "--out", help="record to FILE.mcap through the recorder node (or write FILE.npz samples)"
    )
    r.add_argument(
        "--keep-samples",
        type=int,
        default=None,
        metavar="N",
        help="a run of up to N samples keeps them all (its plot draws every sample); a longer one "
        "keeps the newest of them and computes its figures as the samples come, in memory that "
        "does not grow with the scan, and plots their envelope (default 1048576: 52 s at 20 kHz, "
        "77 MB; --out FILE.npz keeps every sample, which it holds)",
    )
    r.add_argument(
        "--plot", help="write a PNG of d_x against the desired path (default: next to --out)"
    )
    r.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    r.add_argument(
        "--max-bag-duration-s",
        type=float,
        default=0.0,
        metavar="S",
        help="--out FILE.mcap: split the recording into files of S s of simulated time each, as "
        "rosbag2 splits a bag: DIR/NAME.mcap becomes the directory DIR/NAME/ of NAME_0.mcap, "
        "NAME_1.mcap, ... and metadata.yaml, which analyze, plot and replay read as one; 0 "
        "(default): one file",
    )
    r.add_argument(
        "--max-bag-size-mb",
        type=float,
        default=0.0,
        metavar="MB",
        help="--out FILE.mcap: split the recording into files of MB megabytes (10^6 bytes) each "
        "(over it by at most a chunk), in the layout of --max-bag-duration-s; 0 (default): one "
        "file",
    )
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.add_argument("--json", action="store_true", help="end with one JSON line of the metrics")
    r.add_argument(
        "--namespace",
        metavar="NS",
        default=None,
        help="ROS namespace of every node of the graph (topics and clock follow it: /NS/drive, "
        "..., "
        "/NS/clock); graphs in different namespaces share a domain",
    )
    r.add_argument(
        "--live",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the scan live to Foxglove (the live_view node, WebSocket on 127.0.0.1:PORT, "
        "default 8765); it prints the URL and the layout to import",
    )
    r.add_argument(
        "--no-intra-process",
        dest="intra_process",
        action="store_false",
        help="composed: every per-sample message through DDS, also between the nodes of this "
        "process (default: intra-process delivery while no subscriber outside the process is "
        "matched, as rclcpp's use_intra_process_comms)",
    )
    r.set_defaults(func=cmd_run)

    a = sub.add_parser("analyze", help="the scan metrics of a recording (.mcap)")
    a.add_argument("file", metavar="FILE.mcap")
    a.add_argument(
        "--frequency",
        type=_positive_float("--frequency"),
        default=None,
        help="scan frequency, Hz, dividing the recording's loop rate (default: from the recording)",
    )
    a.add_argument(
        "--allow-gaps",
        action="store_true",
        help="metrics over the longest stretch without missing samples, instead of refusing a gap",
    )
    a.add_argument("--json", action="store_true")
    a.set_defaults(func=cmd_analyze)

    cc = sub.add_parser(
        "check-controller",
        help="a short scripted scan against a running controller node: pass or fail per rule of "
        "the lock-step contract (docs/protocol.md), and the loop rate it reached",
    )
    cc.add_argument(
        "node",
        metavar="NODE",
        nargs="?",
        help="the controller node's name, e.g. pvpf_controller (not with --scenarios)",
    )
    # --config: the plant the check emulates; with --scenarios the scan and the law (--law, ...)
    _add_scan_args(cc, config="voltage", y_amplitude=5.0, feedforward="closed-loop")
    add_scenario_args(cc)
    cc.add_argument(
        "--samples",
        type=int,
        default=4000,
        help="samples of the scan, 100 to 60000; default 4000",
    )
    cc.add_argument("--namespace", default=None, help="the graph's namespace (topics /NS/...)")
    cc.add_argument(
        "--timeout",
        type=float,
        default=1.0,
        help="s within which a drive must answer its measurement; default 1",
    )
    cc.add_argument(
        "--wait", type=float, default=30.0, help="s to wait for the node to appear; default 30"
    )
    cc.set_defaults(func=cmd_check_controller)

    pl = sub.add_parser(
        "plot", help="PNGs of a recording: d_x against the desired path, the error, the x-y path"
    )
    pl.add_argument("file", metavar="FILE.mcap")
    pl.add_argument("--out", default="plots", help="output directory; default ./plots")
    pl.set_defaults(func=cmd_plot)

    rp = sub.add_parser(
        "replay", help="publish a recording again, with its timing in simulated time"
    )
    rp.add_argument("file", metavar="FILE.mcap")
    rp.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="timing scale (2: twice as fast; 0: as fast as possible)",
    )
    rp.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    rp.add_argument("--topics", nargs="*", default=[], help="only these recorded topics")
    rp.add_argument(
        "--wait-for",
        type=int,
        default=1,
        help="subscribers every replayed topic must have before the first message (0: start at "
        "once); default 1, so that nothing is published before discovery ends",
    )
    rp.add_argument(
        "--wait-timeout",
        type=float,
        default=30.0,
        help="s to wait for them before giving up (exit 2; 0: for ever); default 30",
    )
    rp.set_defaults(func=cmd_replay)

    i = sub.add_parser(
        "identify",
        help="FRFs (H1, coherence) and Table I/II fits from a sweep or multisine recording",
    )
    i.add_argument(
        "file",
        metavar="FILE.mcap",
        help="a recording of `run --waveform sweep|multisine --out ...`",
    )
    i.add_argument(
        "--modes",
        type=int,
        choices=(1, 2),
        default=2,
        help="2: the direct FRF as two close modes (the x/y mode split of the tube), Table I's "
        "parameters for their mean; 1: one second-order mode, as the paper fits; default 2 "
        "(both are printed)",
    )
    i.add_argument(
        "--settle",
        type=float,
        help="s of start transient to skip (default: 5 time constants of the "
        "slowest pole, at least one excitation period)",
    )
    i.add_argument(
        "--order",
        type=int,
        default=4,
        help="closed loop: order of the fitted G_dx (default 4: plant and controller)",
    )
    i.add_argument("--plot", help="PNG of the FRFs with the fits (Figs. 4-5, 22-23)")
    i.add_argument(
        "--save", metavar="JSON", help="write the JSON result to this file (for --ff-fit)"
    )
    i.add_argument(
        "--frf",
        metavar="NPZ",
        help="write the FRF data: f_hz, H[f, out, in] (outputs V_x-, V_y-, d_x um, "
        "d_y um; inputs x+, y+; NaN where not excited), coherence",
    )
    i.add_argument(
        "--force", action="store_true", help="overwrite the files of --save, --plot and --frf"
    )
    i.add_argument("--json", action="store_true", help="print only the JSON result (one line)")
    i.set_defaults(func=cmd_identify)

    rp2 = sub.add_parser(
        "report", help="run the paper's experiments on the emulator: PNG figures and report.md"
    )
    rp2.add_argument("--out", default="report", help="output directory (default: report/)")
    rp2.add_argument(
        "--short", action="store_true", help="short sweeps and scans (CI): every figure, coarse"
    )
    rp2.add_argument(
        "--offline",
        action="store_true",
        help="the offline simulator instead of the ROS 2 graph (the same samples, faster)",
    )
    rp2.add_argument(
        "--voltage-config", default="config/voltage.yaml", help="params YAML of the voltage drive"
    )
    rp2.add_argument(
        "--charge-config", default="config/charge.yaml", help="params YAML of the charge drive"
    )
    rp2.add_argument(
        "--force", action="store_true", help="write into --out even if it holds a report"
    )
    rp2.add_argument("--sweep", metavar="CSV", help="the sweep's figures from this sweep.csv")
    rp2.set_defaults(func=cmd_report)

    _add_image_cli(sub)
    from piezo_scanner.app.sweep_cli import add_sweep_parser

    add_sweep_parser(sub)

    h = sub.add_parser(
        "plot-hysteresis", help="voltage against charge drive, closed loop, like Figs. 18-19"
    )
    h.add_argument("--voltage-config", default="voltage")
    h.add_argument("--charge-config", default="charge")
    h.add_argument(
        "--amplitude", type=float, default=32.0, help="voltage-drive sine amplitude, V; default 32"
    )
    h.add_argument("--frequency", type=float, default=40.0, help="Hz; default 40")
    h.add_argument(
        "--low-frequency", type=float, default=0.5, help="the charge run below f_c, Hz; default 0.5"
    )
    h.add_argument("--out", default="hysteresis", help="output directory; default ./hysteresis")
    h.add_argument("--json", action="store_true")
    h.set_defaults(func=cmd_plot_hysteresis)
    return p


def cmd_design(args) -> int:
    """`piezo-scanner design`: PVPF/PPF pole placement (eqs. 29-50) for the config's plant, poles
    from --poles or the open-loop pair shifted by --shift (rad/s), or IRC (its law.* parameters from
    --law-param, else the config's), discretized at --rate (Hz); prints the design and its
    closed-loop analysis (or JSON). An unstable closed loop is refused (exit 2) unless
    --allow-unstable. Returns 0.
    """
    from piezo_scanner.core.config import get_float, load_params, resolve_config
    from piezo_scanner.core.design_report import design_summary, format_summary
    from piezo_scanner.core.plant import axis_model_from_params
    from piezo_scanner.core.pvpf import shifted_poles

    params = load_params(resolve_config(args.config or args.drive or "voltage"))
    drive = args.drive or params.get("drive", "voltage")
    if args.config and args.drive and params.get("drive", args.drive) != args.drive:
        raise PiezoScannerError(
            f"parameter '--drive': {args.drive} does not match drive: {params.get('drive')} "
            f"of {args.config} (accepted: leave --drive out, or give the config's drive)"
        )
    plant = axis_model_from_params(params, drive)
    law_params = law_params_of(args.law_param)
    if args.controller == "irc":
        for option, given in (("--poles", args.poles), ("--shift", args.shift)):
            if given is not None:
                raise PiezoScannerError(
                    f"parameter '{option}': {given} with --controller irc (accepted: with pvpf "
                    "or ppf; irc takes --law-param feedthrough_factor=F, gain_rad_s=G)"
                )
        law_params = {
            **{k[4:]: v for k, v in params.items() if k.startswith("law.")},
            **law_params,
        }
        poles = None
    elif law_params:
        raise PiezoScannerError(
            f"parameter '--law-param': {args.law_param[0]!r} with --controller "
            f"{args.controller} (accepted: with --controller irc; {args.controller} takes --shift "
            "or --poles)"
        )
    elif args.poles is not None:
        poles = parse_poles(args.poles)
    else:
        shift = args.shift
        if shift is None:
            shift = (
                get_float(params, "controller.shift_rad_s", low=0.0, low_open=True, unit="rad/s")
                if "controller.shift_rad_s" in params
                else 2000.0
            )
        poles = shifted_poles(plant, shift)
    rate = args.rate
    if rate is None:
        rate = (
            get_float(params, "loop_rate_hz", low=1000.0, high=1e6, unit="Hz")
            if "loop_rate_hz" in params
            else 20000.0
        )
    summary = design_summary(
        plant,
        args.controller,
        poles,
        rate,
        args.method,
        rate_name="--rate" if args.rate is not None else "loop_rate_hz",
        law_params=law_params,
    )
    if not args.allow_unstable:
        from piezo_scanner.core.design_report import refuse_unstable

        refuse_unstable(
            summary,
            "--law-param"
            if args.controller == "irc"
            else "--poles"
            if args.poles is not None
            else "--shift"
            if args.shift is not None
            else "controller.shift_rad_s",
        )
    print(finite_json(summary) if args.json else format_summary(summary))
    return 0


def cmd_simulate(args) -> int:
    """`piezo-scanner simulate`: the offline run (no ROS graph) of instrument, controller and raster
    generator; prints the metrics (or JSON), writes --out (.mcap or .npz) and --plot (PNG).
    An unstable closed loop is refused (exit 2) unless --allow-unstable. Returns 0.
    """
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.recordings.write import save_run
    from piezo_scanner.loop.simulator import simulate

    from piezo_scanner.core.config import check_known
    from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, package_defaults

    _refuse_samples_out(args, args.plot)
    spec = _scan_spec(args, shift_rad_s=args.shift)
    cfg = InstrumentConfig.load(args.config, perturb=args.perturb, inject=spec.inject)
    # as the nodes refuse them: unknown keys, wrong types
    check_known(cfg.params, package_defaults(), args.config, also=OTHER_NODE_PARAMS)
    if spec.controller != "off" and not args.allow_unstable:
        _refuse_unstable_law(cfg, spec, args.shift)
    res, metrics = simulate(cfg, spec, args.method)
    if args.out:
        save_run(
            args.out,
            res,
            {**res.meta, "metrics": metrics, "params": cfg.params},
            force=True,
            rate_hz=cfg.rate_hz,
        )
    if args.plot:
        from piezo_scanner.app.plots import plot_scan

        plot_scan(
            args.plot,
            res.t,
            res.d[:, 0],
            res.desired_dx_m,
            f"{cfg.drive} drive, {spec.controller}, feed-forward {spec.feedforward}, "
            f"{spec.amplitude:g} @ {spec.frequency_hz:g} Hz",
            settle_s=metrics.get("window", {}).get("start_s", 0.0),
            metrics=metrics,
        )
    if args.json:
        print(finite_json(metrics))
    elif spec.is_excitation:
        _print_excitation(
            f"{cfg.drive} drive, controller {spec.controller}: {metrics['samples']} samples",
            metrics,
            args.out,
        )
    else:
        _print_metrics(
            f"{cfg.drive} drive, controller {spec.controller}, feed-forward {spec.feedforward}: "
            f"{metrics['samples']} samples ({metrics['method']})",
            metrics,
        )
        if args.out:
            print(f"  samples: {args.out}")
    return 0


def _refuse_unstable_law(cfg, spec, shift_rad_s: float) -> None:
    """The refusal of a scan whose nominal loop is unstable: PVPF and PPF (--shift) and IRC
    (--law-param) by their design summary; a law's class with a linear form by the poles of its
    sampled loop (--law); a law without one is not checked here."""
    from piezo_scanner.core.design_report import design_summary, refuse_unstable

    spec.check(cfg.rate_hz, cfg.rail_V)
    if spec.controller in ("pvpf", "ppf"):
        from piezo_scanner.core.pvpf import shifted_poles

        refuse_unstable(
            design_summary(
                cfg.axis, spec.controller, shifted_poles(cfg.axis, shift_rad_s), cfg.rate_hz
            ),
            "--shift",
        )
    elif spec.controller == "irc":
        refuse_unstable(
            design_summary(cfg.axis, "irc", None, cfg.rate_hz, law_params=spec.law_params),
            "--law-param",
        )
    else:
        import numpy as np

        from piezo_scanner.core.closed_loop import interconnect
        from piezo_scanner.core.discretize import zoh
        from piezo_scanner.instrument.linear import loop_law

        law = loop_law(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
        kd = law.linear_form()
        if kd is None:
            return
        radius = float(
            np.max(np.abs(interconnect(zoh(cfg.axis.state_space(), cfg.dt), kd).poles()))
        )
        if radius >= 1.0:
            raise PiezoScannerError(
                f"parameter '--law': the sampled loop of {spec.controller} on the nominal model is "
                f"unstable: max |z| = {radius:.6f} (accepted: a law whose loop has |z| < 1, or "
                "--allow-unstable to go ahead anyway)"
            )


def _refuse_overwrite(args, plot: str | None = None) -> None:
    """Before the work: ``--out`` and the PNG ``plot`` (``--plot``, or the one `run` writes next to
    ``--out``) are new files, or ``--force`` is given, and their directories can be written."""
    import os

    for option, path in (("--out", args.out), ("--plot", plot)):
        if path and os.path.exists(path) and not args.force:
            auto = option == "--plot" and not args.plot
            raise PiezoScannerError(
                f"parameter '{option}': {path} exists"
                + (f" (the plot of --out {args.out})" if auto else "")
                + " (accepted: a new file, or --force)"
            )
        _refuse_unwritable(option, path)


def _refuse_unwritable(option: str, path: str | None) -> None:
    """A PiezoScannerError naming ``option`` when the file ``path`` cannot be made: the nearest
    directory of it that exists (the writers make the rest) is not writable (a read-only file
    system, no permission)."""
    import os

    if not path:
        return
    if os.path.isdir(path):
        raise PiezoScannerError(
            f"parameter '{option}': {path} is a directory (accepted: a file name)"
        )
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(d) and os.path.dirname(d) != d:
        if os.path.exists(d):
            raise PiezoScannerError(
                f"parameter '{option}': cannot write {path}: {d} is not a directory "
                "(accepted: a path in a writable directory)"
            )
        d = os.path.dirname(d)
    if not os.access(d, os.W_OK | os.X_OK):
        raise PiezoScannerError(
            f"parameter '{option}': cannot write {path}: {d} is not writable (read-only file "
            "system, or no permission) (accepted: a path in a writable directory)"
        )


def _refuse_samples_out(args, plot: str | None = None) -> str:
    """The extension of ``--out`` for the samples of `simulate` and `run`, checked before the
    run; '' without."""
    import os

    _refuse_overwrite(args, plot)
    ext = os.path.splitext(args.out or "")[1].lower()
    if args.out and ext not in (".mcap", ".npz"):
        raise PiezoScannerError(
            f"parameter '--out': {args.out!r} (accepted: a .mcap recording or .npz samples)"
        )
    return ext


def _scan_spec(args, shift_rad_s: float | None = None):
    """The ScanSpec of the options added by :func:`_add_scan_args`, through the node parameters
    they stand for (:func:`piezo_scanner.scan.params.spec_from_params`);
    ``shift_rad_s``: the PVPF shift, rad/s (default: ScanSpec's)."""
    from piezo_scanner.instrument.injection import parse_assignments
    from piezo_scanner.scan.params import spec_from_params
    from piezo_scanner.scan.spec import EXCITATIONS

    excitation = args.waveform in EXCITATIONS
    amplitude = args.amplitude if args.amplitude is not None else (10.0 if excitation else 30.0)
    y_amp = (
        args.y_amplitude
        if args.y_amplitude is not None
        else 0.0
        if excitation
        else args.y_amplitude_default
    )
    p = {
        "scan.amplitude": amplitude,
        "scan.frequency_hz": args.frequency,
        "scan.duration_s": args.duration,
        "scan.waveform": args.waveform,
        "scan.y_amplitude": y_amp,
        "controller.type": args.controller or "pvpf",
        "law": _law_path(args.law),
        **{f"law.{k}": v for k, v in law_params_of(args.law_param).items()},
        "scan.feedforward": args.feedforward
        or ("none" if excitation else args.feedforward_default),
        "perturb": args.perturb,
        **parse_assignments(getattr(args, "inject", "")),
        "scan.band_low_hz": args.band[0],
        "scan.band_high_hz": args.band[1],
        "scan.excite": args.excite,
        "scan.period_samples": args.period_samples,
        "scan.harmonics": args.harmonics,
        "scan.ff_model": args.ff_model,
    }
    if args.ff_fit:
        import os

        # absolute: node processes of `run --processes` read it too
        p["scan.ff_model"], p["scan.ff_fit_file"] = "fitted", os.path.abspath(args.ff_fit)
    if shift_rad_s is not None:
        p["controller.shift_rad_s"] = shift_rad_s
    return spec_from_params(
        p, endless_s=0.0
    )  # --duration 0 is refused as it is, not taken for endless


def _law_path(path: str | None) -> str:
    """``--law`` as the nodes take it: a FILE.py:CLASS with the file's absolute path (node
    processes read it too); '' without."""
    import os

    if not path:
        return ""
    module, sep, cls = path.rpartition(":")
    if sep and module.endswith(".py"):
        return f"{os.path.abspath(module)}:{cls}"
    return path


def _print_excitation(head: str, metrics: dict, out: str | None) -> None:
    ex = metrics["excitation"]
    print(
        f"{head}: {ex['waveform']} on {ex['excite']}, {ex['amplitude']:g} peak, "
        f"{ex['band_hz'][0]:g}-{ex['band_hz'][1]:g} Hz, {ex['lines']} lines every "
        f"{ex['line_spacing_hz']:.3g} Hz"
    )
    print(f"  FRFs and fits: piezo-scanner identify {out or 'FILE.mcap (record it with --out)'}")


def _print_metrics(head: str, metrics: dict) -> None:
    tr, h = metrics["tracking"], metrics["harmonics_db"]
    fmt = lambda v: "n/a" if v is None else f"{v:+.1f} dB"  # noqa: E731
    print(head)
    if tr["rms_central80_pct"] is None:
        print(f"  tracking: n/a ({tr.get('reason', 'no scan line')})")
    else:
        print(
            f"  tracking: RMS {tr['rms_central80_pct']:.4f} % (central 80 % of {tr['lines']} "
            f"scan lines, turnaround to turnaround), peak {tr['peak_pct']:.4f} % of range"
        )
    print(
        f"  harmonics: h21 {fmt(h['h21'])}, h23 {fmt(h['h23'])} (relative to DC"
        + (f"; n/a: {h['reason']}" if h.get("reason") else "")
        + ")"
    )
    w = metrics["window"]
    hw = metrics["hysteresis_width_pct"]
    print(
        f"  hysteresis width {'n/a' if hw is None else f'{hw:.2f} %'} (d_x against the linear "
        f"instrument's), d_x-against-drive loop {metrics['io_loop_width_pct']:.2f} % (with the "
        "linear phase lag)"
    )
    print(
        f"  saturated samples "
        f"{metrics['saturated_samples']}, steady-state window from {w['start_s']:.3f} s "
        f"({w['periods']} period{'s' if w['periods'] != 1 else ''}"
        f"{'' if w['steady_state'] else ', NOT settled: run longer'})"
    )


def cmd_run(args) -> int:
    """`piezo-scanner run`: the scan through the ROS 2 graph (lock-step, simulated time), composed
    or one process per node, recorded to --out (.mcap by the recorder node, or .npz); prints
    the metrics. Returns 130 when interrupted (partial results kept), 3 when the recording
    misses samples or has no summary, else 0.
    """
    import os

    import numpy as np

    from piezo_scanner.recordings.bagset import LIMITS, check_limit, set_dir
    from piezo_scanner.recordings.write import save_run
    from piezo_scanner.ros.run_graph import run_composed, run_processes

    if args.respawn and not args.processes:
        raise PiezoScannerError(
            "parameter '--respawn': without --processes (accepted: with --processes: composed in "
            "one process, the nodes cannot die alone)"
        )
    split = {
        name: check_limit(name, getattr(args, name), "--" + name.replace("_", "-"))
        for name in LIMITS
    }
    spec = _scan_spec(args)
    plot = args.plot or (
        os.path.splitext(args.out)[0] + ".png" if args.out and not spec.is_excitation else None
    )
    ext = _refuse_samples_out(args, plot)
    record = args.out if ext == ".mcap" else None
    # the recording as it is read: the file, or the directory of a split one
    recording = set_dir(record) if record and any(split.values()) else record
    for name, value in split.items():
        if value and not record:
            option = "--" + name.replace("_", "-")
            raise PiezoScannerError(
                f"parameter '{option}': {value:g} without a recording (accepted: with --out "
                "FILE.mcap, or 0)"
            )
    if recording != record and os.path.exists(recording) and not args.force:
        raise PiezoScannerError(
            f"parameter '--out': {recording} exists (the directory of the split recording of "
            f"--out {record}) (accepted: a new path, or --force)"
        )
    from piezo_scanner.loop.run_record import KEEP_SAMPLES

    keep = KEEP_SAMPLES if args.keep_samples is None else args.keep_samples
    if not 1 <= keep <= 1 << 30:
        raise PiezoScannerError(
            f"parameter '--keep-samples': {keep} (accepted: an integer in [1, {1 << 30}])"
        )
    if ext == ".npz":  # it holds every sample: all are kept
        keep = 1 << 62
    run = (run_processes if args.processes else run_composed)(
        args.config,
        spec,
        progress=not args.quiet,
        record=record,
        force=args.force,
        **split,
        namespace=args.namespace,
        live_port=args.live,
        **({"respawn": args.respawn} if args.processes else {"intra_process": args.intra_process}),
        keep_samples=keep,
    )
    m = run.metrics
    loop_gaps = run.statuses.get("loop_gaps", {})
    if run.statuses.get("restarts"):
        m["restarts"] = run.statuses["restarts"]
    if any(loop_gaps.values()):
        m["loop_gaps"] = loop_gaps
    mode = "one process per node" if args.processes else "composed in one process"
    if args.out and not record:
        meta = {
            "spec": {k: getattr(spec, k) for k in spec.__dataclass_fields__},
            "config": args.config,
            "mode": mode,
            "metrics": m,
        }
        save_run(args.out, run.result, meta)
    checked = record and _checked_by_the_recorder(m, recording, loop_gaps, spec)
    if record and not checked:
        from piezo_scanner.recordings.read import load

        try:
            got = load(recording)
        except (
            PiezoScannerError
        ) as exc:  # a recorder killed before its first chunk: nothing to read
            m["recording"] = {
                "samples": 0,
                "missing": m["samples"],
                "recovered": True,
                "error": str(exc),
            }
        else:
            m["messages"] = got.counts
            m["gaps"] = {
                t: len(g)
                for t, g in got.metadata.get("piezo_scanner.recording", {}).get("gaps", {}).items()
            }
            smp = got.samples()
            missing = _missing_from_recording(smp.gaps, loop_gaps) + max(0, m["samples"] - smp.n)
            # the samples it holds whole: a drive and a measurement each
            held = int(np.count_nonzero(np.isfinite(smp.u[:, 0]) & np.isfinite(smp.m[:, 0])))
            m["recording"] = {
                "samples": held,
                "span": smp.n,
                "missing": missing,
                "recovered": got.recovered,
            }
            resets = run.statuses.get("resets", 0)
            if resets:
                # the plant's reset service: the recording holds more than one run under the same
                # sample indices (analyze refuses it); the figures above are the last run's
                m["recording"]["resets"] = resets
            if "tracking" in m and not missing and held == m["samples"] and not resets:
                # run-time changes: the regimes analyze finds in the recording, with its figures
                from piezo_scanner.recordings.analysis import regimes_of

                regimes_of(m, got, smp)
            del got, smp  # (its arrays: not held while the plot is drawn)
    # the recorder's disk filled up (its line is above): composed, its status says so; as a
    # process of its own, it exits 3 (spin.EXIT_DISK_FULL)
    disk_full = record and (
        run.statuses.get("recorder", {}).get("disk_full")
        or args.processes
        and run.statuses["exit_codes"].get("recorder") == 3
    )
    if disk_full:
        m["recording"]["error"] = f"cannot write {recording}: the disk is full"
        if m["recording"]["samples"] == 0 and os.path.isfile(record):
            os.unlink(record)  # not one complete chunk: nothing to read
            m["recording"]["removed"] = True
    if disk_full and plot and _same_disk(plot, record):
        plot = None  # no PNG cut short on the full disk
    if plot and m.get("samples", 0) > 0:
        from piezo_scanner.app.plots import plot_envelope, plot_scan

        title = (
            f"graph ({mode}): {spec.controller}, feed-forward {spec.feedforward}, "
            f"{spec.amplitude:g} @ {spec.frequency_hz:g} Hz"
        )
        from piezo_scanner.loop.run_record import PLOT_SAMPLES_MAX, envelope_of

        settle_s = m.get("window", {}).get("start_s", 0.0)
        envelope = run.envelope
        if envelope is None and len(run.result.t) > PLOT_SAMPLES_MAX:
            t = run.result.t
            rate = 1.0 / (t[1] - t[0])
            period = int(round(rate / spec.frequency_hz))
            envelope = envelope_of(run.result.d[:, 0], run.result.desired_dx_m, rate, period)
        try:
            if envelope is not None:  # a long run: the band between its min and max per bin
                plot_envelope(plot, envelope, title, settle_s, m)
            else:
                plot_scan(
                    plot,
                    run.result.t,
                    run.result.d[:, 0],
                    run.result.desired_dx_m,
                    title,
                    settle_s=settle_s,
                    metrics=m,
                )
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            if os.path.exists(plot):
                os.unlink(plot)  # never a PNG cut short
            if not disk_full:
                raise
            plot = None  # the full disk is said below, once
    head = (
        f"graph ({mode}): {m['samples']} samples, real-time factor {m['real_time_factor']:.2f} "
        f"(loop; {m['real_time_factor_with_startup']:.2f} with start-up), wall {m['wall_s']:.1f} s"
        + (" - INTERRUPTED, partial results kept" if run.interrupted else "")
    )
    if spec.is_excitation:
        _print_excitation(head, m, recording)
    elif "tracking" in m:
        _print_metrics(head, m)
    else:
        print(head + " (less than one period: no metrics)")
    for r in run.statuses.get("restarts", []):
        print(
            f"  node {r['node']} ended by {r['ended_by']} at sample {r['sample']}: started again "
            "(--respawn)"
        )
    if any(loop_gaps.values()):
        print(
            "  samples the loop ran without a message (a node gone; the plant drives zero "
            "without a controller): "
            + "; ".join(f"{t} {_runs_text(runs)}" for t, runs in loop_gaps.items() if runs)
        )
    ways = [
        (name, st["intra_process"], st["through_dds"])
        for name, st in run.statuses.items()
        if "intra_process" in st
    ]
    if ways:
        print(
            "  per-sample messages intra-process / through DDS: "
            + ", ".join(f"{name} {a} / {b}" for name, a, b in ways)
        )
    if args.out:
        print(f"  samples: {recording or args.out}" + (f", plot: {plot}" if plot else ""))
    if record:
        r = m["recording"]
        print(
            f"  recording: {r['samples']} of {m['samples']} samples "
            + ("checked by the recorder as it wrote" if r.get("checked") else "joined by index")
            + (f", messages {m['messages']}, gaps {m['gaps']}" if "messages" in m else "")
        )
    print_senders(m)
    print_regimes("run", m)
    if run.last_sample_at is not None:
        import time

        # from the loop's last sample to here: finishing, checking and measuring the run, the plot
        m["after_loop_s"] = time.monotonic() - run.last_sample_at
        print(f"  after the loop: {m['after_loop_s']:.2f} s (finish, check, figures, plot)")
    if args.json:
        print(finite_json(m))
    if run.interrupted:
        return 130
    if record and (m["recording"]["missing"] or m["recording"]["recovered"] or disk_full):
        r = m["recording"]
        if disk_full:
            kept = (
                "it held no complete chunk: removed"
                if r.get("removed")
                else f"it holds {r['samples']} of the {m['samples']} samples the loop ran, "
                "readable up to its last complete chunk"
            )
            print(
                f"piezo-scanner run: the disk of {recording} is full: {kept}"
                + ("" if plot else "; no plot written")
                + "; the metrics above are the loop's own",
                file=sys.stderr,
            )
            return EXIT_INCOMPLETE
        unfinished = ", no summary: the recorder did not finish the file" if r["recovered"] else ""
        print(
            f"piezo-scanner run: {recording} holds {r['samples']} of the {m['samples']} samples "
            f"the loop ran ({r['missing']} missing{unfinished}): the recorder ended early or lost "
            "messages; the metrics above are the loop's own",
            file=sys.stderr,
        )
        return EXIT_INCOMPLETE
    return 0


def _same_disk(a: str, b: str) -> bool:
    """Whether the files ``a`` and ``b`` would be on the same file system (their directories')."""
    import os

    try:
        dirs = [os.path.dirname(os.path.abspath(p)) for p in (a, b)]
        return os.stat(dirs[0]).st_dev == os.stat(dirs[1]).st_dev
    except OSError:
        return True


def _checked_by_the_recorder(m: dict, recording: str, loop_gaps: dict, spec) -> bool:
    """A complete run whose recording holds every sample by the recorder's own check as it wrote
    (its ``piezo_scanner.recording`` record: no gap, every sample of drive and measurement) and
    changed nothing while it ran (no ``scan.*`` or ``controller.*`` parameter event): ``m`` gets
    what reading the file back would give it (its messages, gaps, samples and one regime), and
    True. Else False, ``m`` untouched: the recording is read back."""
    from piezo_scanner.recordings.analysis import regime_entry
    from piezo_scanner.recordings.read import recorded_summary
    from piezo_scanner.recordings.regimes import REGIME_PREFIXES

    if "tracking" not in m or m.get("interrupted") or any(loop_gaps.values()):
        return False
    quick = recorded_summary(recording)
    if quick is None:
        return False
    rec = quick["metadata"].get("piezo_scanner.recording") or {}
    graph = quick["metadata"].get("piezo_scanner.graph") or {}
    n = m["samples"]
    per_sample = {t.rsplit("/", 1)[-1]: t for t in rec.get("samples", {})}
    if set(per_sample) < {"drive", "measurement"} or any(
        rec["samples"][per_sample[t]] < n or rec["gaps"].get(per_sample[t])
        for t in ("drive", "measurement")
    ):
        return False
    for e in graph.get("parameter_events") or []:
        if any(k.startswith(REGIME_PREFIXES) for k in e.get("changed", {})):
            return False
    m["messages"] = quick["counts"]
    m["gaps"] = {t: len(g) for t, g in rec["gaps"].items()}
    m["recording"] = {
        "samples": n,
        "span": n,
        "missing": 0,
        "recovered": False,
        "checked": "by the recorder as it wrote (no gap, every sample; `analyze` reads it back)",
    }
    m["regimes"] = [regime_entry(0, n - 1, "start", {}, spec.controller != "off", m)]
    return True


def _missing_from_recording(gaps: dict, loop_gaps: dict) -> int:
    """The samples of the recording's ``gaps`` (topic -> [(a, b), ...]) that the loop sent: those
    not in its own ``loop_gaps`` (the same form; samples for which no message was sent)."""
    out = 0
    for topic, runs in gaps.items():
        sent = [(a, b) for a, b in loop_gaps.get(topic, [])]
        for a, b in runs:
            out += b - a + 1 - sum(max(0, min(b, d) - max(a, c) + 1) for c, d in sent)
    return out


def _runs_text(runs) -> str:
    """'3776, 9000-9002' of [[3776, 3776], [9000, 9002]] (at most 5 runs, then how many more)."""
    text = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs[:5])
    return text + (f" and {len(runs) - 5} more" if len(runs) > 5 else "")


def _existing_file(path: str) -> str:
    """``path``, when it is a file or a split recording (its directory: bagset.is_split), or a
    PiezoScannerError when it is not: a directory (naming the recordings it holds), or not there."""
    import os

    from piezo_scanner.core.errors import not_a_file_text
    from piezo_scanner.recordings.bagset import is_split

    if not os.path.isfile(path) and not is_split(path):
        raise PiezoScannerError(not_a_file_text(path, "FILE", "an .mcap recording", ".mcap"))
    return path


def cmd_check_controller(args) -> int:
    """Exit 0 when the controller keeps every rule, 1 when it breaks one, 2 on bad arguments or
    no such node."""
    from piezo_scanner.core.config import cfg_path
    from piezo_scanner.ros.check_controller import check_controller

    if args.scenarios is not None:
        return check_scenarios(args, _scan_spec(args))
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


def print_senders(m: dict) -> None:
    """The lines of the figures' messages that were not the loop's own, and of the samples the
    plant drove zero (a controller fault), when there are any."""
    from piezo_scanner.recordings.analysis import unread_text

    if unread_text(m):
        print(f"  {unread_text(m)}")
    zero = m.get("zero_driven") or []
    if zero:
        n = sum(b - a + 1 for a, b in zero)
        shown = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zero[:8])
        more = f", ... ({len(zero)} runs)" if len(zero) > 8 else ""
        print(
            f"  driven zero by the plant (no drive within timeout_s, a controller fault): {n} "
            f"sample(s): {shown}{more}"
        )


def cmd_analyze(args) -> int:
    """`piezo-scanner analyze`: the scan metrics of a recording (.mcap), printed or as JSON;
    with --allow-gaps over its longest stretch without missing samples. Returns 0.
    """
    from piezo_scanner.recordings.analysis import analyze

    m = analyze(_existing_file(args.file), args.frequency, allow_gaps=args.allow_gaps)
    if m["skipped"]:
        a, b = m["skipped"]["kept"]
        print(
            f"{args.file}: {m['skipped']['text']}: metrics over samples {a}-{b} only "
            "(--allow-gaps)",
            file=sys.stderr,
        )
    if args.json:
        print(finite_json(m))
        return 0
    if "tracking" in m:
        _print_metrics(
            f"{args.file}: {m['samples']} samples, real-time factor {m['real_time_factor']:.2f}", m
        )
    elif "excitation" in m:
        print(
            f"{args.file}: {m['samples']} samples of a {m['excitation'].get('waveform')}: no scan "
            f"metrics; FRFs and fits: piezo-scanner identify {args.file}"
        )
    else:
        print(f"{args.file}: {m['samples']} samples (less than one period: no metrics)")
    print(
        f"  messages: {m['messages']}; copies after the first valid one: {m['duplicates']}; "
        f"non-finite (rejected): {m['rejected']}"
    )
    print(
        f"  gaps: {m['gaps']}"
        + ("  (recovered file: read up to its last complete chunk)" if m["recovered"] else "")
    )
    print_senders(m)
    if not m["parameters_from"].startswith("config"):
        print(f"  instrument parameters: {m['parameters_from']}")
    print_regimes(args.file, m)
    return 0


def print_regimes(name: str, m: dict) -> None:
    """The warning of a run that mixes regimes (run-time changes), and a line for each."""
    if not m.get("warning"):
        return
    print(f"{name}: warning: {m['warning']}", file=sys.stderr)
    for r in m["regimes"]:
        t = r.get("tracking")
        rms = (
            "shorter than a period"
            if not t
            else f"RMS error {t['rms_central80_pct']:.4f} %"
            if t["rms_central80_pct"] is not None
            else f"RMS error n/a ({t.get('reason')})"
        )
        on = "on" if r["controller_enabled"] else "off"
        print(
            f"  regime {r['first_sample']}-{r['last_sample']} ({r['started_by']}; "
            f"controller {on}): {rms}"
        )


def cmd_replay(args) -> int:
    """`piezo-scanner replay`: publish a recording again with its timing in simulated time,
    scaled by --rate (0: as fast as possible). Returns 130 when interrupted, else 0.
    """
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.spin import StopFlag, spin_nodes
    from piezo_scanner.ros.replay_node import Replay
    from piezo_scanner.ros.ros_io import init_context

    _existing_file(args.file)
    if not (args.rate >= 0 and math.isfinite(args.rate)):
        raise PiezoScannerError(
            f"parameter '--rate': {args.rate} (accepted: a number >= 0; 0 = as fast as possible)"
        )
    if not 0 <= args.wait_for <= 100:
        raise PiezoScannerError(f"parameter '--wait-for': {args.wait_for} (accepted: 0 to 100)")
    if not (math.isfinite(args.wait_timeout) and 0 <= args.wait_timeout <= 86400):
        raise PiezoScannerError(
            f"parameter '--wait-timeout': {args.wait_timeout:g} (accepted: 0 to 86400 s)"
        )
    ctx = init_context([])
    stop = StopFlag(ctx)
    node = Replay(
        context=ctx,
        parameter_overrides=[
            Parameter("file", value=args.file),
            Parameter("rate", value=float(args.rate)),
            Parameter("loop", value=bool(args.loop)),
            Parameter("topics", value=list(args.topics) or [""]),
            Parameter("wait_for_subscribers", value=int(args.wait_for)),
            Parameter("wait_timeout_s", value=float(args.wait_timeout)),
        ],
    )
    try:
        spin_nodes([node], ctx, should_stop=lambda: stop.stopped or node.done)
        node.finish()
    finally:
        stop.restore()
        node.destroy_node()
        ctx.try_shutdown()
    if node.gave_up:
        print(
            f"piezo-scanner replay: error: parameter '--wait-for': no {args.wait_for} "
            f"subscriber(s) on every replayed topic within {args.wait_timeout:g} s (accepted: "
            "start the listeners first, or --wait-for 0)",
            file=sys.stderr,
        )
        return 2
    print(f"replayed {node.published} messages" + (" (interrupted)" if stop.stopped else ""))
    return 130 if stop.stopped else 0


def cmd_identify(args) -> int:
    """`piezo-scanner identify`: H1 FRFs, coherence and the Table I/II fits (closed loop: a
    G_dx of --order) of a sweep or multisine recording; printed or as JSON, optionally
    saved (--save JSON, --plot PNG, --frf NPZ). Returns 0.
    """
    from piezo_scanner.app.plots import plot_frf
    from piezo_scanner.ident.identify import format_identification, identify, load_experiment

    import os

    if not 1 <= args.order <= 12:
        raise PiezoScannerError(f"parameter '--order': {args.order} (accepted: [1, 12])")
    for option, path in (("--save", args.save), ("--plot", args.plot), ("--frf", args.frf)):
        if path and os.path.exists(path) and not args.force:
            raise PiezoScannerError(
                f"parameter '{option}': {path} exists (accepted: a new file, or --force)"
            )
        _refuse_unwritable(option, path)
    exp = load_experiment(args.file)
    ident = identify(exp, modes=args.modes, settle_s=args.settle, order=args.order)
    doc = ident.as_dict()
    doc["file"] = args.file
    if args.save:
        with open(args.save, "w", encoding="utf-8") as fh:
            fh.write(finite_json(doc, indent=1) + "\n")
    if args.plot:
        plot_frf(ident, args.plot, f"{args.file}: H1 FRFs and fits")
    if args.frf:
        import numpy as np

        np.savez(
            args.frf,
            f_hz=ident.frf.f_hz,
            H=ident.frf.H,
            coherence=ident.frf.coherence,
            outputs=np.array(ident.frf.outputs),
            inputs=np.array(ident.frf.inputs),
            records=ident.frf.records,
        )
    if args.json:
        print(finite_json(doc))
        return 0
    print(f"{args.file}:")
    print(format_identification(ident, exp.cfg.axis if not exp.closed_loop else None))
    if not exp.closed_loop:
        print("  (errors against the parameters the emulator ran with, from the recording)")
    for what, path in (("plot", args.plot), ("JSON", args.save), ("FRF data", args.frf)):
        if path:
            print(f"  {what}: {path}")
    return 0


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


def cmd_plot(args) -> int:
    """`piezo-scanner plot`: PNGs of a recording in --out; prints their paths. Returns 0."""
    import os

    from piezo_scanner.app.plots import plot_recording

    _refuse_unwritable("--out", os.path.join(args.out, "plot.png"))
    for f in plot_recording(_existing_file(args.file), args.out):
        print(f)
    return 0


def cmd_plot_hysteresis(args) -> int:
    """`piezo-scanner plot-hysteresis`: voltage against charge drive, closed-loop sine
    (Figs. 18-19): hysteresis widths (%) printed (or JSON), hysteresis.png in --out.
    Returns 0.
    """
    import os

    from piezo_scanner.app.hysteresis_comparison import hysteresis_comparison, last_period
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.app.plots import plot_loops

    vc, qc = InstrumentConfig.load(args.voltage_config), InstrumentConfig.load(args.charge_config)
    if vc.drive != "voltage" or qc.drive != "charge":
        raise PiezoScannerError(
            "parameter '--voltage-config'/'--charge-config': need a voltage and a charge config"
        )
    _check_hysteresis_args(args, vc)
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


def _check_hysteresis_args(args, vc) -> None:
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


def _join_negative_values(argv: list[str]) -> list[str]:
    """`--poles -2030+5337j,...` would read as an option to argparse: glue it to its flag."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--poles":
            nxt = next(it, None)
            out.append(a if nxt is None else f"--poles={nxt}")
        else:
            out.append(a)
    return out


def _remove_cut_short(paths: list[str], since: float) -> list[str]:
    """After a failed write (a full disk): remove the files of ``paths`` (and the temporary
    ``.part.npz`` of an .npz; in a directory of ``paths``, its files written after ``since``, s
    since the epoch) that were left cut short: an .mcap that reads no message, a .png
    without its IEND chunk, an .npz or .json that does not parse, an empty file. The files removed.
    """
    import os

    removed = []
    for path in paths:
        files = [path, path + ".part.npz"]
        if os.path.isdir(path):
            files = [e.path for e in os.scandir(path) if e.is_file()]
        for p in files:
            if not os.path.isfile(p) or os.path.getmtime(p) < since - 1.0:
                continue  # not written by this command
            ext = os.path.splitext(p)[1].lower()
            try:
                with open(p, "rb") as fh:
                    size = os.fstat(fh.fileno()).st_size
                    fh.seek(max(0, size - 12))
                    tail = fh.read()
                if p.endswith(".part.npz") or size == 0:
                    cut = True
                elif ext == ".mcap":  # kept when it reads up to a complete chunk, as a killed run's
                    cut = not tail.endswith(b"\x89MCAP0\r\n") and not _reads_a_chunk(p)
                elif ext == ".png":
                    cut = not tail.endswith(b"IEND\xaeB`\x82")
                elif ext == ".json":
                    with open(p, encoding="utf-8") as fh:
                        json.load(fh)
                    cut = False
                elif ext == ".npz":
                    import zipfile

                    cut = zipfile.ZipFile(p).testzip() is not None
                else:
                    cut = False
            except Exception:  # noqa: BLE001 - unreadable: cut short
                cut = True
            if cut:
                try:
                    os.unlink(p)
                    removed.append(p)
                except OSError:
                    pass
    return removed


def _reads_a_chunk(path: str) -> bool:
    """Whether the MCAP file ``path``, cut short, still reads a message (recover=True)."""
    from piezo_scanner.recordings.mcap_reader import iter_raw

    try:
        return next(iter(iter_raw(path, recover=True)), None) is not None
    except Exception:  # noqa: BLE001 - nothing readable
        return False


def main(argv: list[str] | None = None) -> int:
    """Run `piezo-scanner` on ``argv`` (default sys.argv[1:]); the exit code: the handler's, 2 for
    bad input (a PiezoScannerError or ValueError, or an output that cannot be written: what
    was cut short is removed, a recording that reads up to a chunk kept), 4 for a node that died
    (NodeDied), 130 when interrupted. Usage errors exit 2 from the parser.
    """
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    import time

    started = time.time()
    try:
        return args.func(args)
    except NodeDied as exc:
        print(f"piezo-scanner {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_NODE_DIED
    except (PiezoScannerError, ValueError) as exc:
        print(f"piezo-scanner {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # an output that cannot be written (a read-only directory, a full disk)
        from piezo_scanner.core.errors import os_error_text

        outputs = [
            (k, getattr(args, k))
            for k in ("out", "plot", "save", "frf")
            if isinstance(getattr(args, k, None), str)
        ]
        names = ", ".join(f"--{k} {v}" for k, v in outputs)
        removed = _remove_cut_short([v for _, v in outputs], started)
        print(
            f"piezo-scanner {args.command}: error: "
            f"{os_error_text(exc, f'an output ({names})' if names else '')}"
            + (f"; removed what was cut short: {', '.join(removed)}" if removed else ""),
            file=sys.stderr,
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"piezo-scanner {args.command}: interrupted", file=sys.stderr)
        return 130


# --- piezo-scanner image
# -------------------------------------------------------------------------------


def _add_image_cli(subparsers):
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


def _check_image_args(args, cfg) -> tuple[int, int]:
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
    from piezo_scanner.scan.spec import MAX_DURATION_S, ScanSpec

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
    _refuse_overwrite(args)
    return args.lines, cols


def cmd_image(args) -> int:
    """`piezo-scanner image`: the images of the three cases, a table (case, RMS error, edge
    ripple), a PNG."""
    from piezo_scanner.app.afm_image import corrugation_hz, image_cases
    from piezo_scanner.instrument.instrument import InstrumentConfig

    cfg = InstrumentConfig.load(args.config)
    rows, cols = _check_image_args(args, cfg)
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


if __name__ == "__main__":
    sys.exit(main())
