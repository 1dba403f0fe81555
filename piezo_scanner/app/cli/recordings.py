"""The commands on recordings: `analyze`, `replay`, `identify` and `plot`."""

from __future__ import annotations

import math
import sys

from piezo_scanner.app.cli.common import (
    existing_file,
    finite_json,
    print_metrics,
    refuse_unwritable,
)
from piezo_scanner.core.errors import PiezoScannerError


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

    m = analyze(existing_file(args.file), args.frequency, allow_gaps=args.allow_gaps)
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
        print_metrics(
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

    from piezo_scanner.ros.lifecycle import StopFlag, destroy_within, init_context
    from piezo_scanner.ros.replay_node import Replay
    from piezo_scanner.ros.spin import spin_nodes

    existing_file(args.file)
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
        destroy_within([node], ctx)  # (bounded: a Fast DDS teardown can block for ever)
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
    import os

    from piezo_scanner.app.plots import plot_frf
    from piezo_scanner.ident.identify import format_identification, identify, load_experiment

    if not 1 <= args.order <= 12:
        raise PiezoScannerError(f"parameter '--order': {args.order} (accepted: [1, 12])")
    for option, path in (("--save", args.save), ("--plot", args.plot), ("--frf", args.frf)):
        if path and os.path.exists(path) and not args.force:
            raise PiezoScannerError(
                f"parameter '{option}': {path} exists (accepted: a new file, or --force)"
            )
        refuse_unwritable(option, path)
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


def cmd_plot(args) -> int:
    """`piezo-scanner plot`: PNGs of a recording in --out; prints their paths. Returns 0."""
    import os

    from piezo_scanner.app.plots import plot_recording

    refuse_unwritable("--out", os.path.join(args.out, "plot.png"))
    for f in plot_recording(existing_file(args.file), args.out):
        print(f)
    return 0
