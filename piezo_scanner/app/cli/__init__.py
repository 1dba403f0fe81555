"""`piezo-scanner`: the command line of the emulated tube scanner.

Every error a user can cause (bad argument, bad config value, infeasible pole
request) ends in one line naming the parameter and the accepted range, and exit
code 2; never in a traceback. `run` exits 3 when its recording misses samples the
loop ran (a full disk included), 4 when a node process of `run --processes` died
mid-scan (without --respawn), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys

from piezo_scanner.app.cli.common import EXIT_NODE_DIED, EXIT_USAGE, positive_float
from piezo_scanner.app.cli.design import cmd_design, cmd_simulate
from piezo_scanner.app.cli.lab import (
    add_image_cli,
    cmd_check_controller,
    cmd_plot_hysteresis,
    cmd_report,
)
from piezo_scanner.app.cli.recordings import cmd_analyze, cmd_identify, cmd_plot, cmd_replay
from piezo_scanner.app.cli.run import cmd_run
from piezo_scanner.app.cli.scenarios import add_scenario_args
from piezo_scanner.core.errors import NodeDied, PiezoScannerError
from piezo_scanner.recordings.cut_short import remove_cut_short


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: same form as ours
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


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
        type=positive_float("--shift"),
        help="shift the open-loop pole pair left by this much, as a double pair, rad/s "
        "(default: controller.shift_rad_s of the config, else 2000)",
    )
    g.add_argument(
        "--poles", help="four closed-loop poles, rad/s, comma-separated, e.g. -2030.1+5337.3j,..."
    )
    d.add_argument(
        "--rate",
        type=positive_float("--rate"),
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
        "--shift", type=positive_float("--shift"), default=2000.0, help="PVPF pole shift, rad/s"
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
    r.add_argument(
        "--transport",
        choices=("default", "data_sharing"),
        default=None,
        help="Fast DDS between processes, for this run and its node processes: default (the "
        "shared-memory transport) or data_sharing (Fast DDS's data-sharing delivery; "
        "docs/protocol.md, Transports); default: what PIEZO_SCANNER_TRANSPORT names, else default",
    )
    r.set_defaults(func=cmd_run)

    a = sub.add_parser("analyze", help="the scan metrics of a recording (.mcap)")
    a.add_argument("file", metavar="FILE.mcap")
    a.add_argument(
        "--frequency",
        type=positive_float("--frequency"),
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

    add_image_cli(sub)
    from piezo_scanner.app.cli.sweep import add_sweep_parser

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


# the offline simulations run with one BLAS thread: their block products are small, and OpenBLAS's
# threads cost more than they give (a 100 s simulate takes about 3 times as long with two)
ONE_BLAS_THREAD = ("simulate", "image")


def main(argv: list[str] | None = None) -> int:
    """:func:`run_command`; a process whose own ROS node could not be torn down (Fast DDS blocked:
    ros.lifecycle.destroy_within) exits at once with the code, its output flushed."""
    code = run_command(argv)
    life = sys.modules.get("piezo_scanner.ros.lifecycle")
    if life is not None and life.teardown_stuck():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code if isinstance(code, int) else 1)
    return code


def run_command(argv: list[str] | None = None) -> int:
    """Run `piezo-scanner` on ``argv`` (default sys.argv[1:]); the exit code: the handler's, 2 for
    bad input (a PiezoScannerError or ValueError, or an output that cannot be written: what
    was cut short is removed, a recording that reads up to a chunk kept), 4 for a node that died
    (NodeDied), 130 when interrupted. Usage errors exit 2 from the parser.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if next((a for a in argv if not a.startswith("-")), None) in ONE_BLAS_THREAD:
        import os

        from piezo_scanner.app.cli.sweep import ONE_THREAD

        for k, v in ONE_THREAD.items():  # before numpy loads (the values given kept)
            os.environ.setdefault(k, v)
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(argv))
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
        removed = remove_cut_short([v for _, v in outputs], started)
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
