"""The tracking-error study: e_max and e_rms (% of range) against the line rate and the resonance
shift, per control law and feed-forward.

A *cell* of the grid is one offline run of :func:`piezo_scanner.loop.simulator.simulate`
(the block path where the loop stays linear, the stepped path where hysteresis or a law without a
linear form needs it) with the options of `piezo-scanner simulate`:

    --controller LAW --feedforward FF --frequency LINE_RATE --perturb MASS --amplitude A
    --duration (settling + PERIODS periods)

so that a cell's figures are those `simulate` prints for the same options, bit for bit. The
figures are the project's tracking metric (:func:`piezo_scanner.scan.metrics.tracking`):
``e_rms_pct`` the RMS error over the central 80 % of each scan line, ``e_max_pct`` the largest
|error| over the whole lines, both in % of the desired peak-to-peak range, over the complete lines
after the loop settled (docs/sweep.md).

The line rate is the triangle's frequency (one trace and one retrace per period), the convention of
Zou et al. (Asian J. Control 6(2), 2004) and of the paper's 40 Hz scans. The resonance shift is the
added mass of the paper's Figs. 9 and 17: the resonance frequency times ``perturb`` (0.95).

This module is pure (no rclpy, no matplotlib): the grid and its checks, a cell's run
(:func:`run_cell`), the whole sweep through any :class:`concurrent.futures.Executor`
(:func:`run_sweep`), the results file (CSV, written as cells finish), and the derived figures:
:func:`line_rate_at` (the line rate at 1 % error), :func:`largest_tolerated_shift`,
:func:`damping_db`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.controller import MODES, law_class
from piezo_scanner.core.errors import PiezoScannerError, refuse
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.paths import path_models, settle_time_s
from piezo_scanner.scan.spec import FEEDFORWARDS as ALL_FF
from piezo_scanner.scan.spec import ScanSpec

LAWS = ("off", "pvpf", "ppf", "irc")
FEEDFORWARDS = ("none", "closed-loop")
# 12 line rates from 5 Hz up, each dividing the 20 kHz loop rate (150 Hz does not: 133.3 samples)
LINE_RATES_HZ = (5.0, 8.0, 10.0, 16.0, 20.0, 25.0, 40.0, 50.0, 80.0, 100.0, 125.0, 160.0)
# 9 masses: the resonance frequency times 1.00 .. 0.80 (the paper's added mass: 0.95)
PERTURBS = (1.0, 0.975, 0.95, 0.925, 0.9, 0.875, 0.85, 0.825, 0.8)
AMPLITUDE = 30.0  # V: the paper's triangle (Figs. 6-9, 14-17)
PERIODS = 4  # whole scan periods measured after the loop settled
THRESHOLD_PCT = 1.0  # the error of "the line rate at 1 % error"
AT_LINE_RATE_HZ = 40.0  # the line rate of the resonance-shift study: the paper's
METRICS = ("e_max_pct", "e_rms_pct")
PAPER_PERTURB = 0.95  # the paper's added mass (Figs. 9, 17)

# the columns of the results file, in order
COLUMNS = (
    "law",
    "feedforward",
    "line_rate_hz",
    "perturb",
    "shift_pct",
    "e_rms_pct",
    "e_max_pct",
    "lines",
    "h21_db",
    "method",
    "samples",
    "duration_s",
    "saturated_samples",
    "rejected_inputs",
    "cell_s",
    "simulate_args",
    "grid_key",
)


@dataclass(frozen=True)
class Cell:
    """One point of the grid: a law, a feed-forward, a line rate (Hz) and a mass (the resonance
    frequency's factor)."""

    law: str
    feedforward: str
    line_rate_hz: float
    perturb: float

    @property
    def key(self) -> tuple:
        """(law, feed-forward, line rate, mass): the cell's place in a results table."""
        return (self.law, self.feedforward, float(self.line_rate_hz), float(self.perturb))


@dataclass
class SweepGrid:
    """The grid of a sweep and the settings every cell shares.

    ``params``: the instrument's parameters (a loaded params file, as
    :func:`piezo_scanner.core.config.load_params` gives them), shipped to each cell so that a
    worker on another host needs no file. ``laws``: pvpf | ppf | irc | off or a law's class
    (MODULE:CLASS, FILE.py:CLASS with an absolute path). ``feedforwards``: none | open-loop |
    closed-loop; 'closed-loop' under 'off' is the shaping of the loop 'off' closes, the plant:
    simulate's 'open-loop'. ``amplitude``: the triangle's, V (or uC under charge drive);
    ``periods``: the scan periods measured after the settling time; ``shift_rad_s``: the pole
    shift of pvpf and ppf, rad/s; ``law_params``: per law (irc, a law's class), its law.*
    values by name, as `simulate --law-param` takes them (a law not in it: its defaults).
    """

    params: dict
    laws: tuple = LAWS
    feedforwards: tuple = FEEDFORWARDS
    line_rates_hz: tuple = LINE_RATES_HZ
    perturbs: tuple = PERTURBS
    amplitude: float = AMPLITUDE
    periods: int = PERIODS
    shift_rad_s: float = 2000.0
    law_params: dict = field(default_factory=dict)

    def cells(self) -> list[Cell]:
        """Every cell, in the grid's order (law, feed-forward, line rate, mass)."""
        return [
            Cell(law, ff, float(f), float(p))
            for law in self.laws
            for ff in self.feedforwards
            for f in self.line_rates_hz
            for p in self.perturbs
        ]

    def key(self) -> str:
        """A digest of what every cell shares (parameters and settings): the rows of a results
        file are taken up again (``resume``) only under the same key."""
        doc = {
            "params": self.params,
            "amplitude": float(self.amplitude),
            "periods": int(self.periods),
            "shift_rad_s": float(self.shift_rad_s),
            "law_params": self.law_params,
        }
        text = json.dumps(doc, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def check(self) -> None:
        """A one-line ConfigError naming the option (as `piezo-scanner sweep` spells it) and what it
        accepts, for a grid no sweep can run."""

        cfg = InstrumentConfig.from_params(self.params)
        rate = cfg.rate_hz
        for option, values in (
            ("--laws", self.laws),
            ("--feedforwards", self.feedforwards),
            ("--line-rates", self.line_rates_hz),
            ("--perturbs", self.perturbs),
        ):
            if len(values) == 0:
                refuse(option, "", "a comma-separated list of one value or more")
            if len(set(values)) != len(values):
                refuse(option, ",".join(map(str, values)), "a list without repeated values")
        for law in self.laws:
            if law not in MODES and ":" not in str(law):
                refuse("--laws", law, " | ".join(MODES) + ", or a law's class MODULE:CLASS")
            if law != "off":
                law_class(law, "--laws")
        for ff in self.feedforwards:
            if ff not in ALL_FF:
                refuse("--feedforwards", ff, " | ".join(ALL_FF))
        for f in self.line_rates_hz:
            if not (isinstance(f, (int, float)) and math.isfinite(f) and 0 < f <= rate / 4):
                refuse("--line-rates", f, f"(0, {rate / 4:g}] Hz, each dividing the loop rate")
            per = rate / f
            if abs(per - round(per)) > 1e-9 * per:
                refuse(
                    "--line-rates",
                    f,
                    f"line rates that divide the loop rate {rate:g} Hz (a whole number of samples "
                    "per period, e.g. 125 or 160, not 150)",
                )
        for p in self.perturbs:
            if not (isinstance(p, (int, float)) and math.isfinite(p) and 0.5 <= p <= 1.5):
                refuse("--perturbs", p, "[0.5, 1.5], the factor on the resonance frequency")
        if not (math.isfinite(self.amplitude) and 0 < self.amplitude <= 10 * cfg.rail_V):
            refuse("--amplitude", self.amplitude, f"(0, {10 * cfg.rail_V:g}] in the drive's unit")
        if not (isinstance(self.periods, int) and 1 <= self.periods <= 100):
            refuse("--periods", self.periods, "a whole number in [1, 100]")
        # each (law, feed-forward) once, on the nominal plant, as simulate checks its options
        for law in self.laws:
            for ff in self.feedforwards:
                f0 = self.line_rates_hz[0]
                spec = cell_spec(self, Cell(law, ff, f0, 1.0), 1.0 / f0)
                try:
                    spec.check(rate, cfg.rail_V)
                    if ff != "none":
                        from piezo_scanner.scan.reference import ReferenceGenerator

                        ReferenceGenerator(cfg, spec)  # a law without the form the shaping needs
                except PiezoScannerError as exc:
                    raise PiezoScannerError(
                        f"parameter '--feedforwards': {ff!r} with the law {law!r}: {exc}"
                    ) from None


def feedforward_run(law: str, feedforward: str) -> str:
    """The feed-forward `simulate` runs for the grid's ``feedforward`` under ``law``: 'closed-loop'
    under 'off' shapes with the loop 'off' closes, the plant (simulate's 'open-loop')."""
    return "open-loop" if (law == "off" and feedforward == "closed-loop") else feedforward


def cell_spec(grid: SweepGrid, cell: Cell, duration_s: float):
    """The ScanSpec `simulate` runs for ``cell`` over ``duration_s``."""

    return ScanSpec(
        amplitude=float(grid.amplitude),
        frequency_hz=float(cell.line_rate_hz),
        duration_s=float(duration_s),
        controller=cell.law,
        feedforward=feedforward_run(cell.law, cell.feedforward),
        shift_rad_s=float(grid.shift_rad_s),
        perturb=float(cell.perturb),
        law_params=dict(grid.law_params.get(cell.law, {})),
    )


def cell_duration_s(cfg, spec, periods: int) -> float:
    """The run of a cell: the settling time of its loop
    (:func:`piezo_scanner.scan.paths.settle_time_s`) rounded up to whole scan periods,
    then ``periods`` periods, s (a whole number of samples)."""

    P = int(round(cfg.rate_hz / spec.frequency_hz))
    settle_periods = math.ceil(settle_time_s(cfg, spec) * cfg.rate_hz / P - 1e-9)
    return (settle_periods + periods) * P / cfg.rate_hz


def simulate_args(grid_config: str, spec) -> str:
    """The options of `piezo-scanner simulate` that run the same scan as a cell."""
    args = [
        f"--config {grid_config}" if grid_config else "",
        f"--{'law' if ':' in spec.controller else 'controller'} {spec.controller}",
        f"--feedforward {spec.feedforward}",
        f"--frequency {spec.frequency_hz:g}",
        f"--perturb {spec.perturb!r}",
        f"--amplitude {spec.amplitude!r}",
        f"--duration {spec.duration_s!r}",
    ]
    if spec.controller in ("pvpf", "ppf"):
        args.append(f"--shift {spec.shift_rad_s!r}")
    args += [f"--law-param {k}={v!r}" for k, v in sorted(spec.law_params.items())]
    return " ".join(a for a in args if a)


def run_cell(grid: SweepGrid, cell: Cell, config_name: str = "") -> dict:
    """One cell: the scan `simulate` runs for it; its row of the results table (COLUMNS)."""

    t0 = time.perf_counter()
    cfg = InstrumentConfig.from_params(grid.params, perturb=cell.perturb)
    duration = cell_duration_s(cfg, cell_spec(grid, cell, 1.0), grid.periods)
    spec = cell_spec(grid, cell, duration)
    _, m = simulate(cfg, spec, "auto")
    tr = m["tracking"]
    return {
        "law": cell.law,
        "feedforward": cell.feedforward,
        "line_rate_hz": float(cell.line_rate_hz),
        "perturb": float(cell.perturb),
        "shift_pct": shift_pct(cell.perturb),
        "e_rms_pct": tr["rms_central80_pct"],
        "e_max_pct": tr["peak_pct"],
        "lines": tr["lines"],
        "h21_db": m["harmonics_db"]["h21"],
        "method": m["method"],
        "samples": m["samples"],
        "duration_s": duration,
        "saturated_samples": m["saturated_samples"],
        "rejected_inputs": m["rejected_inputs"],
        "cell_s": time.perf_counter() - t0,
        "simulate_args": simulate_args(config_name, spec),
        "grid_key": grid.key(),
    }


def shift_pct(perturb: float) -> float:
    """The resonance shift of a mass, % of the nominal resonance frequency (0.95: 5 %)."""
    return float(round(100.0 * (1.0 - perturb), 12))


# --- the results file ------------------------------------------------------------------------


def _text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # every digit: the file's figures are the cells' bit for bit
    return str(v)


FLOATS = {
    "line_rate_hz",
    "perturb",
    "shift_pct",
    "e_rms_pct",
    "e_max_pct",
    "h21_db",
    "duration_s",
    "cell_s",
}
INTS = {"lines", "samples", "saturated_samples", "rejected_inputs"}


def read_results(path: str) -> list[dict]:
    """The rows of a results file (CSV of COLUMNS), numbers as numbers (an empty field: None)."""
    rows = []
    with open(path, newline="", encoding="utf-8") as fh:
        for raw in csv.DictReader(fh):
            row = {}
            for k in COLUMNS:
                v = raw.get(k, "")
                if k in FLOATS:
                    row[k] = float(v) if v not in ("", None) else None
                elif k in INTS:
                    row[k] = int(v) if v not in ("", None) else None
                else:
                    row[k] = v
            rows.append(row)
    return rows


class ResultsFile:
    """The CSV of a sweep, a row appended (and flushed) as each cell finishes, so that an
    interrupted sweep keeps the cells it finished; :meth:`finish` writes it again in the grid's
    order."""

    def __init__(self, path: str, keep: list[dict] | None = None):
        self.path = path
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.fh = open(path, "w", newline="", encoding="utf-8")
        self.writer = csv.writer(self.fh)
        self.writer.writerow(COLUMNS)
        for row in keep or []:
            self.add(row)

    def add(self, row: dict) -> None:
        """Append a finished cell's row, flushed to the file."""
        self.writer.writerow([_text(row.get(k)) for k in COLUMNS])
        self.fh.flush()

    def close(self) -> None:
        """Close the file as it is (the rows so far, in the order the cells finished)."""
        self.fh.close()

    def finish(self, rows: list[dict]) -> None:
        """Write the file again with ``rows`` (the whole grid, in its order), atomically."""
        self.close()
        tmp = self.path + ".tmp"
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS)
            for row in rows:
                w.writerow([_text(row.get(k)) for k in COLUMNS])
        os.replace(tmp, self.path)


# --- the sweep -------------------------------------------------------------------------------


def run_sweep(
    grid: SweepGrid,
    executor: Executor | None = None,
    out: str | None = None,
    progress=None,
    resume: bool = False,
    config_name: str = "",
) -> list[dict]:
    """Every cell of ``grid`` through ``executor`` (any :class:`concurrent.futures.Executor`: a
    process pool, a dask.distributed client's ``get_executor()``; None: in this process, one
    after the other); the rows in the grid's order.

    ``out``: the results CSV, a row written as each cell finishes; with ``resume`` the rows of the
    same grid key it already holds are kept and their cells not run again. ``progress(done,
    total, row)`` is called after each cell. The slowest cells (lowest line rates) are handed out
    first, so that the workers finish together.
    """
    grid.check()
    cells = grid.cells()
    done: dict[tuple, dict] = {}
    if resume and out and os.path.isfile(out):
        key = grid.key()
        want = {c.key for c in cells}
        for row in read_results(out):
            k = (row["law"], row["feedforward"], row["line_rate_hz"], row["perturb"])
            if row["grid_key"] == key and k in want:
                done[k] = row
    todo = [c for c in cells if c.key not in done]
    todo.sort(key=lambda c: c.line_rate_hz)  # stable: the grid's order within a line rate
    results = ResultsFile(out, list(done.values())) if out else None
    total, n = len(cells), len(done)
    if progress:
        progress(n, total, None)

    def finished(c: Cell, row: dict) -> None:
        nonlocal n
        done[c.key] = row
        n += 1
        if results:
            results.add(row)
        if progress:
            progress(n, total, row)

    try:
        if executor is None:
            for c in todo:
                finished(c, run_cell(grid, c, config_name))
        else:
            pending = {executor.submit(run_cell, grid, c, config_name): c for c in todo}
            try:
                while pending:
                    ready, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in ready:
                        finished(pending.pop(fut), fut.result())
            finally:
                for fut in pending:
                    fut.cancel()
    except BaseException:
        if results:
            results.close()
        raise
    rows = [done[c.key] for c in cells]
    if results:
        results.finish(rows)
    return rows


# --- the derived figures ---------------------------------------------------------------------


def select(rows: list[dict], **where) -> list[dict]:
    """The rows whose columns equal ``where``'s values (floats compared as floats)."""
    out = []
    for r in rows:
        if all(
            (float(r[k]) == float(v)) if isinstance(v, (int, float)) else r[k] == v
            for k, v in where.items()
        ):
            out.append(r)
    return out


def line_rate_at(
    rows: list[dict],
    law: str,
    feedforward: str,
    threshold_pct: float = THRESHOLD_PCT,
    metric: str = "e_max_pct",
    perturb: float = 1.0,
) -> dict:
    """The line rate (Hz) at which ``metric`` first reaches ``threshold_pct``, for ``law`` and
    ``feedforward`` at the mass ``perturb``: interpolated between the grid's two line rates that
    bracket the first crossing, linearly in log(error) against log(line rate) (exact for an error
    that grows as a power of the line rate).

    ``{"hz": f, "bound": "="}``; ``{"hz": f_max, "bound": ">="}`` when the error stays below the
    threshold up to the highest line rate; ``{"hz": f_min, "bound": "<"}`` when it is above it at
    the lowest; ``{"hz": None, "bound": None}`` without rows."""
    pts = sorted(
        (r["line_rate_hz"], r[metric])
        for r in select(rows, law=law, feedforward=feedforward, perturb=perturb)
    )
    if not pts:
        return {"hz": None, "bound": None}
    f = [p[0] for p in pts]
    e = [math.inf if p[1] is None else p[1] for p in pts]
    if e[0] >= threshold_pct:
        return {"hz": f[0], "bound": "<" if e[0] > threshold_pct else "="}
    for i in range(1, len(pts)):
        if e[i] >= threshold_pct:
            if not math.isfinite(e[i]) or e[i - 1] <= 0:
                return {"hz": f[i], "bound": "<="}
            lf0, lf1 = math.log(f[i - 1]), math.log(f[i])
            le0, le1 = math.log(e[i - 1]), math.log(e[i])
            hz = math.exp(lf0 + (math.log(threshold_pct) - le0) * (lf1 - lf0) / (le1 - le0))
            return {"hz": hz, "bound": "="}
    return {"hz": f[-1], "bound": ">="}


def largest_tolerated_shift(
    rows: list[dict],
    law: str,
    feedforward: str,
    line_rate_hz: float = AT_LINE_RATE_HZ,
    threshold_pct: float = THRESHOLD_PCT,
    metric: str = "e_max_pct",
) -> dict:
    """The largest resonance shift (% of the nominal resonance frequency, the grid's masses) under
    which ``metric`` stays below ``threshold_pct`` at ``line_rate_hz``, with every smaller shift of
    the grid below it too.

    ``{"shift_pct": s, "bound": "="}`` (the next larger shift of the grid fails); ``"bound": ">="``
    when every shift of the grid passes; ``{"shift_pct": None, ...}`` when even the nominal mass
    (or the smallest shift of the grid) fails, or without rows."""
    pts = sorted(
        (abs(r["shift_pct"]), r[metric])
        for r in select(rows, law=law, feedforward=feedforward, line_rate_hz=line_rate_hz)
    )
    best = None
    for s, e in pts:
        if e is None or not e < threshold_pct:
            return {"shift_pct": best, "bound": "=" if best is not None else None}
        best = s
    return {"shift_pct": best, "bound": ">=" if best is not None else None}


def damping_db(cfg, law: str, shift_rad_s: float = 2000.0, law_params=None) -> float | None:
    """The damping of the resonance by ``law``, dB: the peak of |G_dx| (reference to d_x, the
    nominal sampled loop of :func:`piezo_scanner.scan.paths.path_models`) over its DC
    gain, open loop against closed loop, 100 Hz to 5 kHz (the band of Figs. 12-13). 0 for 'off';
    None for a law without a linear form."""

    w = 2 * np.pi * np.logspace(2, np.log10(5000.0), 4000)

    def peak_over_dc(kind: str):
        _, samp, dc = path_models(cfg, kind, shift_rad_s, law_params)
        if samp is None:
            return None
        return float(np.max(np.abs(samp(w)))) / abs(dc)

    ol, cl = peak_over_dc("off"), peak_over_dc(law)
    if cl is None:
        return None
    return float(20.0 * np.log10(ol / cl))


def laws_table(
    rows: list[dict],
    cfg,
    shift_rad_s: float = 2000.0,
    law_params=None,
    threshold_pct: float = THRESHOLD_PCT,
    metric: str = "e_max_pct",
    at_line_rate_hz: float | None = None,
) -> list[dict]:
    """The laws side by side: per law, its damping (dB, :func:`damping_db`) and per feed-forward
    the line rate at ``threshold_pct`` error (:func:`line_rate_at`, at the nominal mass and at the
    paper's x0.95) and the
    largest tolerated resonance shift (:func:`largest_tolerated_shift`) at ``at_line_rate_hz``
    (default: 40 Hz if in the grid, else the grid's line rate nearest to it)."""
    laws = list(dict.fromkeys(r["law"] for r in rows))
    ffs = list(dict.fromkeys(r["feedforward"] for r in rows))
    rates = sorted({r["line_rate_hz"] for r in rows})
    if at_line_rate_hz is None and rates:
        at_line_rate_hz = min(rates, key=lambda f: abs(math.log(f / AT_LINE_RATE_HZ)))
    out = []
    for law in laws:
        entry = {
            "law": law,
            "damping_db": damping_db(cfg, law, shift_rad_s, (law_params or {}).get(law)),
            "at_line_rate_hz": at_line_rate_hz,
            "threshold_pct": threshold_pct,
            "metric": metric,
        }
        for ff in ffs:
            entry[ff] = {
                "line_rate_at_threshold": line_rate_at(rows, law, ff, threshold_pct, metric),
                # the paper's added mass, when the grid has it
                "line_rate_at_threshold_x0.95": line_rate_at(
                    rows, law, ff, threshold_pct, metric, PAPER_PERTURB
                ),
                "largest_tolerated_shift": largest_tolerated_shift(
                    rows, law, ff, at_line_rate_hz, threshold_pct, metric
                ),
            }
        out.append(entry)
    return out


def bound_text(value, bound, unit: str, digits: int = 3) -> str:
    """'72.4 Hz', '>= 160 Hz', '< 5 Hz', or 'none' for a derived figure of this module."""
    if value is None:
        return "none"
    v = f"{value:.{digits}g}"
    return f"{v} {unit}" if bound in ("=", None) else f"{bound} {v} {unit}"
