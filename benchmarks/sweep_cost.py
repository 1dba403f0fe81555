"""The cost of the tracking-error sweep (`piezo-scanner sweep`): a cell on the block path against
the same cell stepped sample by sample (`run_cell`'s scan with simulate's method 'block' and
'stepped'), alternated run by run, medians; and with ``--full`` the whole default sweep (864
cells) from a process pool and from a local dask cluster, one after the other.

    python -m benchmarks.sweep_cost [--repeats 5] [--full] [--workers 2] [--blas-threads]

The cells run with one BLAS thread, as the sweep runs them; ``--blas-threads`` measures the
cells of this process with OpenBLAS's default threads instead.
"""

from __future__ import annotations

import argparse
import statistics
import time

CELLS = (  # (law, feed-forward, line rate Hz, mass): a long and a short cell
    ("pvpf", "closed-loop", 5.0, 1.0),
    ("pvpf", "closed-loop", 40.0, 0.95),
    ("off", "closed-loop", 40.0, 0.95),
)


def cell_cost(repeats: int = 5) -> list[dict]:
    """Per cell of CELLS: samples, and the median wall time (s) of `simulate` on each path."""
    from piezo_scanner.core.config import load_params, resolve_config
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop import sweep
    from piezo_scanner.loop.simulator import simulate

    grid = sweep.SweepGrid(load_params(resolve_config("voltage")))
    out = []
    for law, ff, f, p in CELLS:
        cell = sweep.Cell(law, ff, f, p)
        cfg = InstrumentConfig.from_params(grid.params, perturb=p)
        duration = sweep.cell_duration_s(cfg, sweep.cell_spec(grid, cell, 1.0), grid.periods)
        spec = sweep.cell_spec(grid, cell, duration)
        times = {"block": [], "stepped": []}
        simulate(cfg, spec, "block")  # warm-up: imports, the shaping's table
        for _ in range(repeats):
            for method in times:
                t0 = time.perf_counter()
                _, m = simulate(cfg, spec, method)
                times[method].append(time.perf_counter() - t0)
        out.append(
            {
                "cell": f"{law}, ff {ff}, {f:g} Hz, x{p:g}",
                "samples": m["samples"],
                **{k: statistics.median(v) for k, v in times.items()},
            }
        )
    return out


def full_sweep(workers: int) -> dict:
    """Wall time (s) of the default 864-cell sweep from a process pool and a local dask cluster of
    ``workers`` processes (the cluster's start included), and whether both tables agree."""
    from distributed import Client, LocalCluster

    from piezo_scanner.app.cli.sweep import one_blas_thread, process_pool
    from piezo_scanner.core.config import load_params, resolve_config
    from piezo_scanner.loop import sweep

    grid = sweep.SweepGrid(load_params(resolve_config("voltage")))
    out = {}
    t0 = time.perf_counter()
    with one_blas_thread(), process_pool(workers) as pool:
        pooled = sweep.run_sweep(grid, pool)
    out["pool_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with (
        LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        dasked = sweep.run_sweep(grid, client.get_executor())
    out["dask_s"] = time.perf_counter() - t0
    strip = lambda rows: [{k: v for k, v in r.items() if k != "cell_s"} for r in rows]  # noqa: E731
    out["same_tables"] = strip(pooled) == strip(dasked)
    out["cells"] = len(pooled)
    out["cells_by_method"] = {
        m: sum(r["method"] == m for r in pooled) for m in ("block", "stepped")
    }
    out["cell_s_by_method"] = {
        m: sum(r["cell_s"] for r in pooled if r["method"] == m) for m in ("block", "stepped")
    }
    return out


def main(argv=None) -> int:
    """Print the per-cell table (and with --full the whole sweep's wall times)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--full", action="store_true", help="also the whole default sweep, twice")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--blas-threads",
        action="store_true",
        help="the cells of this process with OpenBLAS's own threads (default: one, as the sweep)",
    )
    a = ap.parse_args(argv)
    if not a.blas_threads:  # before numpy loads
        import os

        from piezo_scanner.app.cli.sweep import ONE_THREAD

        os.environ.update(ONE_THREAD)
    print("| cell | samples | block (ms) | stepped (ms) | stepped / block |")
    print("|---|---|---|---|---|")
    for r in cell_cost(a.repeats):
        print(
            f"| {r['cell']} | {r['samples']} | {r['block'] * 1e3:.1f} | {r['stepped'] * 1e3:.1f} | "
            f"{r['stepped'] / r['block']:.1f} |"
        )
    if a.full:
        f = full_sweep(a.workers)
        print(
            f"full sweep, {f['cells']} cells ({f['cells_by_method']}): process pool of "
            f"{a.workers} {f['pool_s']:.1f} s, local dask cluster of {a.workers} "
            f"{f['dask_s']:.1f} s; the same tables: {f['same_tables']}; cell time summed by path "
            + ", ".join(f"{k} {v:.1f} s" for k, v in f["cell_s_by_method"].items())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
