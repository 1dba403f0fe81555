"""`piezo-scanner run`, composed: every node in this process, the per-sample messages
intra-process (:mod:`piezo_scanner.ros.intra_process`), the samples collected from the plant
node itself.
"""

from __future__ import annotations

import json
import os
import sys
import time

from piezo_scanner.core.config import cfg_path
from piezo_scanner.core.errors import (
    is_disk_full,
    os_error_text,
)
from piezo_scanner.loop import wire
from piezo_scanner.ros.lifecycle import StopFlag, init_context
from piezo_scanner.ros.parameters import (
    NODE_OVERRIDES,
    takes,
    watch_rate,
)
from piezo_scanner.ros.plant_emulator_node import PlantEmulator
from piezo_scanner.ros.pvpf_controller_node import PVPFController
from piezo_scanner.ros.raster_generator_node import RasterGenerator
from piezo_scanner.ros.run_graph import (
    GraphRun,
    Progress,
    collector,
    finish,
    live_params,
    live_wait,
    namespace_args,
    plan_run,
    status_dict,
)
from piezo_scanner.ros.spin import spin_nodes
from piezo_scanner.scan.spec import ScanSpec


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

    plan, n, ov = plan_run(config, spec)
    cfg = plan.cfg
    watch_rate_hz = watch_rate(cfg.params)  # refused here, before any node starts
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
    col = collector(plan, n, keep_samples)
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

            mirror = Mirror(
                [],
                ns_args + (["--log-level", log_level] if log_level else []),
                watch_rate_hz=watch_rate_hz,
            )
            intra = IntraProcess(mirror)
            for node in nodes:
                node.use_intra_process(intra)
            # with the graph: a watcher finds its writers by the time it matters
            mirror.start({t: len(q) for t, q in intra.queues.items()})
        plant.on_sample = col.on_sample
        gen.on_block = col.on_block

        def on_reset() -> None:
            # the plant's reset service: the run's record starts again with the scan (its samples
            # before the reset share their indices with those after it)
            nonlocal col
            col = collector(plan, n, keep_samples)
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
                statuses[node.get_name()] = status_dict(node)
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
    return finish(cfg, spec, col, wall, interrupted, statuses, saturated, zero, paused_s=paused_s)
