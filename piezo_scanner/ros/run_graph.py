"""`piezo-scanner run`: the graph doing a scan, composed in one process or one process per node.

The samples are collected from the graph itself (in-process from the plant node when composed; by
a subscriber of ``drive`` and ``measurement`` with one process per node), then measured with
:mod:`piezo_scanner.scan.metrics`, as the offline simulator's are.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.config import cfg_path, check_known
from piezo_scanner.core.errors import (
    NodeDied,
    PiezoScannerError,
    exit_text,
    is_disk_full,
    os_error_text,
)
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.scan.metrics_stream import ScanMetricsStream
from piezo_scanner.loop.run_record import Collector, runs_of
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.loop.run_record import RunResult
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import excitation_summary, ScanSpec
from piezo_scanner.scan import params as scan_params
from piezo_scanner.ros.parameters import (
    NODE_OVERRIDES,
    OTHER_NODE_PARAMS,
    package_defaults,
    takes,
)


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


def prepare(config: str, spec: ScanSpec) -> tuple[InstrumentConfig, int, dict]:
    """The checked config, the number of samples, and the node parameters that make the graph run
    ``spec``."""
    cfg = InstrumentConfig.load(config, perturb=spec.perturb, inject=spec.inject)
    # the rule of `simulate` and of the nodes: unknown keys and wrong types refused, in one line
    check_known(cfg.params, package_defaults(), config, also=OTHER_NODE_PARAMS)
    spec.check(cfg.rate_hz, cfg.rail_V)
    ReferenceGenerator(cfg, spec)  # what the generator node would refuse, refused before it starts
    n = int(round(spec.duration_s * cfg.rate_hz))
    return cfg, n, overrides(spec, n, cfg.rate_hz)


def overrides(spec: ScanSpec, n: int, rate_hz: float) -> dict:
    """Node parameters that make the graph run ``spec`` for n samples at rate_hz (the scan's through
    :func:`piezo_scanner.scan.params.overrides`)."""
    return {"max_samples": n, **scan_params.overrides(spec, duration_s=n / rate_hz)}


def collector(
    cfg: InstrumentConfig, spec: ScanSpec, n: int, keep_samples: int | None = None
) -> Collector:
    """The run's record of ``n`` samples of ``spec``, its scan metrics computed as they come;
    every sample kept up to ``keep_samples`` (default run_record.KEEP_SAMPLES)."""
    stream = None
    if not spec.is_excitation:
        stream = ScanMetricsStream(
            cfg.rate_hz, spec.frequency_hz, settle_time_s(cfg, spec), spec.waveform, LinearDx(cfg)
        )
    return Collector(n, ReferenceGenerator(cfg, spec), stream, keep=keep_samples)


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


def _finish(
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
    from rclpy.validate_namespace import validate_namespace
    from rclpy.exceptions import InvalidNamespaceException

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


def run_composed(
    config: str,
    spec: ScanSpec,
    progress=True,
    record: str | None = None,
    force: bool = False,
    compression: str = "zstd",
    max_bag_duration_s: float = 0.0,
    max_bag_size_mb: float = 0.0,
    log_level: str | None = None,
    namespace: str | None = None,
    live_port: int | None = None,
    intra_process: bool = True,
    keep_samples: int | None = None,
) -> GraphRun:
    """All three nodes in this process, stepped by one raw wait-set loop; with ``record``, the
    recorder too; with ``live_port``, the live view serving on that port. ``namespace``: every
    node's (its topics, /clock included, are relative: they follow it). ``intra_process``: the
    per-sample topics delivered intra-process while no subscriber outside the process is matched
    (:mod:`piezo_scanner.ros.intra_process`)."""
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.spin import StopFlag, spin_nodes
    from piezo_scanner.ros.plant_emulator_node import PlantEmulator
    from piezo_scanner.ros.pvpf_controller_node import PVPFController
    from piezo_scanner.ros.raster_generator_node import RasterGenerator
    from piezo_scanner.loop import wire
    from piezo_scanner.ros.ros_io import init_context

    cfg, n, ov = prepare(config, spec)
    # each node follows the others' ids from the start (a rogue, even one that comes first, is
    # never followed); recorded in the run's info, so the reader knows the loop's senders
    ov.update(wire.loop_sender_ids())
    ns_args = namespace_args(namespace)
    node_args = ["--ros-args", *ns_args] if ns_args else None
    ctx = init_context(
        ["--ros-args", "--params-file", os.path.abspath(cfg_path(config))]
        + (["--log-level", log_level] if log_level else [])
    )
    stop = StopFlag(ctx)
    col = collector(cfg, spec, n, keep_samples)
    prog = Progress(n, cfg.rate_hz, sys.stderr if progress else None)
    nodes = []
    recorder = live = mirror = intra = None
    record_error = None  # the recorder's full disk, in one line
    interrupted = False
    t0 = time.monotonic()
    try:
        if record:
            from piezo_scanner.ros.recorder_node import Recorder

            ov["min_subscribers"] = 2  # the peer and the recorder
            rec = Recorder(
                context=ctx,
                cli_args=node_args,
                parameter_overrides=[
                    Parameter("output", value=record),
                    Parameter("force", value=force),
                    Parameter("compression", value=compression),
                    Parameter("max_bag_duration_s", value=float(max_bag_duration_s)),
                    Parameter("max_bag_size_mb", value=float(max_bag_size_mb)),
                    Parameter("loop_rate_hz", value=cfg.rate_hz),
                    Parameter("config_file", value=os.path.abspath(cfg_path(config))),
                    Parameter("run_info", value=json.dumps({"mode": "composed", "overrides": ov})),
                    *(Parameter(k, value=v) for k, v in ov.items() if k.startswith("senders.")),
                ],
            )
            rec.take_in_batches = True  # drained every TAKE_BATCH_S, not waited on
            recorder = rec
        if live_port is not None:
            from piezo_scanner.ros.live_view_node import LiveView

            live = LiveView(
                context=ctx,
                cli_args=node_args,
                parameter_overrides=live_params(cfg, spec, live_port),
            )
            live.take_in_batches = True  # drained every TAKE_BATCH_S, not waited on
        # one thread, no hop between processes: the CPU wake-up latency request would only keep the
        # idle core spinning (the main job, 5 runs each: 23,300 samples/s with it, 24,800 without;
        # noise)
        # and every subscriber is in this process's participant, matched at once: no settling
        loop_ov = dict(ov, cpu_wake_latency_us=-1, start_settle_s=0.0, spin_wait_us=0)

        def params_of(node: str, values: dict) -> list:
            return [
                Parameter(k, value=v) for k, v in values.items() if takes(k, NODE_OVERRIDES[node])
            ]

        plant = PlantEmulator(
            context=ctx,
            cli_args=node_args,
            parameter_overrides=params_of("plant_emulator", loop_ov)
            + live_wait(live, loop_ov.get("min_subscribers", 1)),
        )
        ctrl = PVPFController(
            context=ctx,
            cli_args=node_args,
            parameter_overrides=params_of("pvpf_controller", loop_ov),
        )
        gen = RasterGenerator(
            context=ctx, cli_args=node_args, parameter_overrides=params_of("raster_generator", ov)
        )
        nodes = [plant, ctrl, gen] + ([recorder] if recorder else []) + ([live] if live else [])
        if intra_process:
            from piezo_scanner.ros.intra_process import IntraProcess
            from piezo_scanner.ros.watch_mirror import Mirror

            mirror = Mirror([], ns_args + (["--log-level", log_level] if log_level else []))
            intra = IntraProcess(mirror)
            for node in nodes:
                if hasattr(node, "use_intra_process"):
                    node.use_intra_process(intra)
            # with the graph: a watcher finds its writers by the time it matters
            mirror.start({t: len(q) for t, q in intra.queues.items()})
        plant.on_sample = col.on_sample
        gen.on_block = col.on_block

        def on_reset() -> None:
            # the plant's reset service: the run's record starts again with the scan (its samples
            # before the reset share their indices with those after it)
            nonlocal col
            col = collector(cfg, spec, n, keep_samples)
            plant.on_sample, gen.on_block = col.on_sample, col.on_block
            resets.append(plant.side.resets)

        resets: list[int] = []
        plant.on_reset = on_reset
        gen.local_clock, plant.on_clock = True, gen.on_clock_sample
        gen.on_clock_sample(plant.side.next_sample)  # the clock the plant published at its start
        while True:
            try:
                spin_nodes(
                    nodes,
                    ctx,
                    should_stop=lambda: plant.done or stop.stopped,
                    on_tick=lambda now: prog(col.count),
                )
                break
            except OSError as exc:
                if recorder is None or not is_disk_full(exc):
                    raise
                # the recorder's disk is full: its file stays as it is (readable up to its last
                # complete chunk), and the loop goes on without it, as with --processes
                record_error = os_error_text(exc, record)
                recorder.writer.abandon()
                for sub, _ in recorder.subs:
                    if intra is not None:
                        intra.unsubscribe(sub)
                nodes.remove(recorder)
                recorder.destroy_node()
                recorder = None
                print(
                    f"[run] the recorder stopped at sample {col.count}: {record_error}; the loop "
                    "goes on, the recording will be incomplete",
                    file=sys.stderr,
                    flush=True,
                )
    except KeyboardInterrupt:
        interrupted = True
    finally:
        interrupted = interrupted or stop.stopped
        stop.restore()
        wall = time.monotonic() - t0
        statuses = {}
        now = time.monotonic()
        for node in nodes:  # the last word of each, into the recording (and for the live view)
            if node is not recorder and node is not live and ctx.ok():
                node.publish_status(now)
        if live is not None:
            statuses["live_view"] = live.finish()
        if mirror is not None:
            mirror.close()
            statuses["watch_mirror"] = {
                "sent": mirror.sent,
                "dropped": mirror.dropped,
                "failed": mirror.failed,
            }
        saturated = nodes[0].side.instrument.saturated_samples if nodes else 0
        for node in nodes:
            if node is not recorder and node is not live:
                statuses[node.get_name()] = _status_dict(node)
        if record_error is not None:
            statuses["recorder"] = {"error": record_error, "disk_full": True}  # (one line)
        if recorder is not None:
            params = {
                n.get_name(): {k: v for k, v in n.params.items()}
                for n in nodes
                if n is not recorder and n is not live
            }
            statuses["recorder"] = recorder.finish({"node_parameters": params})
        for node in nodes:
            node.destroy_node()
        ctx.try_shutdown()
    prog(col.count, force=True)
    zero = nodes[0].side.zero_driven if nodes else ()
    paused_s = 0.0
    if nodes:
        if nodes[0].side.resets:
            statuses["resets"] = nodes[0].side.resets  # the figures: of the run after the last one
        paused_s = nodes[0].side.paused_wall_s(time.monotonic(), since=col.t_first)
    return _finish(cfg, spec, col, wall, interrupted, statuses, saturated, zero, paused_s=paused_s)


def _status_dict(node) -> dict:
    side = getattr(node, "side", None)
    if side is None:
        return {}
    c = side.counters
    out = getattr(node, "sample_out", None)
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


NODE_MODULES = {
    "plant_emulator": "piezo_scanner.ros.plant_emulator_node",
    "pvpf_controller": "piezo_scanner.ros.pvpf_controller_node",
    "raster_generator": "piezo_scanner.ros.raster_generator_node",
}


def _param_args(ov: dict, names) -> list[str]:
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


def recorder_command(params: dict, extra_args=()) -> list[str]:
    """The command line of a recorder process with ``params`` (name -> value, each as ``-p
    name:=value``) after ``extra_args`` (``-r __ns:=/NS``, ``--log-level warn``)."""
    return [
        sys.executable,
        "-m",
        "piezo_scanner.ros.recorder_node",
        "--ros-args",
        *extra_args,
        *_param_args(params, params),
    ]


MAX_RESPAWNS = 3  # --respawn: the times a loop node is started again (one that keeps dying ends it)
LOOP_NODES = ("raster_generator", "pvpf_controller", "plant_emulator")  # in their start order


def start_node_processes(
    params_file: str, ov: dict, pin: bool = True, extra_args=(), commands: dict | None = None
) -> dict:
    """The generator, the controller and the plant, each in a process of its own (as `ros2 run`
    starts them), in that order; with ``pin``, plant and controller on different cores.
    ``commands``: filled with each node's command line (to start it again)."""
    commands = {} if commands is None else commands
    for name in LOOP_NODES:
        commands[name] = node_command(name, params_file, ov, pin, extra_args)
    return {name: spawn_node(commands[name]) for name in LOOP_NODES}


def node_command(
    name: str, params_file: str, ov: dict, pin: bool = True, extra_args=()
) -> list[str]:
    """The command line of one node process (also to start it again while the loop runs); with
    ``pin``, plant and controller on different cores."""
    from piezo_scanner.ros.cpu import allowed_cores

    cores = allowed_cores()
    node_ov = dict(ov)
    if pin and len(cores) >= 2 and name != "raster_generator":
        node_ov.setdefault("cpu_core", cores[0] if name == "plant_emulator" else cores[1])
    return [
        sys.executable,
        "-m",
        NODE_MODULES[name],
        "--ros-args",
        "--params-file",
        params_file,
        *extra_args,
        *_param_args(node_ov, NODE_OVERRIDES[name]),
    ]


def spawn_node(cmd: list[str]) -> subprocess.Popen:
    """A node process of this one, in a session of its own (a Ctrl-C reaches it through this process
    only), that ends when this process dies, even by SIGKILL (graph.die_with_parent: a SIGTERM from
    the kernel, which a recorder handles as a stop, finishing its file)."""
    from piezo_scanner.ros.spin import child_env

    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True, env=child_env())


# the processes of `run --processes` that only listen: the loop goes on when one exits
END_GRACE_S = 2.0  # a recorder that exits 0 this long before the loop's last sample ended early
LISTENERS = {
    "recorder": "the loop goes on; the recording will be incomplete",
    "live_view": "the scan goes on without it",
}


def run_processes(
    config: str,
    spec: ScanSpec,
    progress=True,
    pin: bool = True,
    timeout_s: float = 600.0,
    record: str | None = None,
    force: bool = False,
    compression: str = "zstd",
    max_bag_duration_s: float = 0.0,
    max_bag_size_mb: float = 0.0,
    namespace: str | None = None,
    live_port: int | None = None,
    respawn: bool = False,
    keep_samples: int | None = None,
) -> GraphRun:
    """One process per node (as `ros2 run` starts them); this process only collects the samples.
    ``namespace``: every node process's (``-r __ns:=/NS``), and the collector's and the recorder's.
    ``live_port``: the live view too, serving on that port.

    A loop node that ends by a signal or with an error code while the loop runs ends the run with
    :class:`piezo_scanner.core.errors.NodeDied` (naming it and how it ended); with ``respawn`` it
    is started again with the same command, and the loop resumes with it (docs/faults.md). The
    run ends once every sample has its drive and its measurement, or once plant and controller
    have both finished (exit 0) and ``END_GRACE_S`` has passed. The samples the plant drove zero
    (``zero_drive``) are its ``zero_driven``; those no message at all came for are its
    ``loop_gaps``.
    """
    from rclpy.node import Node

    from rclpy.serialization import deserialize_message

    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock, ScannerStatus

    from piezo_scanner.loop import wire
    from piezo_scanner.loop.reference_wire import unpack_reference_block
    from piezo_scanner.ros.ros_io import (
        LEAN_SUB,
        REFERENCE_QOS,
        SAMPLE_QOS,
        STATUS_QOS,
        ZERO_DRIVE_QOS,
        RawLoop,
        init_context,
        take_all,
    )

    cfg, n, ov = prepare(config, spec)
    # each node follows the others' ids from the start: a rogue is never joined, and the collector
    # and the recorder keep to the loop's own messages
    ov.update(wire.loop_sender_ids())
    plant_id, ctrl_id = ov["senders.plant_id"], ov["senders.controller_id"]
    path = os.path.abspath(cfg_path(config))
    ns_args = namespace_args(namespace)
    ctx = init_context([])
    col = collector(cfg, spec, n, keep_samples)
    foreign = {"drive": 0, "measurement": 0}  # messages of senders other than the loop's
    node = Node("scan_collector", context=ctx, namespace=ros_namespace(namespace) or "")
    subs = [
        node.create_subscription(
            DriveCommand, "drive", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
        ),
        node.create_subscription(
            Measurement, "measurement", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
        ),
    ]

    def on_drive(b):
        try:
            k, _, _, x, y, sender = wire.unpack_drive(b)
        except ValueError:
            sender = None
        if sender != ctrl_id:
            foreign["drive"] += 1
            return
        col.on_drive(k, x, y)

    def on_meas(b):
        try:
            k, _, _, vx, vy, dx, dy, sender = wire.unpack_measurement(b)
        except ValueError:
            sender = None
        if sender != plant_id:
            foreign["measurement"] += 1
            return
        col.on_measurement(k, vx, vy, dx, dy)

    plant_status = {}  # the plant's last status: its count of saturated samples

    def on_status(b):
        msg = deserialize_message(b, ScannerStatus)
        if msg.node.endswith("plant_emulator"):
            plant_status["saturated"] = msg.saturated_samples
            plant_status["paused"] = msg.mode == "paused"
            if msg.mode == "reset":
                # the plant's reset service: what came of the run before is taken into the old
                # record and dropped; the run's record starts again with the scan
                nonlocal col
                for sub, handler in ((subs[0], on_drive), (subs[1], on_meas)):
                    take_all(sub, handler)
                col = collector(cfg, spec, n, keep_samples)
                plant_status["resets"] = plant_status.get("resets", 0) + 1

    status_sub = node.create_subscription(
        ScannerStatus, "status", lambda b: None, STATUS_QOS, raw=True
    )

    def on_zero(b):
        try:
            k, _, _, _, _, sender = wire.unpack_drive(b)
        except ValueError:
            return
        if sender == plant_id:
            col.on_zero_drive(k)

    zero_sub = node.create_subscription(
        DriveCommand, "zero_drive", lambda b: None, ZERO_DRIVE_QOS, raw=True
    )
    gen_id = ov["senders.generator_id"]

    def on_reference(b):
        try:
            blk = unpack_reference_block(b)
        except ValueError:
            return
        if blk.sender_id == gen_id:
            col.on_block(blk.start_sample, blk.x, blk.y, blk.desired_dx)
        else:
            foreign["reference"] = foreign.get("reference", 0) + 1

    ref_sub = node.create_subscription(
        ReferenceBlock, "reference", lambda b: None, REFERENCE_QOS, raw=True
    )
    loop = RawLoop(
        ctx,
        [
            (subs[0], on_drive),
            (subs[1], on_meas),
            (status_sub, on_status),
            (zero_sub, on_zero),
            (ref_sub, on_reference),
        ],
    )
    from piezo_scanner.ros.spin import TAKE_BATCH_S, StopFlag

    stop = StopFlag(ctx)
    # the collector must hear everything: wait until it is matched before the nodes start
    ov["min_subscribers"] = 3 if record else 2  # the other node, this collector, and the recorder
    procs = {}
    restarts = []  # the loop nodes started again (--respawn): node, how it ended, at which sample
    prog = Progress(n, cfg.rate_hz, sys.stderr if progress else None)
    interrupted = failed = False
    gone = set()  # listeners that exited
    quiet_exit = None  # (when, sample) the recorder exited 0 before the loop's last sample came
    t0 = time.monotonic()
    try:
        if record:
            import tempfile

            from piezo_scanner.core.config import load_params
            from piezo_scanner.ros.parameters import node_defaults

            # every node's parameters: its defaults, the params file, then this run's overrides
            file_params = load_params(path)
            node_params = {}
            for name in NODE_OVERRIDES:
                d = node_defaults(name)
                d.update({k: v for k, v in file_params.items() if k in d})
                d.update({k: v for k, v in ov.items() if k in d})
                node_params[name] = d
            info = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
            json.dump(
                {"mode": "processes", "overrides": ov, "node_parameters": node_params},
                info,
                default=str,
            )
            info.close()
            rec_params = {
                "output": os.path.abspath(record),
                "force": bool(force),
                "compression": compression,
                "max_bag_duration_s": float(max_bag_duration_s),
                "max_bag_size_mb": float(max_bag_size_mb),
                "loop_rate_hz": float(cfg.rate_hz),
                "config_file": path,
                "run_info_file": info.name,
                **{k: v for k, v in ov.items() if k.startswith("senders.")},
            }
            procs["recorder"] = spawn_node(recorder_command(rec_params, ns_args))
        if live_port is not None:
            live = {q.name: q.value for q in live_params(cfg, spec, live_port)}
            procs["live_view"] = spawn_node(
                [
                    sys.executable,
                    "-m",
                    "piezo_scanner.ros.live_view_node",
                    "--ros-args",
                    *ns_args,
                    *_param_args(live, live),
                ]
            )
            # its start-up (foxglove, the server) done and its measurement subscription seen before
            # the loop's nodes start: the plant finds it with the others (min_subscribers does not
            # count it, as it does not subscribe to drive)
            seen = node.resolve_topic_name("measurement")
            t_live = time.monotonic()
            while node.count_subscribers(seen) < 2 and time.monotonic() - t_live < 30:
                code = procs["live_view"].poll()
                if code is not None:
                    raise PiezoScannerError(
                        f"node live_view exited with code {code} (see its output above)"
                    )
                time.sleep(0.05)
        commands: dict = {}
        procs.update(start_node_processes(path, ov, pin, extra_args=ns_args, commands=commands))
        finished_at = None  # when plant and controller had both finished (exit 0)
        paused_s, last_turn = 0.0, time.monotonic()  # wall time the plant said paused: no timeout
        while not col.complete() and not stop.stopped:
            if loop.spin_once(0.05):
                time.sleep(TAKE_BATCH_S)  # a listener of its own: take in batches
            turn = time.monotonic()
            if plant_status.get("paused"):
                paused_s += turn - last_turn
            last_turn = turn
            prog(col.count)
            for name, p in procs.items():
                if name == "recorder" and p.poll() is not None and col.count == 0:
                    # it never started (an output that cannot be written): the loop, waiting for it,
                    # would not
                    raise PiezoScannerError(
                        f"node recorder exited with code {p.returncode} before the loop started "
                        "(see its output above)"
                    )
                if name in LISTENERS and p.poll() is not None and name not in gone:
                    # a listener: the loop goes on without it (`run` reports a short recording at
                    # the end); a recorder that exits 0 has recorded the scan to its end
                    gone.add(name)
                    if name == "recorder" and p.returncode == 0 and col.count:
                        # it finished its file at the scan's end (end_with_scan), or was stopped:
                        # said below if the loop's samples do not all come within END_GRACE_S
                        quiet_exit = (time.monotonic(), col.count)
                        continue
                    print(
                        f"[run] the {name.replace('_', ' ')} exited (code {p.returncode}) at "
                        f"sample {col.count}: {LISTENERS[name]}",
                        file=sys.stderr,
                        flush=True,
                    )
                elif name not in LISTENERS and p.poll() is not None and p.returncode != 0:
                    again = sum(r["node"] == name for r in restarts)
                    if not respawn or name not in commands or again >= MAX_RESPAWNS:
                        raise NodeDied(name, p.returncode, col.count, n)
                    restarts.append(
                        {"node": name, "ended_by": exit_text(p.returncode), "sample": col.count}
                    )
                    print(
                        f"[run] node {name} ended by {exit_text(p.returncode)} at sample "
                        f"{col.count}: started again with the same command (--respawn)",
                        file=sys.stderr,
                        flush=True,
                    )
                    procs[name] = spawn_node(commands[name])
            loop_done = all(procs[k].poll() == 0 for k in ("plant_emulator", "pvpf_controller"))
            if loop_done:
                quiet_exit = None  # the recorder ended with the scan: its file is checked below
            if quiet_exit is not None and time.monotonic() - quiet_exit[0] > END_GRACE_S:
                print(
                    f"[run] the recorder exited (code 0) at sample {quiet_exit[1]}: "
                    f"{LISTENERS['recorder']}",
                    file=sys.stderr,
                    flush=True,
                )
                quiet_exit = None
            if loop_done:
                # the loop has ended: what has not come by now was never sent (or is lost)
                finished_at = finished_at or time.monotonic()
                if time.monotonic() - finished_at > END_GRACE_S:
                    if col.count < n:
                        print(
                            "[run] plant and controller have ended (exit 0), but "
                            f"{col.missing_text()}: the figures are those of the samples up to "
                            "the first missing one",
                            file=sys.stderr,
                            flush=True,
                        )
                    break
            if time.monotonic() - t0 - paused_s > timeout_s:
                raise PiezoScannerError(
                    f"the graph did not finish within {timeout_s:g} s: {col.count}/{n} "
                    f"measurements came; {col.missing_text()}"
                )
    except KeyboardInterrupt:
        interrupted = True
    except BaseException:
        failed = True  # the run ends with an error: no waiting for the loop to finish by itself
        raise
    finally:
        interrupted = interrupted or stop.stopped
        stop.restore()
        wall = time.monotonic() - t0
        # plant and controller end by themselves once the scan is done (after everyone has
        # acknowledged their last messages): give them that time, as a signal while a process exits
        # ends it by signal. Then the generator (it serves late joiners until stopped), the recorder
        # last, each by SIGTERM: a node stops on it as on Ctrl-C, and a process still importing its
        # modules (a run that failed at once) ends quietly, where a SIGINT would print a
        # KeyboardInterrupt traceback.
        if not interrupted and not failed:
            for name in ("plant_emulator", "pvpf_controller"):
                if name in procs:
                    try:
                        procs[name].wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        pass
        for name in sorted(procs, key=lambda k: k == "recorder"):
            p = procs[name]
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
            if name != "recorder":
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
        for name, p in procs.items():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        take_all(status_sub, on_status)  # the plant's final status, sent before it exited
        take_all(zero_sub, on_zero)
        take_all(ref_sub, on_reference)
        node.destroy_node()
        ctx.try_shutdown()
    prog(col.count, force=True)
    codes = {name: p.returncode for name, p in procs.items()}
    statuses = {"exit_codes": codes, "restarts": restarts, "loop_gaps": col.gaps()}
    if plant_status.get("resets"):
        statuses["resets"] = plant_status["resets"]  # the figures: of the run after the last one
    run = _finish(
        cfg,
        spec,
        col,
        wall,
        interrupted,
        statuses,
        plant_status.get("saturated", 0),
        None,
        foreign,
        paused_s=paused_s,
    )
    return run
