"""What the commands share: their exit codes, JSON without NaN, the scan of the options, the
refusals of an output that exists or cannot be written, and the printed figures.
"""

from __future__ import annotations

import argparse
import json
import math
import re

from piezo_scanner.core.errors import PiezoScannerError

EXIT_USAGE = 2


EXIT_INCOMPLETE = 3  # `run`: the recording misses samples the loop ran


EXIT_NODE_DIED = 4  # `run --processes`: a node of the graph died (a signal, an error) mid-scan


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


def positive_float(name: str):
    """An argparse type: a finite number > 0, refused naming ``name``."""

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


def refuse_unstable_law(cfg, spec, shift_rad_s: float) -> None:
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


def refuse_overwrite(args, plot: str | None = None) -> None:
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
        refuse_unwritable(option, path)


def refuse_unwritable(option: str, path: str | None) -> None:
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


def refuse_samples_out(args, plot: str | None = None) -> str:
    """The extension of ``--out`` for the samples of `simulate` and `run`, checked before the
    run; '' without."""
    import os

    refuse_overwrite(args, plot)
    ext = os.path.splitext(args.out or "")[1].lower()
    if args.out and ext not in (".mcap", ".npz"):
        raise PiezoScannerError(
            f"parameter '--out': {args.out!r} (accepted: a .mcap recording or .npz samples)"
        )
    return ext


def scan_spec(args, shift_rad_s: float | None = None):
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
        "law": law_path(args.law),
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


def law_path(path: str | None) -> str:
    """``--law`` as the nodes take it: a FILE.py:CLASS with the file's absolute path (node
    processes read it too); '' without."""
    import os

    if not path:
        return ""
    module, sep, cls = path.rpartition(":")
    if sep and module.endswith(".py"):
        return f"{os.path.abspath(module)}:{cls}"
    return path


def print_excitation(head: str, metrics: dict, out: str | None) -> None:
    """The summary of a frequency-response run and how to get its FRFs."""
    ex = metrics["excitation"]
    print(
        f"{head}: {ex['waveform']} on {ex['excite']}, {ex['amplitude']:g} peak, "
        f"{ex['band_hz'][0]:g}-{ex['band_hz'][1]:g} Hz, {ex['lines']} lines every "
        f"{ex['line_spacing_hz']:.3g} Hz"
    )
    print(f"  FRFs and fits: piezo-scanner identify {out or 'FILE.mcap (record it with --out)'}")


def print_metrics(head: str, metrics: dict) -> None:
    """The scan's figures as `simulate`, `run` and `analyze` print them."""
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


def existing_file(path: str) -> str:
    """``path``, when it is a file or a split recording (its directory: bagset.is_split), or a
    PiezoScannerError when it is not: a directory (naming the recordings it holds), or not there."""
    import os

    from piezo_scanner.core.errors import not_a_file_text
    from piezo_scanner.recordings.bagset import is_split

    if not os.path.isfile(path) and not is_split(path):
        raise PiezoScannerError(not_a_file_text(path, "FILE", "an .mcap recording", ".mcap"))
    return path
