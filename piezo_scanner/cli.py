"""`piezo-scanner`: the command line of the emulated tube scanner.

Every error a user can cause (bad argument, bad config value, infeasible pole
request) ends in one line naming the parameter and the accepted range, and exit
code 2; never in a traceback.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from .errors import PiezoScannerError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: same form as ours
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def parse_poles(text: str) -> list[complex]:
    """'-2030.1+5337.3j, -2030.1-5337.3j, ...' -> complex poles (rad/s); 'i' is read as 'j'."""
    poles = []
    for item in text.replace(" ", "").replace("i", "j").split(","):
        if not item:
            continue
        try:
            poles.append(complex(item))
        except ValueError:
            raise PiezoScannerError(
                f"parameter '--poles': cannot read {item!r} (accepted: comma-separated complex numbers "
                "in rad/s, e.g. \"-2030.1+5337.3j,-2030.1-5337.3j,-2030.1+5337.3j,-2030.1-5337.3j\")") from None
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


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="piezo-scanner", description="Emulated piezoelectric tube scanner (Bhikkaji et al., 2007).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("design", help="PVPF/PPF pole placement with closed-loop analysis (eqs. 29-50)")
    d.add_argument("--drive", choices=("voltage", "charge"), default="voltage",
                   help="voltage drive (Table I) or charge drive (Table II); default voltage")
    d.add_argument("--config", help="ROS 2 params YAML with the plant (default: config/<drive>.yaml)")
    d.add_argument("--controller", choices=("pvpf", "ppf"), default="pvpf", help="default pvpf")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--shift", type=_positive_float("--shift"),
                   help="shift the open-loop pole pair left by this much, as a double pair, rad/s "
                        "(default: controller.shift_rad_s of the config, else 2000)")
    g.add_argument("--poles", help="four closed-loop poles, rad/s, comma-separated, e.g. -2030.1+5337.3j,...")
    d.add_argument("--rate", type=_positive_float("--rate"), default=None,
                   help="loop rate, Hz, in [1000, 1e6] (default: loop_rate_hz of the config, else 20000)")
    d.add_argument("--method", choices=("zoh", "tustin"), default="zoh", help="controller discretization")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.set_defaults(func=cmd_design)
    return p


def cmd_design(args) -> int:
    from .config import get_float, load_params, resolve_config
    from .design_report import design_summary, format_summary
    from .plant import axis_model_from_params
    from .pvpf import shifted_poles

    params = load_params(resolve_config(args.config or args.drive))
    plant = axis_model_from_params(params, args.drive)
    if args.poles is not None:
        poles = parse_poles(args.poles)
    else:
        shift = args.shift
        if shift is None:
            shift = get_float(params, "controller.shift_rad_s", low=0.0, low_open=True, unit="rad/s") \
                if "controller.shift_rad_s" in params else 2000.0
        poles = shifted_poles(plant, shift)
    rate = args.rate
    if rate is None:
        rate = get_float(params, "loop_rate_hz", low=1000.0, high=1e6, unit="Hz") if "loop_rate_hz" in params \
            else 20000.0
    summary = design_summary(plant, args.controller, poles, rate, args.method,
                             rate_name="--rate" if args.rate is not None else "loop_rate_hz")
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        return args.func(args)
    except PiezoScannerError as exc:
        print(f"piezo-scanner {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"piezo-scanner {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
