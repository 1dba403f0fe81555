"""What the two ways of running the graph share (`piezo-scanner run`, composed in
:mod:`piezo_scanner.ros.composed`, one process per node in :mod:`piezo_scanner.ros.processes`):
the checked config and the node parameters of a scan, the run's record and result, its progress
line, the namespace and the live view's parameters.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.config import check_known
from piezo_scanner.core.errors import (
    PiezoScannerError,
)
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.loop.run_record import Collector, RunResult, runs_of
from piezo_scanner.ros.node_interface import SpunNode
from piezo_scanner.ros.parameters import (
    OTHER_NODE_PARAMS,
    package_defaults,
    takes,
)
from piezo_scanner.scan import params as scan_params
from piezo_scanner.scan.metrics_stream import ScanMetricsStream
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.spec import ScanSpec, excitation_summary


@dataclass
class GraphRun:
    result: RunResult
    metrics: dict
    wall_s: float
    real_time_factor: float
    interrupted: bool
    statuses: dict
    # a run too long to keep every sample: the trace's min and max per bin (run_record.Envelope)
    envelope: dict | None = None
    last_sample_at: float | None = None  # time.monotonic() when the loop's last sample came


def plan_run(config: str, spec: ScanSpec) -> tuple[RunPlan, int, dict]:
    """The run's plan on the checked config, the number of samples, and the node parameters that
    make the graph run ``spec``."""
    cfg = InstrumentConfig.load(config, perturb=spec.perturb, inject=spec.inject)
    # the rule of `simulate` and of the nodes: unknown keys and wrong types refused, in one line
    check_known(cfg.params, package_defaults(), config, also=OTHER_NODE_PARAMS)
    spec.check(cfg.rate_hz, cfg.rail_V)
    plan = RunPlan.build(cfg, spec)
    plan.reference()  # what the generator node would refuse, refused before it starts
    n = int(round(spec.duration_s * cfg.rate_hz))
    return plan, n, overrides(spec, n, cfg.rate_hz)


def prepare(config: str, spec: ScanSpec) -> tuple[InstrumentConfig, int, dict]:
    """:func:`plan_run` with the plan's config in place of the plan."""
    plan, n, ov = plan_run(config, spec)
    return plan.cfg, n, ov


def overrides(spec: ScanSpec, n: int, rate_hz: float) -> dict:
    """Node parameters that make the graph run ``spec`` for n samples at rate_hz (the scan's through
    :func:`piezo_scanner.scan.params.overrides`)."""
    return {"max_samples": n, **scan_params.overrides(spec, duration_s=n / rate_hz)}


def collector(plan: RunPlan, n: int, keep_samples: int | None = None) -> Collector:
    """The run's record of ``n`` samples of the plan's scan, its scan metrics computed as they
    come; every sample kept up to ``keep_samples`` (default run_record.KEEP_SAMPLES)."""
    cfg, spec = plan.cfg, plan.spec
    stream = None
    if not spec.is_excitation:
        stream = ScanMetricsStream(
            cfg.rate_hz, spec.frequency_hz, plan.settle_s, spec.waveform, LinearDx(cfg)
        )
    return Collector(n, plan.reference(), stream, keep=keep_samples)


class Progress:
    def __init__(self, n: int, rate_hz: float, stream=sys.stderr, period_s: float = 0.5):
        self.n, self.rate, self.stream, self.period = n, rate_hz, stream, period_s
        self.t0 = time.monotonic()
        self.last = 0.0

    def __call__(self, count: int, force: bool = False):
        now = time.monotonic()
        if self.stream is None or (not force and now - self.last < self.period):
            return
        self.last = now
        wall = now - self.t0
        rtf = count / self.rate / wall if wall > 0 else 0.0
        print(
            f"[run] t_sim {count / self.rate:7.3f} s  samples {count}/{self.n}  RTF {rtf:5.2f} "
            f"(with start-up)  wall {wall:6.1f} s",
            file=self.stream,
            flush=True,
        )


def finish(
    cfg: InstrumentConfig,
    spec: ScanSpec,
    col: Collector,
    wall: float,
    interrupted: bool,
    statuses: dict,
    saturated: int,
    zero_driven=None,
    foreign: dict | None = None,
    paused_s: float = 0.0,
) -> GraphRun:
    """The run's result: its samples (every one of a run that keeps them all; else an envelope of
    the trace, ``GraphRun.envelope``) and its metrics, from the collector's record."""
    n_done = col.finish()
    got = col.arrays(n_done, cfg.rate_hz)
    if got is None:
        empty = np.zeros((0, 2))
        got = (np.zeros(0), empty, empty, empty, empty, np.zeros(0), np.zeros(0))
    res = RunResult(*got, saturated, 0, "graph")
    metrics = {}
    if spec.is_excitation:
        metrics = {"excitation": excitation_summary(spec, cfg.rate_hz)}
    elif n_done >= int(round(cfg.rate_hz / spec.frequency_hz)):
        metrics = col.stream.result(saturated)
    rtf = col.loop_rtf(cfg.rate_hz, paused_s)
    metrics.update(
        {
            "samples": n_done,
            "real_time_factor": rtf,  # (the time the loop was paused left out)
            "wall_s": wall,
            "real_time_factor_with_startup": n_done / cfg.rate_hz / wall if wall > 0 else 0.0,
            "interrupted": interrupted,
            "zero_driven": col.zero_runs() if zero_driven is None else runs_of(sorted(zero_driven)),
        }
    )
    if foreign is not None:
        metrics["foreign"] = foreign
    if paused_s:
        metrics["paused_s"] = paused_s  # wall time the plant's pause service held the loop
    if col.late:
        statuses["late_messages"] = col.late
    envelope = None if col.keeps_all else col.envelope.arrays(cfg.rate_hz)
    return GraphRun(res, metrics, wall, rtf, interrupted, statuses, envelope, col.t_last)


def ros_namespace(namespace: str | None) -> str | None:
    """``namespace`` as an absolute ROS namespace ('g1', '/g1' -> '/g1'; '' or None: the root one,
    None); a PiezoScannerError naming ``--namespace`` when ROS would refuse it."""
    if not namespace or namespace.strip("/") == "":
        return None
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    ns = "/" + namespace.strip("/")
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as exc:
        reason = (str(exc).splitlines() or ["invalid"])[0].rstrip(": ")
        raise PiezoScannerError(
            f"parameter '--namespace': {namespace!r}: {reason} (accepted: names of letters, "
            "digits and _ separated by /, not starting with a digit)"
        ) from None
    return ns


def namespace_args(namespace: str | None) -> list[str]:
    """The ROS arguments that put a node in ``namespace`` (none for the root one)."""
    ns = ros_namespace(namespace)
    return ["-r", f"__ns:={ns}"] if ns else []


def status_dict(node: SpunNode) -> dict:
    """The lock-step counters of ``node``'s side (none for a node outside the loop), and how its
    per-sample messages went."""
    side = node.side
    if side is None:
        return {}
    c = side.counters
    out = node.sample_out
    intra = {} if out is None else {"intra_process": out.intra, "through_dds": out.inter}
    return {
        **intra,
        "rejected_nonfinite": c.rejected_nonfinite,
        "rejected_duplicate": c.rejected_duplicate,
        "rejected_index": c.rejected_index,
        "rejected_sender": c.rejected_sender,
        "timeouts": c.timeouts,
        "retransmissions": c.retransmissions,
    }


def param_args(ov: dict, names) -> list[str]:
    out = []
    for k, v in ov.items():
        if takes(k, names):
            val = (
                ("true" if v else "false")
                if isinstance(v, bool)
                else repr(v)
                if isinstance(v, float)
                else str(v)
            )
            val = val or "''"  # an empty string, in YAML (rcl refuses an empty value)
            out += ["-p", f"{k}:={val}"]
    return out


def live_params(cfg: InstrumentConfig, spec: ScanSpec, port: int) -> list:
    """The live view's parameters for a run of ``spec``: ``port``, the loop rate, and the running
    RMS over one scan period."""
    from rclpy.parameter import Parameter

    return [
        Parameter("port", value=int(port)),
        Parameter("loop_rate_hz", value=float(cfg.rate_hz)),
        Parameter("rms_window_s", value=min(max(1.0 / spec.frequency_hz, 1e-4), 3600.0)),
    ]


def live_wait(live, min_subscribers: int) -> list:
    """The plant's min_subscribers that makes the loop wait for the ``live`` view's measurement
    subscription too (none without a live view)."""
    from rclpy.parameter import Parameter

    if live is None or "measurement" not in live.topics:
        return []
    return [Parameter("min_subscribers", value=min_subscribers + 1)]
