"""`piezo-scanner run`: the graph doing a scan, composed or one process per node, recorded, measured
and checked against its recording.
"""

from __future__ import annotations

import sys

from piezo_scanner.app.cli.common import (
    EXIT_INCOMPLETE,
    finite_json,
    print_excitation,
    print_metrics,
    refuse_samples_out,
    scan_spec,
)
from piezo_scanner.app.cli.recordings import print_regimes, print_senders
from piezo_scanner.core.errors import PiezoScannerError, is_disk_full
from piezo_scanner.recordings.completeness import checked_by_the_recorder, missing_from_recording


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
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.ros.processes import run_processes

    if args.transport is not None:  # before the run's first participant reads the profile
        from piezo_scanner.ros.transport import select_transport

        select_transport(args.transport)
    if args.respawn and not args.processes:
        raise PiezoScannerError(
            "parameter '--respawn': without --processes (accepted: with --processes: composed in "
            "one process, the nodes cannot die alone)"
        )
    split = {
        name: check_limit(name, getattr(args, name), "--" + name.replace("_", "-"))
        for name in LIMITS
    }
    spec = scan_spec(args)
    plot = args.plot or (
        os.path.splitext(args.out)[0] + ".png" if args.out and not spec.is_excitation else None
    )
    ext = refuse_samples_out(args, plot)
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
    checked = record and checked_by_the_recorder(m, recording, loop_gaps, spec)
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
            missing = missing_from_recording(smp.gaps, loop_gaps) + max(0, m["samples"] - smp.n)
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
    # process of its own, it exits 3 (lifecycle.EXIT_DISK_FULL)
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
    if disk_full and plot and same_disk(plot, record):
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
        print_excitation(head, m, recording)
    elif "tracking" in m:
        print_metrics(head, m)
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
            + "; ".join(f"{t} {runs_text(runs)}" for t, runs in loop_gaps.items() if runs)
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


def same_disk(a: str, b: str) -> bool:
    """Whether the files ``a`` and ``b`` would be on the same file system (their directories')."""
    import os

    try:
        dirs = [os.path.dirname(os.path.abspath(p)) for p in (a, b)]
        return os.stat(dirs[0]).st_dev == os.stat(dirs[1]).st_dev
    except OSError:
        return True


def runs_text(runs) -> str:
    """'3776, 9000-9002' of [[3776, 3776], [9000, 9002]] (at most 5 runs, then how many more)."""
    text = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs[:5])
    return text + (f" and {len(runs) - 5} more" if len(runs) > 5 else "")
