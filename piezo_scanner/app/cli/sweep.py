"""`piezo-scanner sweep`: the tracking-error study of :mod:`piezo_scanner.loop.sweep` from
the command line: the options, the executor (a process pool over this machine's cores, or a
dask.distributed cluster given its address), the progress bar, and the outputs (the results CSV,
the two figures, the laws side by side)."""

from __future__ import annotations

import contextlib
import os
import sys
import time

from piezo_scanner.core.errors import PiezoScannerError, refuse


def _floats(option: str):
    def conv(text: str) -> tuple:
        out = []
        for item in text.split(","):
            item = item.strip()
            try:
                out.append(float(item))
            except ValueError:
                raise PiezoScannerError(
                    f"parameter '{option}': cannot read {item!r} (accepted: comma-separated "
                    "numbers, e.g. 5,40,125)"
                ) from None
        return tuple(out)

    return conv


def _names(text: str) -> tuple:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def add_sweep_parser(sub) -> None:
    """Add the `sweep` subcommand to the subparsers ``sub`` of `piezo-scanner`."""
    from piezo_scanner.loop import sweep

    p = sub.add_parser(
        "sweep",
        help="tracking error (e_max, e_rms in %% of range) against line rate and resonance shift, "
        "per law and feed-forward (docs/sweep.md)",
    )
    p.add_argument("--config", default="voltage", help="params YAML (or voltage | charge | ...)")
    p.add_argument(
        "--laws",
        default=",".join(sweep.LAWS),
        help=f"comma-separated: off | pvpf | ppf | irc | MODULE:CLASS | FILE.py:CLASS; default "
        f"{','.join(sweep.LAWS)}",
    )
    p.add_argument(
        "--feedforwards",
        default=",".join(sweep.FEEDFORWARDS),
        help="comma-separated: none | open-loop | closed-loop (under off: the plant's inverse); "
        f"default {','.join(sweep.FEEDFORWARDS)}",
    )
    p.add_argument(
        "--line-rates",
        default=",".join(f"{f:g}" for f in sweep.LINE_RATES_HZ),
        help="comma-separated line rates (the triangle's frequency), Hz, each dividing the loop "
        f"rate; default {','.join(f'{f:g}' for f in sweep.LINE_RATES_HZ)}",
    )
    p.add_argument(
        "--perturbs",
        default=",".join(f"{m:g}" for m in sweep.PERTURBS),
        help="comma-separated masses: the resonance frequency times each, in [0.5, 1.5]; default "
        f"{','.join(f'{m:g}' for m in sweep.PERTURBS)}",
    )
    p.add_argument(
        "--amplitude", type=float, default=sweep.AMPLITUDE, help="triangle amplitude, V; default 30"
    )
    p.add_argument(
        "--periods",
        type=int,
        default=sweep.PERIODS,
        help=f"scan periods measured after the loop settled; default {sweep.PERIODS}",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=sweep.THRESHOLD_PCT,
        help="the error (e_max, %% of range) of the line rate and shift figures; default 1",
    )
    p.add_argument(
        "--at-line-rate",
        type=float,
        default=None,
        help="line rate of the resonance-shift figure, Hz; default 40 (or the grid's nearest)",
    )
    run = p.add_mutually_exclusive_group()
    run.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes of the pool; default: this machine's cores; 1: in this process",
    )
    run.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run the cells on a dask.distributed scheduler (tcp://HOST:8786), or 'local' for a "
        "local cluster of --dask-workers processes",
    )
    p.add_argument(
        "--dask-workers", type=int, default=None, help="with --dask local; default: cores"
    )
    p.add_argument("--out", default="sweep", help="output directory; default ./sweep")
    p.add_argument("--force", action="store_true", help="write into --out even if it holds a sweep")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the cells --out's sweep.csv already holds (of the same grid settings)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the laws table as one JSON object")
    p.set_defaults(func=cmd_sweep)


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# one BLAS thread per process: a cell's matrices are small, and OpenBLAS's threads cost more than
# they give (a cell takes about 6 times as long with them on a 2-core machine; dask's nanny sets
# the same for its workers)
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def one_blas_thread():
    """The environment of ONE_THREAD (the values given already kept) while inside: it reaches the
    processes started then, and this one if numpy is not loaded yet."""
    old = {k: os.environ.get(k) for k in ONE_THREAD}
    for k, v in ONE_THREAD.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def process_pool(n: int):
    """A pool of ``n`` worker processes started fresh (spawn), so that they read ONE_THREAD (start
    the pool inside :func:`one_blas_thread`)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))


class Progress:
    """A progress bar on ``stream``: redrawn in place on a terminal, a line every tenth of the
    cells otherwise."""

    def __init__(self, stream=None, width: int = 30):
        stream = sys.stderr if stream is None else stream
        self.stream, self.width, self.t0 = stream, width, time.monotonic()
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.last_tenth = -1

    def __call__(self, done: int, total: int, row) -> None:
        el = time.monotonic() - self.t0
        frac = done / total if total else 1.0
        eta = f", {el / frac - el:.0f} s left" if 0 < frac < 1 else ""
        bar = "#" * int(frac * self.width) + "." * (self.width - int(frac * self.width))
        text = f"[sweep] [{bar}] {done}/{total} cells, {el:.0f} s{eta}"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done == total else ""))
            self.stream.flush()
        elif int(frac * 10) != self.last_tenth:
            self.last_tenth = int(frac * 10)
            print(text, file=self.stream, flush=True)


def executor_for(args):
    """(executor, what to close after) for the options: a dask client's executor, a process pool,
    or (None, None) for this process."""
    if args.dask:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise PiezoScannerError(
                "parameter '--dask': dask.distributed is not installed (accepted: pip install -r "
                "requirements.txt, or --workers N)"
            ) from None
        if args.dask == "local":
            n = args.dask_workers or cores()
            if n < 1:
                refuse("--dask-workers", n, "a whole number >= 1")
            cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
            return client.get_executor(), (client, cluster)
        try:
            client = Client(args.dask, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise PiezoScannerError(
                f"parameter '--dask': no dask scheduler at {args.dask!r} ({exc}) (accepted: the "
                "address of a running scheduler, tcp://HOST:PORT, or 'local')"
            ) from None
        return client.get_executor(), (client,)
    n = args.workers if args.workers is not None else cores()
    if n < 1:
        refuse("--workers", n, "a whole number >= 1")
    if n == 1:
        return None, None
    pool = process_pool(n)
    return pool, (pool,)


def _close(things) -> None:
    """Shut a process pool down, close a dask client and the local cluster it started."""
    from concurrent.futures import Executor

    for t in things or ():
        if isinstance(t, Executor):
            t.shutdown(wait=True, cancel_futures=True)
        else:
            t.close()


def cmd_sweep(args) -> int:
    """`piezo-scanner sweep`: every cell of the grid, the results (sweep.csv, written as cells
    finish), the figures error_vs_line_rate.png and error_vs_shift.png and the laws side by side
    (laws.json, printed) in --out. Returns 0."""
    with one_blas_thread():
        return _sweep(args)


def _sweep(args) -> int:
    from piezo_scanner.app import sweep_report
    from piezo_scanner.core.config import check_known, load_params, resolve_config
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop import sweep
    from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, package_defaults

    csv_path = os.path.join(args.out, "sweep.csv")
    if os.path.exists(csv_path) and not (args.force or args.resume):
        raise PiezoScannerError(
            f"parameter '--out': {args.out} holds a sweep (accepted: a new directory, --force, or "
            "--resume)"
        )
    params = load_params(resolve_config(args.config))
    check_known(params, package_defaults(), args.config, also=OTHER_NODE_PARAMS)
    laws = tuple(_law_path(x) for x in _names(args.laws))
    grid = sweep.SweepGrid(
        params,
        laws=laws,
        feedforwards=_names(args.feedforwards),
        line_rates_hz=_floats("--line-rates")(args.line_rates),
        perturbs=_floats("--perturbs")(args.perturbs),
        amplitude=args.amplitude,
        periods=args.periods,
    )
    grid.check()
    if not (args.threshold > 0):
        refuse("--threshold", args.threshold, "a number > 0, % of range")
    if args.at_line_rate is not None and args.at_line_rate not in grid.line_rates_hz:
        refuse("--at-line-rate", args.at_line_rate, "one of --line-rates")
    executor, close = executor_for(args)
    progress = None if args.no_progress else Progress()
    t0 = time.monotonic()
    try:
        rows = sweep.run_sweep(
            grid, executor, csv_path, progress, resume=args.resume, config_name=args.config
        )
    finally:
        _close(close)
    wall = time.monotonic() - t0
    cfg = InstrumentConfig.from_params(params)
    table = sweep.laws_table(
        rows,
        cfg,
        grid.shift_rad_s,
        grid.law_params,
        args.threshold,
        at_line_rate_hz=args.at_line_rate,
    )
    at = table[0]["at_line_rate_hz"]
    figs = [
        sweep_report.plot_error_vs_line_rate(
            os.path.join(args.out, "error_vs_line_rate.png"), rows, args.threshold
        ),
        sweep_report.plot_error_vs_shift(
            os.path.join(args.out, "error_vs_shift.png"), rows, at, args.threshold
        ),
    ]
    ran = {"block": 0, "stepped": 0}
    for r in rows:
        ran[r["method"]] = ran.get(r["method"], 0) + 1
    summary = {
        "cells": len(rows),
        "wall_s": wall,
        "cells_by_method": ran,
        "cell_s_sum": sum(r["cell_s"] for r in rows),
        "runner": f"dask {args.dask}" if args.dask else f"{args.workers or cores()} processes",
        "laws": table,
        "results": csv_path,
        "figures": figs,
    }
    with open(os.path.join(args.out, "laws.json"), "w", encoding="utf-8") as fh:
        fh.write(finite_json(summary, indent=1))
    if args.json:
        print(finite_json(summary))
    else:
        print(sweep_report.laws_markdown(table))
        print(
            f"sweep: {len(rows)} cells ({ran.get('block', 0)} block, {ran.get('stepped', 0)} "
            f"stepped) in {wall:.1f} s ({summary['runner']}); {csv_path}, " + ", ".join(figs)
        )
    return 0


def finite_json(obj, indent: int | None = None) -> str:
    """``obj`` as JSON, a NaN or infinity (not JSON) as null."""
    import json
    import math

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.dumps(clean(obj), indent=indent, allow_nan=False, default=str)


def _law_path(law: str) -> str:
    """A FILE.py:CLASS with the file's absolute path (workers read it too)."""
    module, sep, cls = law.rpartition(":")
    if sep and module.endswith(".py"):
        return f"{os.path.abspath(module)}:{cls}"
    return law
