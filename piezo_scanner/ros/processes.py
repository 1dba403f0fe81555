"""`piezo-scanner run --processes`: one process per node, as `ros2 run` starts them; this process
only collects the samples (a subscriber of ``drive`` and ``measurement`` that follows the loop's
senders), and ends, restarts (``--respawn``) or names the nodes that die.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import time

from piezo_scanner.core.config import cfg_path
from piezo_scanner.core.errors import (
    NodeDied,
    PiezoScannerError,
    exit_text,
)
from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.loop.run_record import restart_index
from piezo_scanner.ros.cpu import allowed_cores
from piezo_scanner.ros.intra_process import LEAN_SUB
from piezo_scanner.ros.lifecycle import (
    TEARDOWN_S,
    StopFlag,
    child_env,
    destroy_within,
    init_context,
)
from piezo_scanner.ros.parameters import (
    NODE_OVERRIDES,
)
from piezo_scanner.ros.qos import REFERENCE_QOS, SAMPLE_QOS, STATUS_QOS, ZERO_DRIVE_QOS
from piezo_scanner.ros.run_graph import (
    GraphRun,
    Progress,
    collector,
    finish,
    live_params,
    namespace_args,
    param_args,
    plan_run,
    ros_namespace,
)
from piezo_scanner.ros.spin import TAKE_BATCH_S, RawLoop, take_all
from piezo_scanner.scan.spec import ScanSpec

NODE_MODULES = {
    "plant_emulator": "piezo_scanner.ros.plant_emulator_node",
    "pvpf_controller": "piezo_scanner.ros.pvpf_controller_node",
    "raster_generator": "piezo_scanner.ros.raster_generator_node",
}


def recorder_command(params: dict, extra_args=()) -> list[str]:
    """The command line of a recorder process with ``params`` (name -> value, each as ``-p
    name:=value``) after ``extra_args`` (``-r __ns:=/NS``, ``--log-level warn``)."""
    return [
        sys.executable,
        "-m",
        "piezo_scanner.ros.recorder_node",
        "--ros-args",
        *extra_args,
        *param_args(params, params),
    ]


START_S = 60.0  # the bound on the wall time before the first sample (imports, discovery), at least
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
        *param_args(node_ov, NODE_OVERRIDES[name]),
    ]


def spawn_node(cmd: list[str]) -> subprocess.Popen:
    """A node process of this one, in a session of its own (a Ctrl-C reaches it through this process
    only), that ends when this process dies, even by SIGKILL (graph.die_with_parent: a SIGTERM from
    the kernel, which a recorder handles as a stop, finishing its file)."""

    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True, env=child_env())


# the processes of `run --processes` that only listen: the loop goes on when one exits
RESET_LOOKBACK = 1024  # the collector's latest messages of each topic looked at on a reset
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
    timeout_s: float = 120.0,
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
    ``live_port``: the live view too, serving on that port. ``timeout_s``: the longest wall time
    without a new sample (the plant's pauses left out; before the first sample, at least
    START_S) before the run gives up.

    A loop node that ends by a signal or with an error code while the loop runs ends the run with
    :class:`piezo_scanner.core.errors.NodeDied` (naming it and how it ended); with ``respawn`` it
    is started again with the same command, and the loop resumes with it (docs/faults.md). The
    run ends once every sample has its drive and its measurement, or once plant and controller
    have both finished (exit 0) and ``END_GRACE_S`` has passed. The samples the plant drove zero
    (``zero_drive``) are its ``zero_driven``; those no message at all came for are its
    ``loop_gaps``.
    """
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ReferenceBlock, ScannerStatus
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message

    plan, n, ov = plan_run(config, spec)
    cfg = plan.cfg
    # each node follows the others' ids from the start: a rogue is never joined, and the collector
    # and the recorder keep to the loop's own messages
    ov.update(wire.loop_sender_ids())
    plant_id, ctrl_id = ov["senders.plant_id"], ov["senders.controller_id"]
    path = os.path.abspath(cfg_path(config))
    ns_args = namespace_args(namespace)
    ctx = init_context([])
    col = collector(plan, n, keep_samples)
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

    # the loop's latest messages of each topic, as they came: a reset's status may be taken after
    # the first messages of the scan that follows it (another topic, taken in the same turn)
    latest = {t: collections.deque(maxlen=RESET_LOOKBACK) for t in ("drive", "measurement")}

    def on_drive(b):
        try:
            k, _, _, x, y, sender = wire.unpack_drive(b)
        except ValueError:
            sender = None
        if sender != ctrl_id:
            foreign["drive"] += 1
            return
        latest["drive"].append((k, x, y))
        col.on_drive(k, x, y)

    def on_meas(b):
        try:
            k, _, _, vx, vy, dx, dy, sender = wire.unpack_measurement(b)
        except ValueError:
            sender = None
        if sender != plant_id:
            foreign["measurement"] += 1
            return
        latest["measurement"].append((k, vx, vy, dx, dy))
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
                col = collector(plan, n, keep_samples)
                # what of the new scan came before this status is the new record's
                for topic, add in (("drive", col.on_drive), ("measurement", col.on_measurement)):
                    got = list(latest[topic])
                    for m in got[restart_index([m[0] for m in got]) :]:
                        add(*m)
                    latest[topic].clear()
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
                    *param_args(live, live),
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
        progress = (None, time.monotonic())  # (samples taken, when that changed): the stall bound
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
            # a loop with no new drive or measurement for timeout_s of wall time (the plant's pauses
            # left out) ends the run; a long scan that runs takes as long as it takes
            taken = col.count + col.driven
            if taken != progress[0] or plant_status.get("paused"):
                progress = (taken, turn)
            elif turn - progress[1] > (timeout_s if taken else max(timeout_s, START_S)):
                raise PiezoScannerError(
                    f"the loop made no progress for {timeout_s:g} s of wall time: {col.count}/{n} "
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
        if not destroy_within([node], ctx):
            print(
                f"run: its own node {node.get_name()} was not destroyed within {TEARDOWN_S:.0f} s "
                "(Fast DDS blocked in its teardown); the run's figures are complete",
                file=sys.stderr,
            )
    prog(col.count, force=True)
    codes = {name: p.returncode for name, p in procs.items()}
    statuses = {"exit_codes": codes, "restarts": restarts, "loop_gaps": col.gaps()}
    if plant_status.get("resets"):
        statuses["resets"] = plant_status["resets"]  # the figures: of the run after the last one
    run = finish(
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
