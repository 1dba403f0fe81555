"""`piezo-scanner design` and `simulate`: the controller's design, and the offline run."""

from __future__ import annotations

from piezo_scanner.app.cli.common import (
    finite_json,
    law_params_of,
    parse_poles,
    print_excitation,
    print_metrics,
    refuse_samples_out,
    refuse_unstable_law,
    scan_spec,
)
from piezo_scanner.core.errors import PiezoScannerError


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
    from piezo_scanner.core.config import check_known
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.chunked import EnvelopeSink, Keep, simulate_chunked
    from piezo_scanner.loop.run_record import PLOT_SAMPLES_MAX, envelope_of
    from piezo_scanner.recordings.write import RunRecording, save_run
    from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, package_defaults

    refuse_samples_out(args, args.plot)
    spec = scan_spec(args, shift_rad_s=args.shift)
    cfg = InstrumentConfig.load(args.config, perturb=args.perturb, inject=spec.inject)
    # as the nodes refuse them: unknown keys, wrong types
    check_known(cfg.params, package_defaults(), args.config, also=OTHER_NODE_PARAMS)
    if spec.controller != "off" and not args.allow_unstable:
        refuse_unstable_law(cfg, spec, args.shift)
    # by chunks, in memory bounded whatever the scan's length: an .mcap --out is written as the
    # samples come; every sample is kept only for an .npz --out, and for the plot of a run short
    # enough to plot sample by sample; a longer one is plotted as its envelope
    n = int(round(spec.duration_s * cfg.rate_hz))
    wide = args.plot and n > PLOT_SAMPLES_MAX
    streamed = bool(args.out) and args.out.lower().endswith(".mcap")
    writers: list = []  # the .mcap being written

    def sinks(n):
        for w in writers:  # the block path left the linear range: the run again, stepped
            w.abandon()
        writers.clear()
        out = []
        if (args.out and not streamed) or (args.plot and not wide):
            out.append(Keep(n))
        if streamed:
            writers.append(RunRecording(args.out, n, cfg.rate_hz, spec.feedforward))
            out.append(writers[-1])
        if wide and (streamed or not args.out):
            out.append(EnvelopeSink(n, int(round(cfg.rate_hz / spec.frequency_hz))))
        return out

    try:
        run = simulate_chunked(cfg, spec, args.method, sinks)
    except BaseException:
        for w in writers:  # (what was written reads up to its last complete chunk)
            w.abandon()
        raise
    metrics = run.metrics
    kept = next((s for s in run.sinks if isinstance(s, Keep)), None)
    res = (
        kept.result(run.saturated_samples, run.rejected_inputs, run.method, run.meta)
        if kept is not None
        else None
    )
    if streamed:
        writers[0].finish({**run.meta, "metrics": metrics, "params": cfg.params})
    elif args.out:
        save_run(
            args.out,
            res,
            {**res.meta, "metrics": metrics, "params": cfg.params},
            force=True,
            rate_hz=cfg.rate_hz,
        )
    if args.plot:
        from piezo_scanner.app.plots import plot_envelope, plot_scan

        title = (
            f"{cfg.drive} drive, {spec.controller}, feed-forward {spec.feedforward}, "
            f"{spec.amplitude:g} @ {spec.frequency_hz:g} Hz"
        )
        settle_s = metrics.get("window", {}).get("start_s", 0.0)
        if wide:  # the band between the min and the max per bin
            env = next((s for s in run.sinks if isinstance(s, EnvelopeSink)), None)
            envelope = (
                env.arrays(cfg.rate_hz)
                if env is not None
                else envelope_of(
                    res.d[:, 0],
                    res.desired_dx_m,
                    cfg.rate_hz,
                    int(round(cfg.rate_hz / spec.frequency_hz)),
                )
            )
            plot_envelope(args.plot, envelope, title, settle_s, metrics)
        else:
            plot_scan(
                args.plot, res.t, res.d[:, 0], res.desired_dx_m, title, settle_s, metrics=metrics
            )
    if args.json:
        print(finite_json(metrics))
    elif spec.is_excitation:
        print_excitation(
            f"{cfg.drive} drive, controller {spec.controller}: {metrics['samples']} samples",
            metrics,
            args.out,
        )
    else:
        print_metrics(
            f"{cfg.drive} drive, controller {spec.controller}, feed-forward {spec.feedforward}: "
            f"{metrics['samples']} samples ({metrics['method']})",
            metrics,
        )
        if args.out:
            print(f"  samples: {args.out}")
    return 0
