"""The offline simulation in chunks: :func:`piezo_scanner.loop.simulator.simulate`'s samples and
figures, in memory that does not grow with the scan.

:func:`simulate_chunked` runs the loop CHUNK samples at a time, by the same two paths as
:func:`~piezo_scanner.loop.simulator.simulate`:

* the block path (the loop as one LTI system, :class:`~piezo_scanner.core.lti.BlockSimulator`):
  the block-start states carried from chunk to chunk, each chunk's outputs by the products
  :meth:`BlockSimulator.outputs` computes for the whole run (the same rows, the same shapes), the
  sensors' lag and noise carried along (the noise in the same 4096-sample blocks of the same
  generator). A chunk that leaves the linear range (a rail reached, a hysteresis threshold
  crossed) ends it: the run starts again, stepped (``method='auto'``), or is refused
  (``method='block'``);
* the stepped path: the lock-step sides of :class:`~piezo_scanner.loop.simulator.ClosedLoop`,
  exchanging their messages sample by sample, the references handed over REF_BLOCK samples at a
  time (:func:`piezo_scanner.loop.stepping.step_rows`, which :meth:`ClosedLoop.run` runs too).

The references come block by block from :class:`~piezo_scanner.scan.reference.ReferenceGenerator`
(their values depend on the sample alone), and each chunk goes, as it comes, to the scan's metrics
(:class:`~piezo_scanner.scan.metrics_stream.ScanMetricsStream`) and to the sinks the caller gives
(:class:`Keep`: every sample; :class:`EnvelopeSink`: a long run's trace for its plot;
:class:`Window`: the samples of a time window). The figures are those of ``simulate`` for the same
scan, bit for bit (test/test_chunked.py).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.lti import BlockSimulator
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.loop.run_record import Envelope, RunResult
from piezo_scanner.loop.simulator import ClosedLoop, sensor_of
from piezo_scanner.loop.stepping import step_rows
from piezo_scanner.scan.metrics_stream import ScanMetricsStream
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import ScanSpec, excitation_summary

# samples a chunk (3.3 s at 20 kHz): a whole number of the sensor noise's blocks (4096) and of
# BlockSimulator's products (Z_ROWS blocks of 64: 65,536 samples; CHUNK_BLOCKS: 16,384)
CHUNK = 1 << 16
NOISE_BLOCK = 4096  # (CapacitiveSensor.NOISE_BLOCK)


class Chunk:
    """Samples start .. start + n - 1 of a run: t (s), r (n, 2), u (n, 2), V (n, 2), d (n, 2, m),
    desired d_x (m) and the unshaped x waveform."""

    __slots__ = ("start", "t", "r", "u", "V", "d", "desired_dx_m", "raw_x")

    def __init__(self, start, t, r, u, V, d, desired_dx_m, raw_x):
        self.start, self.t, self.r, self.u, self.V, self.d = start, t, r, u, V, d
        self.desired_dx_m, self.raw_x = desired_dx_m, raw_x

    def __len__(self) -> int:
        return len(self.t)


class _NotLinear(Exception):
    """The block path met a chunk outside the linear range."""


# --- the sinks ------------------------------------------------------------------------------------


class Keep:
    """Every sample of the run, in arrays of the run's length (for ``--out`` and a short run's
    plot): :meth:`result` is the RunResult of ``simulate``."""

    def __init__(self, n: int):
        self.n = n
        self.t = np.full(n, np.nan)
        self.r, self.u, self.V, self.d = (np.full((n, 2), np.nan) for _ in range(4))
        self.desired_dx_m, self.raw_x = np.full(n, np.nan), np.full(n, np.nan)

    def feed(self, c: Chunk) -> None:
        s = slice(c.start, c.start + len(c))
        for name in Chunk.__slots__[1:]:
            getattr(self, name)[s] = getattr(c, name)

    def result(self, saturated: int, rejected: int, method: str, meta: dict):

        return RunResult(
            self.t,
            self.r,
            self.u,
            self.V,
            self.d,
            self.desired_dx_m,
            self.raw_x,
            saturated,
            rejected,
            method,
            meta,
        )


class EnvelopeSink:
    """The min and max of d_x, the desired d_x and the error per bin of whole scan periods
    (:class:`~piezo_scanner.loop.run_record.Envelope`): a long run's trace, for its plot."""

    def __init__(self, n: int, period: int = 1):

        self.envelope = Envelope(n, period=period)

    def feed(self, c: Chunk) -> None:
        self.envelope.feed(c.start, c.d[:, 0], c.desired_dx_m)

    def arrays(self, rate_hz: float) -> dict:
        return self.envelope.arrays(rate_hz)


class Window:
    """The samples of [t0, t1] (s) alone: t, r, d and the desired d_x (what an image needs)."""

    def __init__(self, rate_hz: float, t0: float, t1: float):
        self.a = max(0, int(np.ceil(t0 * rate_hz - 1e-9)))
        self.b = int(np.floor(t1 * rate_hz + 1e-9)) + 1  # (one past the last)
        m = max(0, self.b - self.a)
        self.t = np.full(m, np.nan)
        self.r, self.d = np.full((m, 2), np.nan), np.full((m, 2), np.nan)
        self.desired_dx_m = np.full(m, np.nan)
        self.count = 0

    def feed(self, c: Chunk) -> None:
        lo, hi = max(self.a, c.start), min(self.b, c.start + len(c))
        if lo >= hi:
            return
        src, dst = slice(lo - c.start, hi - c.start), slice(lo - self.a, hi - self.a)
        self.t[dst], self.r[dst], self.d[dst] = c.t[src], c.r[src], c.d[src]
        self.desired_dx_m[dst] = c.desired_dx_m[src]
        self.count += hi - lo

    def trimmed(self) -> "Window":
        """The window cut to the samples the run reached."""
        for name in ("t", "r", "d", "desired_dx_m"):
            setattr(self, name, getattr(self, name)[: self.count])
        return self


# --- the block path -------------------------------------------------------------------------------


def _block_chunks(cfg: InstrumentConfig, plan, gen, n: int, chunk: int):
    """(start, u, V, d, r, raw, desired) of the block path by chunks; _NotLinear when the loop has
    no linear form or a chunk leaves the linear range."""

    sys = plan.loop
    if sys is None:
        raise _NotLinear
    sim = BlockSimulator(sys, 64)
    tail = max(sim.CHUNK_BLOCKS, sim.Z_ROWS) * sim.L  # (the last products' rows)
    x = np.zeros(sim.n)
    sensors = (sensor_of(cfg, 0).runner(), sensor_of(cfg, 1).runner())
    hyst = cfg.hysteresis.linear_below_V if cfg.hysteresis is not None else None
    start = 0
    while start < n:
        m = min(chunk, n - start)
        if n - (start + m) < tail:  # a short rest joins this chunk (outputs' last product)
            m = n - start
        rx, ry, raw, desired = gen.block(start, m)
        if not (np.all(np.isfinite(rx)) and np.all(np.isfinite(ry))):
            raise _NotLinear
        r = np.column_stack([rx, ry])
        y, x = sim.outputs_and_state(r, x0=x)  # (x: the next chunk's start, whole blocks)
        u_eff, u = y[:, 4:6], y[:, 6:8]
        level = np.max(np.abs(u_eff)) if u_eff.size else 0.0
        if cfg.drive == "charge":
            level /= cfg.charge_C_p  # the compliance voltage q / C_p
        if level >= cfg.rail_V:
            raise _NotLinear
        # a play operator that starts at 0 stays at 0 while |v| <= its threshold
        if hyst is not None and level > hyst:
            raise _NotLinear
        d = np.column_stack([sensors[0](y[:, 2]), sensors[1](y[:, 3])])
        yield start, u, y[:, 0:2], d, r, raw, desired
        start += m


# --- the run --------------------------------------------------------------------------------------


def _stepped_chunks(cfg: InstrumentConfig, spec: ScanSpec, gen, n: int, chunk: int, loop):
    """The stepped path's (start, u, V, d, r, raw, desired) by chunks."""

    def ref_block(start, m):
        return gen.block(start, m)[:2]

    for start, rows in step_rows(loop, n, ref_block, chunk):
        rx, ry, raw, desired = gen.block(start, len(rows))
        yield (
            start,
            rows[:, 0:2],
            rows[:, 2:4],
            rows[:, 4:6],
            np.column_stack([rx, ry]),
            raw,
            desired,
        )


class ChunkedRun:
    """What :func:`simulate_chunked` gives: the metrics of ``simulate``, the sinks fed, the run's
    meta (``simulate``'s RunResult.meta) and its counts."""

    def __init__(self, metrics, sinks, meta, saturated, rejected, method, n):
        self.metrics, self.sinks, self.meta = metrics, sinks, meta
        self.saturated_samples, self.rejected_inputs, self.method = saturated, rejected, method
        self.samples = n


def simulate_chunked(
    cfg: InstrumentConfig,
    spec: ScanSpec,
    method: str = "auto",
    sinks=None,
    chunk: int | None = None,
    max_duration_s: float | None = None,
) -> ChunkedRun:
    """``simulate(cfg, spec, method)`` by chunks of ``chunk`` samples (a multiple of CHUNK; None:
    CHUNK):
    the same figures, and the samples handed to the sinks ``sinks(n)`` makes (a list of objects
    with ``feed(Chunk)``; made anew when the block path meets the end of the linear range and the
    run starts again stepped). ``max_duration_s``: the longest scan accepted (None: ScanSpec's
    default)."""

    if max_duration_s is None:
        spec.check(cfg.rate_hz, cfg.rail_V)
    else:
        spec.check(cfg.rate_hz, cfg.rail_V, max_duration_s)
    if method not in ("auto", "stepped", "block"):
        raise PiezoScannerError(
            f"parameter 'method': {method!r} (accepted: auto | stepped | block)"
        )
    chunk = CHUNK if chunk is None else chunk
    if not (isinstance(chunk, int) and chunk > 0 and chunk % CHUNK == 0):
        raise PiezoScannerError(f"parameter 'chunk': {chunk!r} (accepted: a multiple of {CHUNK})")
    n = int(round(spec.duration_s * cfg.rate_hz))
    plan = RunPlan.build(cfg, spec)  # the law designed once for the run
    settle = plan.settle_s
    rate = cfg.rate_hz

    def attempt(path):
        """(sinks, stream, counts) of one path over the whole run; _NotLinear from the block
        path."""
        made = list(sinks(n)) if sinks is not None else []
        stream = None
        if not spec.is_excitation:
            stream = ScanMetricsStream(
                rate, spec.frequency_hz, settle, spec.waveform, LinearDx(cfg)
            )
        gen = ReferenceGenerator(cfg, spec, path=plan.path)
        loop = None
        if path == "block":
            it = _block_chunks(cfg, plan, gen, n, chunk)
        else:
            loop = ClosedLoop.of(plan)
            it = _stepped_chunks(cfg, spec, gen, n, chunk, loop)
        for start, u, V, d, r, raw, desired in it:
            c = Chunk(start, np.arange(start, start + len(u)) / rate, r, u, V, d, desired, raw)
            if stream is not None:
                stream.feed(d[:, 0], desired, u)
            for s in made:
                s.feed(c)
        if loop is None:
            return made, stream, 0, 0
        ins = loop.instrument
        return made, stream, ins.saturated_samples, ins.rejected_inputs

    got = None
    path = "stepped"
    if method in ("auto", "block") and not cfg.injecting:
        try:
            got, path = attempt("block"), "block"
        except _NotLinear:
            got = None
    if got is None and method == "block":
        raise PiezoScannerError(
            "parameter 'method': 'block' needs a law with a linear form and a run inside the "
            "linear range (no rail reached, no hysteresis threshold crossed)"
        )
    if got is None:
        got, path = attempt("stepped"), "stepped"
    made, stream, saturated, rejected = got
    if spec.is_excitation:
        metrics = {
            "excitation": excitation_summary(spec, rate),
            "saturated_samples": saturated,
        }
    else:
        metrics = stream.result(saturated)
    metrics["rejected_inputs"] = rejected
    metrics["method"] = path
    metrics["samples"] = n
    meta = {
        "spec": asdict(spec),
        "drive": cfg.drive,
        "rate_hz": rate,
        "path_dc_gain_um": ReferenceGenerator(cfg, spec, path=plan.path).dc,
        "settle_s": settle,
    }
    return ChunkedRun(metrics, made, meta, saturated, rejected, path, n)
