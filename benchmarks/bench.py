"""Benchmarks that print figures (not timed tests): ``python -m benchmarks.bench sim``.

Each figure is the median of several runs; the machine is named first. These machines are shared
and noisy: compare ratios and medians, not single runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import sys
import time
from dataclasses import replace

import numpy as np


def machine() -> str:
    cpu = "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    python = platform.python_version()
    return (
        f"{platform.node()}: {cpu}, {os.cpu_count()} cores, Python {python}, numpy {np.__version__}"
    )


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_sim(repeats: int = 5) -> dict:
    from piezo_scanner.core.controller import LoopController, design_for
    from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
    from piezo_scanner.loop.simulator import run_block, run_stepped
    from piezo_scanner.scan.reference import make_references
    from piezo_scanner.scan.spec import ScanSpec

    cfg = InstrumentConfig.load("voltage")
    lin = replace(cfg, hysteresis=None)
    n = 20000
    cmds = (np.random.default_rng(0).standard_normal((n, 2)) * 10).tolist()

    def plant_steps(c):
        ins = Instrument(c)
        step = ins.step
        return lambda: [step(a, b) for a, b in cmds]

    ctrl = LoopController(design_for(cfg.axis, "pvpf"), cfg.dt)

    def ctrl_steps():
        step = ctrl.step
        for a, b in cmds:
            step(a, b, 0.0, 0.0)

    res = {
        "plant_step_us_linear": median_time(plant_steps(lin), repeats) / n * 1e6,
        "plant_step_us_hysteresis": median_time(plant_steps(cfg), repeats) / n * 1e6,
        "controller_step_us_two_axes": median_time(ctrl_steps, repeats) / n * 1e6,
    }
    spec = ScanSpec(duration_s=60.0, controller="pvpf", feedforward="none", y_amplitude=10.0)
    refs = make_references(lin, spec)
    N = len(refs.t)
    res["offline_block_samples_per_s"] = N / median_time(
        lambda: run_block(lin, spec, refs), repeats
    )
    spec_s = ScanSpec(duration_s=1.0, amplitude=32.0, controller="pvpf")
    refs_s = make_references(cfg, spec_s)
    res["offline_stepped_hysteresis_samples_per_s"] = len(refs_s.t) / median_time(
        lambda: run_stepped(cfg, spec_s, refs_s), max(3, repeats // 2)
    )
    res["offline_stepped_linear_samples_per_s"] = len(refs_s.t) / median_time(
        lambda: run_stepped(lin, spec_s, refs_s), max(3, repeats // 2)
    )
    return res


def _own_domain() -> None:
    """This benchmark's graphs talk on a ROS domain of their own, on this host only (unless the
    caller chose)."""
    from piezo_scanner.ros.domains import own_domain

    own_domain()


def _loop_spec(seconds: float):
    """The scan of the loop benchmarks: PVPF with closed-loop feed-forward and the slow y axis."""
    from piezo_scanner.scan.spec import ScanSpec

    return ScanSpec(
        duration_s=seconds, controller="pvpf", feedforward="closed-loop", y_amplitude=10.0
    )


LOOP_ROWS = (
    # name, what it runs
    ("composed, with recorder", "the main job: `run --out`, the recorder composed"),
    ("composed", "`run`: the three nodes in one process"),
    (
        "composed, with recorder, DDS",
        "`run --out --no-intra-process`: every message through Fast DDS",
    ),
    ("composed, DDS", "`run --no-intra-process`"),
    ("processes, with recorder", "`run --processes --out`"),
    ("processes", "`run --processes`: its collector takes every sample"),
    (
        "processes, with recorder, data sharing",
        "`run --processes --out --transport data_sharing` (a process of its own)",
    ),
    ("nodes alone", "one process per node, as ros2 run starts them"),
    ("nodes alone, idle cores halt", "the same, no CPU wake-up latency request"),
    ("nodes alone, data sharing", "the same with PIEZO_SCANNER_TRANSPORT=data_sharing"),
    ("naive baseline", "benchmarks/naive_graph.py: executor, typed messages, one process"),
)


def bench_loop(repeats: int = 5, seconds: float = 1.0, rows=None) -> dict:
    """Lock-step samples/s of the graph, every row of LOOP_ROWS, the runs of the rows interleaved
    (round by round) so that the machine's drift spreads over all of them. The figure is the
    loop's own rate, start-up left out. Each naive run is also checked against the offline
    simulator (bit for bit)."""
    import tempfile

    _own_domain()
    from benchmarks.naive_graph import run_naive
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.ros.processes import run_processes

    names = [r[0] for r in LOOP_ROWS if rows is None or r[0] in rows]
    out = {name: {"runs": []} for name in names}
    off, _ = simulate(InstrumentConfig.load("config/voltage.yaml"), _loop_spec(seconds), "stepped")
    naive_equal = []
    with tempfile.TemporaryDirectory() as tmp:
        bag = os.path.join(tmp, "loop.mcap")

        def one(name: str) -> float:
            spec = _loop_spec(seconds)
            if name.endswith("data sharing"):
                return _data_sharing_rate(name, seconds, bag)
            if name.startswith("composed") or name.startswith("processes"):
                record = bag if "with recorder" in name else None
                kw = dict(progress=False, record=record, force=True)
                if name.startswith("composed"):
                    run = run_composed(
                        "config/voltage.yaml", spec, intra_process=not name.endswith("DDS"), **kw
                    )
                else:
                    run = run_processes("config/voltage.yaml", spec, **kw)
                return run.metrics["real_time_factor"] * 20000.0
            if name == "naive baseline":
                rate, u, V, d = run_naive("config/voltage.yaml", spec)
                naive_equal.append(
                    bool(np.array_equal(u, off.u) and np.array_equal(V, off.V))
                    and bool(np.array_equal(d, off.d))
                )
                return rate
            return _processes_clock_rate(seconds, 0 if name == "nodes alone" else -1)

        for _ in range(repeats):
            for name in names:
                out[name]["runs"].append(one(name))
    for name in names:
        out[name]["samples_per_s"] = statistics.median(out[name]["runs"])
    out["naive_bit_for_bit"] = naive_equal
    return out


def print_loop(r: dict, repeats: int) -> None:
    print(
        f"median of {repeats} runs of 1 s simulated (20,000 samples), PVPF + closed-loop "
        "feed-forward, the rows' runs interleaved; samples/s of the loop (start-up left out)"
    )
    naive = r.get("naive baseline", {}).get("samples_per_s")
    for name, what in LOOP_ROWS:
        if name not in r:
            continue
        v = r[name]["samples_per_s"]
        runs = ", ".join(f"{x:,.0f}" for x in r[name]["runs"])
        ratio = f"  x{v / naive:4.2f} naive" if naive else ""
        print(f"  {name:29s} {v:9,.0f} samples/s  RTF {v / 20000:5.2f}{ratio}  (runs: {runs})")
        print(f"  {'':29s} {what}")
    if r.get("naive_bit_for_bit"):
        same = "yes" if all(r["naive_bit_for_bit"]) else "NO"
        print(f"  naive baseline's samples equal to the offline simulator's, bit for bit: {same}")


def _data_sharing_rate(name: str, seconds: float, bag: str) -> float:
    """A row with Fast DDS's data sharing (ros/transport.py): `run --processes --out` in a process
    of its own (its collector's participant then shares too), or the nodes alone started with the
    variable that selects it."""
    import subprocess

    from piezo_scanner.ros.transport import TRANSPORT_ENV

    if name.startswith("processes"):
        spec = _loop_spec(seconds)
        cmd = [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--config"]
        cmd += ["config/voltage.yaml", "--processes", "--transport", "data_sharing", "--force"]
        cmd += ["--controller", spec.controller, "--feedforward", spec.feedforward]
        cmd += ["--y-amplitude", str(spec.y_amplitude), "--duration", str(seconds)]
        cmd += ["--out", bag, "--json", "--quiet"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            raise RuntimeError(f"{name}: exit {r.returncode}: {r.stderr[-500:]}")
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1]
        return json.loads(line)["real_time_factor"] * 20000.0
    before = os.environ.get(TRANSPORT_ENV)
    os.environ[TRANSPORT_ENV] = "data_sharing"  # the node processes select it as they start
    try:
        return _processes_clock_rate(seconds, 0)
    finally:
        if before is None:
            os.environ.pop(TRANSPORT_ENV)
        else:
            os.environ[TRANSPORT_ENV] = before


def _processes_clock_rate(seconds: float = 1.0, cpu_wake_latency_us: int = 0) -> float:
    """One process per node and nothing else on the per-sample topics: the loop's samples/s from the
    plant's /clock (every 200 samples), start-up left out. The nodes' own processes, as `ros2 run`
    starts them, with their CPU wake-up latency request (-1: none)."""
    import subprocess

    from rosgraph_msgs.msg import Clock

    from piezo_scanner.core.config import cfg_path
    from piezo_scanner.ros.lifecycle import init_context
    from piezo_scanner.ros.processes import start_node_processes
    from piezo_scanner.ros.qos import CLOCK_QOS
    from piezo_scanner.ros.run_graph import prepare

    cfg, n, ov = prepare("config/voltage.yaml", _loop_spec(seconds))
    ov["min_subscribers"] = 1
    # the generator and this listener: a short loop could end before it hears
    ov["min_clock_subscribers"] = 2
    ov["cpu_wake_latency_us"] = cpu_wake_latency_us
    path = os.path.abspath(cfg_path("config/voltage.yaml"))
    ctx = init_context([])
    import rclpy

    node = rclpy.create_node("bench_clock", context=ctx)
    marks = []
    node.create_subscription(
        Clock,
        "/clock",
        lambda m: marks.append(
            (time.perf_counter(), round((m.clock.sec + m.clock.nanosec * 1e-9) * cfg.rate_hz))
        ),
        CLOCK_QOS,
    )
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    procs = []
    try:
        procs = list(start_node_processes(path, ov, extra_args=("--log-level", "warn")).values())
        t0 = time.monotonic()
        while (not marks or marks[-1][1] < n - 200) and time.monotonic() - t0 < 120:
            ex.spin_once(timeout_sec=0.05)
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, 2)
            except ProcessLookupError:
                pass
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:  # never leave a node behind in the domain
                p.kill()
                p.wait()
        ex.shutdown()
        rclpy.shutdown(context=ctx)
    if len(marks) < 10:
        raise RuntimeError(f"only {len(marks)} /clock messages heard")
    (t1, s1), (t2, s2) = marks[len(marks) // 10], marks[-1]
    return (s2 - s1) / (t2 - t1)


def _flood(n: int, rate_msgs: float | None, tmp: str) -> dict:
    """Publish n small Measurement messages (at rate_msgs/s, or as fast as possible) to a
    recorder process."""
    import signal
    import subprocess

    import rclpy
    from piezo_scanner_msgs.msg import Measurement
    from rclpy.duration import Duration

    from piezo_scanner.loop import wire
    from piezo_scanner.recordings.read import load
    from piezo_scanner.ros.qos import SAMPLE_QOS

    path = os.path.join(tmp, f"flood_{n}_{int(rate_msgs or 0)}.mcap")
    from piezo_scanner.ros.processes import recorder_command

    p = subprocess.Popen(
        recorder_command({"output": path, "force": True, "topics": ["measurement"]}),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("flood", context=ctx)
    pub = node.create_publisher(Measurement, "measurement", SAMPLE_QOS)
    while pub.get_subscription_count() == 0:
        time.sleep(0.05)
    time.sleep(0.5)
    payloads = [
        wire.pack_measurement(k, *wire.stamp_of(k, 20000.0), 1.0, 2.0, 3.0, 4.0) for k in range(n)
    ]
    t0 = time.perf_counter()
    for k, data in enumerate(payloads):
        if rate_msgs and k % 100 == 0:
            lag = k / rate_msgs - (time.perf_counter() - t0)
            if lag > 0:
                time.sleep(lag)
        pub.publish(data)
    pub.wait_for_all_acked(Duration(seconds=30))
    sent_s = time.perf_counter() - t0
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)
    p.wait(timeout=60)
    node.destroy_node()
    ctx.try_shutdown()
    rec = load(path)
    meta = rec.metadata["piezo_scanner.recording"]
    got = len(rec.measurement)
    times = rec.measurement_times  # (the recorder records this topic alone)
    span = (times[1][0] - times[0][0]) / 1e9 if times else 0.0
    return {
        "sent": n,
        "recorded": got,
        "lost": n - got,
        "gaps": len(meta["gaps"]["measurement"]),
        "publish_s": sent_s,
        "recorder_span_s": span,
        "msgs_per_s": got / max(span, sent_s, 1e-9),
        "mb_per_s": got * len(payloads[0]) / 1e6 / max(span, sent_s, 1e-9),
        "file_mb": os.path.getsize(path) / 1e6,
    }


def bench_recorder(repeats: int = 3) -> dict:
    import tempfile

    _own_domain()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, rate in (("flood", None), ("paced 35k/s", 35000.0), ("paced 20k/s", 20000.0)):
            runs = [_flood(100_000, rate, tmp) for _ in range(repeats)]
            out[label] = runs
        from piezo_scanner.ros.processes import run_processes
        from piezo_scanner.scan.spec import ScanSpec

        path = os.path.join(tmp, "graph.mcap")
        run = run_processes(
            "config/voltage.yaml",
            ScanSpec(duration_s=1.0, y_amplitude=10.0, feedforward="closed-loop"),
            progress=False,
            record=path,
        )
        from piezo_scanner.recordings.read import load

        meta = load(path).metadata["piezo_scanner.recording"]
        out["graph"] = {
            "samples": run.metrics["samples"],
            "gaps": meta["gaps"],
            "messages": meta["messages"],
            "samples_per_s": run.metrics["real_time_factor"] * 20000,
        }
    return out


def _ctypes_pingpong_child(role: str, n: int, seconds: float) -> None:
    """The ping-pong's 'a' or 'b' with rcl's wait, take and publish called through ctypes
    (benchmarks/rcl_ctypes.py) instead of rclpy's binding; the same messages, QoS and topics."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rclpy.node import Node

    from benchmarks.rcl_ctypes import Publisher, Waiter
    from piezo_scanner.loop import wire
    from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
    from piezo_scanner.ros.lifecycle import init_context
    from piezo_scanner.ros.qos import SAMPLE_QOS

    ctx = init_context([])
    node = Node(f"pingpong_ctypes_{role}", context=ctx)
    out_t, in_t = (DriveCommand, Measurement) if role == "a" else (Measurement, DriveCommand)
    out_name, in_name = ("ping", "pong") if role == "a" else ("pong", "ping")
    pub = node.create_publisher(out_t, out_name, SAMPLE_QOS, **LEAN_PUB)
    sub = node.create_subscription(in_t, in_name, lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB)
    waiter, fast_pub = Waiter(ctx, [sub]), Publisher(pub)
    t0 = time.monotonic()
    if role == "a":
        while (
            pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1
        ) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        time.sleep(0.5)
        got = 0
        t = time.perf_counter()
        fast_pub.publish(wire.pack_drive(0, 0, 0, 1.0, 2.0))
        while got < n and time.perf_counter() - t < seconds:
            for i in waiter.wait(1_000_000_000):
                while waiter.take(i) is not None:
                    got += 1
                    if got < n:
                        fast_pub.publish(wire.pack_drive(got, 0, 0, 1.0, 2.0))
        print(json.dumps({"round_trips_per_s": got / (time.perf_counter() - t)}), flush=True)
    else:
        while time.monotonic() - t0 < seconds:
            for i in waiter.wait(100_000_000):
                while (b := waiter.take(i)) is not None:
                    k = wire.unpack_drive(b)[0]
                    fast_pub.publish(wire.pack_measurement(k, 0, 0, 1.0, 2.0, 3.0, 4.0))
    os._exit(0)


def _pingpong_child(role: str, n: int, seconds: float, readers: int, spin_us: int = 0) -> None:
    """One side of the bare transport ping-pong: 'a' sends and times, 'b' echoes, 'c' listens to
    both; 'a' and 'b' wait spinning on take for ``spin_us`` before they block (spin_wait_us);
    ``readers`` -2: the ctypes flavour (:func:`_ctypes_pingpong_child`)."""
    if readers == -2:
        return _ctypes_pingpong_child(role, n, seconds)
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rclpy.node import Node

    from piezo_scanner.loop import wire
    from piezo_scanner.ros.intra_process import LEAN_PUB, LEAN_SUB
    from piezo_scanner.ros.lifecycle import init_context
    from piezo_scanner.ros.qos import SAMPLE_QOS
    from piezo_scanner.ros.spin import RawLoop

    ctx = init_context([])
    node = Node(f"pingpong_{role}", context=ctx)
    t0 = time.monotonic()
    if role == "a":
        pub = node.create_publisher(DriveCommand, "ping", SAMPLE_QOS, **LEAN_PUB)
        sub = node.create_subscription(
            Measurement, "pong", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
        )
        got = [0]

        def on_pong(_b):
            got[0] += 1
            if got[0] < n:
                pub.publish(wire.pack_drive(got[0], 0, 0, 1.0, 2.0))

        loop = RawLoop(ctx, [(sub, on_pong)], spin_s=spin_us * 1e-6)
        while (
            pub.get_subscription_count() < readers or sub.get_publisher_count() < 1
        ) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        time.sleep(0.5)
        t = time.perf_counter()
        pub.publish(wire.pack_drive(0, 0, 0, 1.0, 2.0))
        while got[0] < n and time.perf_counter() - t < seconds:
            loop.spin_once(1.0)
        print(json.dumps({"round_trips_per_s": got[0] / (time.perf_counter() - t)}), flush=True)
    elif role == "b":
        pub = node.create_publisher(Measurement, "pong", SAMPLE_QOS, **LEAN_PUB)
        sub = node.create_subscription(
            DriveCommand, "ping", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB
        )
        loop = RawLoop(
            ctx,
            [
                (
                    sub,
                    lambda b: pub.publish(
                        wire.pack_measurement(wire.unpack_drive(b)[0], 0, 0, 1.0, 2.0, 3.0, 4.0)
                    ),
                )
            ],
            spin_s=spin_us * 1e-6,
        )
        while time.monotonic() - t0 < seconds:
            loop.spin_once(0.1)
    else:
        subs = [
            node.create_subscription(t, name, lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB)
            for t, name in ((DriveCommand, "ping"), (Measurement, "pong"))
        ]
        loop = RawLoop(ctx, [(x, lambda b: None) for x in subs])
        while time.monotonic() - t0 < seconds:
            loop.spin_once(0.05)
    os._exit(0)


def _udp_child(role: str, n: int, port: int) -> None:
    """Plain UDP ping-pong on the loopback, no middleware: the machine's floor for a hop between
    processes. 'b' echoes (and prints its port first), 'a' sends, times and prints the rate."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(30.0)
    if role == "b":
        s.bind(("127.0.0.1", 0))
        print(s.getsockname()[1], flush=True)
        for _ in range(n):
            data, peer = s.recvfrom(256)
            s.sendto(data, peer)
    else:
        data = bytes(60)
        to = ("127.0.0.1", port)
        t = time.perf_counter()
        for _ in range(n):
            s.sendto(data, to)
            s.recvfrom(256)
        print(json.dumps({"round_trips_per_s": n / (time.perf_counter() - t)}), flush=True)
    os._exit(0)


PINGPONG_SPIN_US = 1000  # the spinning wait of the ping-pong's case with one


def build_rcl_pingpong(out_dir: str) -> str:
    """benchmarks/rcl_pingpong.c compiled against the venv's rcl (its headers, libraries, and the
    wheels' vendored ones: the loader finds them through the executable's RPATH); its path. A
    RuntimeError with the compiler's output when it does not build."""
    import glob
    import subprocess
    import sysconfig

    venv = sys.prefix
    src = os.path.join(os.path.dirname(os.path.abspath(__file__)), "rcl_pingpong.c")
    exe = os.path.join(out_dir, "rcl_pingpong")
    site = sysconfig.get_paths()["purelib"]
    libdirs = [os.path.join(venv, "lib"), sysconfig.get_config_var("LIBDIR")]
    libdirs += sorted(glob.glob(os.path.join(site, "*.libs")))
    rpath = ":".join(libdirs)
    inc = [f"-I{d}" for d in sorted(glob.glob(os.path.join(venv, "include", "*", "")))]
    pyver = sysconfig.get_config_var("LDVERSION") or sysconfig.get_python_version()
    cmd = [
        "gcc", "-O2", "-o", exe, src, *inc,
        *(f"-L{d}" for d in libdirs[:2]),
        f"-Wl,--disable-new-dtags,-rpath,{rpath}", f"-Wl,-rpath-link,{rpath}",
        # (the wheels' librcl loads message libraries that need libpython's symbols)
        "-Wl,--allow-shlib-undefined,--no-as-needed", f"-lpython{pyver}",
        "-lrcl", "-lrcutils", "-lrmw", "-lrosidl_runtime_c",
        "-lpiezo_scanner_msgs__rosidl_typesupport_c", "-lpiezo_scanner_msgs__rosidl_generator_c",
    ]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"rcl_pingpong.c did not build: {r.stderr[-2000:]}")
    return exe


def bench_pingpong(repeats: int = 3, n: int = 10000) -> dict:
    """The transport's ceiling for (b): bare lock-step ping-pong of our raw messages between two
    processes pinned to different cores (the loop's two hops per sample, no physics), without and
    with a third process listening to both topics (as the collector does), and plain UDP sockets
    (the machine's floor); each with the CPU wake-up latency request held, then without."""
    import subprocess

    _own_domain()
    from piezo_scanner.ros.cpu import CpuLatencyRequest, allowed_cores

    cores = allowed_cores()

    def spawn(args, core=None):  # a child of this benchmark, on ``core`` alone if given
        pre = (lambda: os.sched_setaffinity(0, {core})) if core is not None else None
        return subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench", *map(str, args)],
            stdout=subprocess.PIPE,
            text=True,
            preexec_fn=pre,
            stdin=subprocess.DEVNULL,
        )

    def child(role, core=None, readers=1, spin_us=0):
        return spawn(("pingpong-child", role, n, 30, readers, spin_us), core)

    def udp(role, core, port=0):
        return spawn(("udp-child", role, n, port), core)

    import tempfile

    build = tempfile.mkdtemp(prefix="rcl_pingpong_")
    try:
        rcl_exe = build_rcl_pingpong(build)
    except (RuntimeError, OSError) as exc:
        rcl_exe = None
        print(f"(no C ping-pong: {exc})", file=sys.stderr)

    def rcl(role, core, readers=1):
        pre = (lambda: os.sched_setaffinity(0, {core})) if core is not None else None
        args = [rcl_exe, "a", str(n), str(readers)] if role == "a" else [rcl_exe, "b", "60"]
        return subprocess.Popen(
            args, stdout=subprocess.PIPE, text=True, preexec_fn=pre, stdin=subprocess.DEVNULL
        )

    out = {}
    cases = [
        (f"{label}{', idle cores halt' if off else ''}", readers, off, spin)
        for off in (False, True)
        for label, readers, spin in (
            ("two processes", 1, 0),
            (f"two processes, waits spin {PINGPONG_SPIN_US} us", 1, PINGPONG_SPIN_US),
            ("plus a listener", 2, 0),
            ("Python, ctypes against rcl, two processes", -2, 0),
            ("C against rcl, two processes", -1, 0),
            ("plain UDP sockets", 0, 0),
        )
        if rcl_exe is not None or readers != -1
    ]
    for label, readers, off, spin in cases:
        rates = []
        request = CpuLatencyRequest(-1 if off else 0)
        if request.acquire():
            label += f" (request refused: {request.failure})"
        for _ in range(repeats):
            two = len(cores) >= 2
            if readers == 0:
                b = udp("b", cores[1] if two else None)
                procs = [b]
                a = udp("a", cores[0] if two else None, int(b.stdout.readline()))
            elif readers == -1:  # the C ping-pong against rcl
                procs = [rcl("b", cores[1] if two else None)]
                a = rcl("a", cores[0] if two else None)
            elif readers == -2:  # the ctypes flavour
                procs = [child("b", cores[1] if two else None, readers=-2)]
                a = child("a", cores[0] if two else None, -2)
            else:
                procs = [child("b", cores[1] if two else None, spin_us=spin)]
                if readers == 2:
                    procs.append(child("c"))
                a = child("a", cores[0] if two else None, readers, spin)
            line = a.communicate(timeout=120)[0].strip().splitlines()[-1]
            rates.append(json.loads(line)["round_trips_per_s"])
            for p in procs:
                p.kill()
                p.wait()
        request.release()
        out[label] = {"round_trips_per_s": statistics.median(rates), "runs": rates}
    return out


# the soak's events, in order: a 0.5 s SIGSTOP of each node, then kill -9 and a new process of each
# loop node
SOAK_EVENTS = (
    "stop:plant_emulator",
    "stop:pvpf_controller",
    "stop:raster_generator",
    "stop:recorder",
    "kill:plant_emulator",
    "kill:pvpf_controller",
    "kill:raster_generator",
)
ENDED = re.compile(r"ended: (.*): samples (\d+)-(\d+), ([\d.]+) s")


def bench_soak(
    seconds: float = 30.0,
    events=SOAK_EVENTS,
    stop_s: float = 0.5,
    window: int = 2000,
    progress=None,
) -> dict:
    """The graph by processes (generator, controller, plant and the recorder) for a scan of
    ``seconds``, while the events happen in turn, evenly spread over the scan: ``stop:<node>``
    (SIGSTOP for ``stop_s``, then SIGCONT), ``kill:<node>`` (SIGKILL; after the peer's timeout, the
    same node's command again). Then the recording is read back: its samples by index, the fault
    intervals of the nodes' status, and the traffic (messages per sample on drive and measurement)
    after each event."""
    import signal
    import subprocess
    import tempfile

    import rclpy
    from rosgraph_msgs.msg import Clock

    from piezo_scanner.core.config import cfg_path
    from piezo_scanner.ros.lifecycle import init_context
    from piezo_scanner.ros.processes import (
        node_command,
        recorder_command,
        spawn_node,
        start_node_processes,
    )
    from piezo_scanner.ros.qos import CLOCK_STATE_QOS
    from piezo_scanner.ros.run_graph import prepare

    _own_domain()
    say = progress or (lambda line: None)
    config = "config/voltage.yaml"
    cfg, n, ov = prepare(config, _loop_spec(seconds))
    ov["min_subscribers"] = 2  # the peer and the recorder
    path = os.path.abspath(cfg_path(config))
    tmp = tempfile.mkdtemp(prefix="soak_")
    out_path = os.path.join(tmp, "soak.mcap")
    ctx = init_context([])
    node = rclpy.create_node("soak_clock", context=ctx)
    newest = [-1]

    def on_clock(m):
        newest[0] = max(newest[0], round((m.clock.sec + m.clock.nanosec * 1e-9) * cfg.rate_hz))

    node.create_subscription(Clock, "/clock", on_clock, CLOCK_STATE_QOS)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    quiet = ("--log-level", "warn")
    procs: dict = {}
    done_events = []

    def spin_until(pred, timeout: float, what: str):
        t0 = time.monotonic()
        while not pred():
            ex.spin_once(timeout_sec=0.01)
            dead = [k for k, p in procs.items() if p.poll() not in (None, 0)]
            if dead:
                raise RuntimeError(
                    f"soak: {dead} exited with {[procs[k].returncode for k in dead]} waiting for "
                    f"{what}"
                )
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(
                    f"soak: timed out after {timeout:g} s waiting for {what} (sample {newest[0]})"
                )

    def signal_group(p, sig):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass

    t_start = time.monotonic()
    try:
        rec = {"output": out_path, "force": True, "loop_rate_hz": float(cfg.rate_hz)}
        procs["recorder"] = spawn_node(recorder_command(dict(rec, config_file=path), quiet))
        procs.update(start_node_processes(path, ov, extra_args=quiet))
        timeout = float(ov.get("timeout_s", 1.0))
        for i, ev in enumerate(events):
            what, name = ev.split(":", 1)
            at = n * (i + 1) // (len(events) + 1)
            spin_until(lambda: newest[0] >= at, 300, f"sample {at} (event {ev})")
            sample = newest[0]
            t_ev = time.monotonic()
            if what == "stop":
                signal_group(procs[name], signal.SIGSTOP)
                spin_until(lambda: time.monotonic() - t_ev >= stop_s, stop_s + 5, "the stop")
                signal_group(procs[name], signal.SIGCONT)
            elif what == "kill":
                victim = procs.pop(name)  # gone: not a node that failed
                victim.kill()
                victim.wait()
                # the others notice (their timeout), then a new process of the same node joins the
                # loop
                spin_until(
                    lambda: time.monotonic() - t_ev >= 1.5 * timeout,
                    5 + 2 * timeout,
                    "the peer's timeout",
                )
                procs[name] = spawn_node(node_command(name, path, ov, extra_args=quiet))
            else:
                raise ValueError(f"soak event {ev!r} (accepted: stop:<node> | kill:<node>)")
            done_events.append({"event": ev, "sample": sample, "wall_s": time.monotonic() - t_ev})
            say(f"[soak] {ev} at sample {sample}")
        loop_nodes = ("plant_emulator", "pvpf_controller")
        spin_until(
            lambda: all(procs[k].poll() is not None for k in loop_nodes), 600, "the end of the scan"
        )
        wall = time.monotonic() - t_start
        for name in (
            "raster_generator",
            "recorder",
        ):  # the generator serves late joiners until stopped
            signal_group(procs[name], signal.SIGINT)
            procs[name].wait(timeout=120)
        codes = {k: p.returncode for k, p in procs.items()}
    finally:
        for p in procs.values():  # nothing left behind, whatever happened
            if p.poll() is None:
                signal_group(p, signal.SIGCONT)
                signal_group(p, signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                signal_group(p, signal.SIGKILL)
                p.wait()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    out = soak_figures(out_path, n, done_events, window)
    out.update({"samples": n, "wall_s": wall, "exit_codes": codes, "recording": out_path})
    return out


def soak_figures(path: str, n: int, events: list, window: int = 2000) -> dict:
    """From a recording: its samples by index (read.load's, and every copy per index), the fault
    intervals of the nodes' status (`ended:` lines), and per event the messages per sample on drive
    and measurement."""
    from piezo_scanner_msgs.msg import ScannerStatus
    from rclpy.serialization import deserialize_message

    from piezo_scanner.loop import wire
    from piezo_scanner.recordings.mcap_reader import iter_raw
    from piezo_scanner.recordings.read import load

    rec = load(path)
    s = rec.samples()
    copies = {"drive": np.zeros(n, np.int64), "measurement": np.zeros(n, np.int64)}
    faults = {}
    for topic, schema, data, _, _ in iter_raw(path, recover=rec.recovered):
        kind = schema.rsplit("/", 1)[-1]
        if kind in ("DriveCommand", "Measurement"):
            k = (wire.unpack_drive if kind == "DriveCommand" else wire.unpack_measurement)(data)[0]
            if 0 <= k < n:
                copies["drive" if kind == "DriveCommand" else "measurement"][k] += 1
        elif kind == "ScannerStatus":
            msg = deserialize_message(data, ScannerStatus)
            for line in msg.faults:
                m = ENDED.match(line)
                if m:
                    faults.setdefault(
                        (msg.node, m.group(1), int(m.group(2)), int(m.group(3))), float(m.group(4))
                    )
    intervals = sorted(((a, b, node, what, t) for (node, what, a, b), t in faults.items()))
    traffic = []
    for ev in events:
        k = ev["sample"]
        d, m = copies["drive"], copies["measurement"]
        first = (
            d[k : k + window].mean() if k < n else 0.0,
            m[k : k + window].mean() if k < n else 0.0,
        )
        # the first sample from which `window` samples in a row have one drive and one measurement
        # each
        ok = (d == 1) & (m == 1)
        run = (
            np.convolve(ok[k:].astype(np.int64), np.ones(window, np.int64), "valid")
            if n - k >= window
            else []
        )
        back = (
            int(np.argmax(np.asarray(run) == window))
            if len(run) and np.any(np.asarray(run) == window)
            else None
        )
        after = (
            (d[k + back : k + back + window].mean(), m[k + back : k + back + window].mean())
            if back is not None
            else (float("nan"), float("nan"))
        )
        traffic.append({**ev, "first_window": first, "back_after": back, "after": after})
    gaps_copies = {t: _runs(c == 0) for t, c in copies.items()}
    return {
        "load": {
            "samples": s.n,
            "gaps": s.gaps,
            "duplicates": rec.duplicates,
            "rejected": rec.rejected,
            "foreign": getattr(rec, "foreign", {}),
            "counts": rec.counts,
        },
        "copies": {
            t: {
                "once": int(np.sum(c == 1)),
                "more": int(np.sum(c > 1)),
                "extra": int(np.sum(c[c > 1] - 1)),
                "none": int(np.sum(c == 0)),
                "gaps": gaps_copies[t],
            }
            for t, c in copies.items()
        },
        "faults": intervals,
        "traffic": traffic,
        "window": window,
    }


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def print_soak(r: dict) -> None:
    w = r["window"]
    print(
        f"soak: {r['samples']:,} samples ({r['samples'] / 20000:g} s simulated) in "
        f"{r['wall_s']:.1f} s wall; exit codes {r['exit_codes']}; recording {r['recording']}"
    )
    ld = r["load"]
    print(
        f"recording (read.load, joined by index, first valid copy kept): {ld['samples']:,} "
        f"samples; gaps {ld['gaps']}; duplicates {ld['duplicates']}; rejected {ld['rejected']}; "
        f"foreign {ld['foreign']}"
    )
    for t, c in r["copies"].items():
        inside = all(
            any(a <= g0 and g1 <= b for a, b, _, what, _ in r["faults"] if "not answering" in what)
            for g0, g1 in c["gaps"]
        )
        print(
            f"  {t:11s} every copy by index: once {c['once']:,}, more than once {c['more']:,} "
            f"({c['extra']:,} extra copies), none {c['none']:,} {c['gaps'][:8]}"
            + (f" (all inside a fault interval: {'yes' if inside else 'no'})" if c["gaps"] else "")
        )
    print("fault intervals (the nodes' status, 'ended:' lines):")
    for a, b, node, what, t in r["faults"]:
        print(f"  {node:17s} samples {a:>8,}-{b:<8,} {t:6.2f} s  {what}")
    if not r["faults"]:
        print("  none")
    print(
        f"traffic after each event: messages per sample (drive / measurement) over the {w:,} "
        f"samples after it, samples until {w:,} in a row have 1.00 / 1.00, and over the {w:,} "
        "samples from there"
    )
    print(
        f"  {'event':24s} {'at sample':>10s} {'first window':>14s} {'back to 1.00 after':>19s} "
        f"{'then':>12s}"
    )
    for e in r["traffic"]:
        f, a = e["first_window"], e["after"]
        back = "never" if e["back_after"] is None else f"{e['back_after']:,} samples"
        print(
            f"  {e['event']:24s} {e['sample']:>10,} {f[0]:6.3f} / {f[1]:5.3f} {back:>19s} "
            f"{a[0]:5.3f} / {a[1]:5.3f}"
        )


def bench_lab(repeats: int = 5) -> dict:
    """What a lab adds to the graph, in one run: the live view's cost to the main job
    (benchmarks.live_cost: RTF without it, with it, and with a Foxglove client watching), and the
    scan across two emulated hosts against one host (benchmarks.two_hosts; None with the reason
    where network namespaces cannot be made)."""
    from benchmarks import live_cost, two_hosts

    _own_domain()
    out = {"live": live_cost.live_cost(repeats, 1.0)}
    reason = two_hosts.unavailable()
    out["two_hosts"] = (
        {"unavailable": reason}
        if reason
        else two_hosts.figures(duration_s=0.25, delays_us=(200, 1000), repeats=repeats)
    )
    return out


def print_lab(r: dict, repeats: int) -> None:
    print(
        f"live view: the main job composed with the recorder, 1 s simulated, RTF medians of "
        f"{repeats} interleaved runs"
    )
    for name, row in r["live"].items():
        cost = f"  {row['cost_pct']:+5.1f} % slower" if row.get("cost_pct") else ""
        print(f"  {name:22s} RTF {row['rtf']:5.2f}{cost}")
    h = r["two_hosts"]
    if "unavailable" in h:
        print(f"two hosts: not run: {h['unavailable']}")
        return
    print(
        f"two hosts (network namespaces, UDPv4, initial peers), 0.25 s simulated, RTF medians of "
        f"{repeats}: one host (run --processes) {h['rtf_one_host']:.3f}, two hosts "
        f"{h['rtf_two_hosts']:.3f} (x{h['rtf_two_hosts'] / h['rtf_one_host']:.2f}); samples "
        f"{h['samples']}, complete {h['complete']}, bit for bit {h['bit_for_bit']}"
    )
    for d in h.get("delays", []):
        print(
            f"  two hosts, {d['delay_us']:g} us sleep before each drive "
            f"({d['measured_sleep_us']:.0f} us measured): RTF {d['rtf']:.3f}, bit for bit "
            f"{d['bit_for_bit']}"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench")
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "pingpong-child":
        _pingpong_child(
            argv[1], int(argv[2]), float(argv[3]), int(argv[4]), int(argv[5]) if argv[5:] else 0
        )
        return 0
    if argv and argv[0] == "udp-child":
        _udp_child(argv[1], int(argv[2]), int(argv[3]))
        return 0
    p.add_argument(
        "what", choices=["sim", "loop", "recorder", "pingpong", "soak", "lab", "long", "mcap"]
    )
    p.add_argument(
        "--lengths",
        default="5,60,600",
        help="long: the scans' simulated lengths, s, comma-separated",
    )
    p.add_argument("--modes", default="composed,processes", help="long: composed, processes")
    p.add_argument("--plot", default=None, help="long: RSS against simulated time to this PNG")
    p.add_argument("--json-out", default=None, help="long: every figure and sample to this JSON")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--rows", default=None, help="loop: only these rows, separated by ';' (default: all)"
    )
    p.add_argument(
        "--seconds", type=float, default=30.0, help="soak: the scan's simulated length, s"
    )
    p.add_argument(
        "--events",
        default=",".join(SOAK_EVENTS),
        help="soak: the events in turn, comma-separated: stop:<node> (SIGSTOP 0.5 s) | kill:<node> "
        "(kill -9 and a new process), <node> one of plant_emulator, pvpf_controller, "
        "raster_generator (and recorder for stop)",
    )
    a = p.parse_args(argv)
    print(f"machine: {machine()}")
    if a.what == "long":
        from benchmarks.long_scan import main as long_main

        lengths = [float(x) for x in a.lengths.split(",") if x]
        return long_main(lengths, [m for m in a.modes.split(",") if m], a.plot, a.json_out)
    if a.what == "mcap":
        from benchmarks.mcap_write import main as mcap_main

        return mcap_main(["--repeats", str(max(1, a.repeats))])
    if a.what == "lab":
        print_lab(bench_lab(max(1, a.repeats)), max(1, a.repeats))
    if a.what == "sim":
        r = bench_sim(a.repeats)
        print(f"median of {a.repeats} runs")
        print(
            f"  plant step (2 axes, linear)        {r['plant_step_us_linear']:7.2f} us/sample   "
            "(target <= 10)"
        )
        print(
            f"  plant step (2 axes, hysteresis on) {r['plant_step_us_hysteresis']:7.2f} us/sample"
        )
        print(
            f"  PVPF controller step (2 axes)      {r['controller_step_us_two_axes']:7.2f} "
            "us/sample   (target <= 10)"
        )
        print(
            f"  offline, block LTI (closed loop)   {r['offline_block_samples_per_s'] / 1e6:7.2f} M "
            "samples/s (target >= 5)"
        )
        print(
            "  offline, stepped, linear           "
            f"{r['offline_stepped_linear_samples_per_s'] / 1e3:7.1f} k samples/s"
        )
        print(
            "  offline, stepped, hysteresis on    "
            f"{r['offline_stepped_hysteresis_samples_per_s'] / 1e3:7.1f} k samples/s"
        )
    if a.what == "recorder":
        r = bench_recorder(max(1, a.repeats))
        print(
            "recorder in its own process; the publisher reliable keep-all (SAMPLE_QOS), the "
            f"recorder's queue queue_depth deep; median of {max(1, a.repeats)} runs of 100,000 "
            "Measurement messages (60 bytes); 'published' is the publisher's own rate (its "
            "slow-down instead of losses)"
        )
        for label in ("flood", "paced 35k/s", "paced 20k/s"):
            runs = r[label]
            med = statistics.median(x["msgs_per_s"] for x in runs)
            mb = statistics.median(x["mb_per_s"] for x in runs)
            pub = statistics.median(x["sent"] / x["publish_s"] for x in runs)
            lost = [x["lost"] for x in runs]
            print(
                f"  {label:12s} published {pub:9,.0f} msgs/s, recorded {med:9,.0f} msgs/s  "
                f"{mb:5.2f} MB/s  lost per run {lost}"
            )
        g = r["graph"]
        gaps = sum(len(v) for v in g["gaps"].values())
        print(
            f"  graph, one process per node, 1 s simulated: {g['samples']} samples at "
            f"{g['samples_per_s']:,.0f}/s, recorded {g['messages']}, gaps {gaps}"
        )
    if a.what == "pingpong":
        r = bench_pingpong(max(1, a.repeats))
        print(
            "bare ping-pong of raw DriveCommand/Measurement between two pinned processes, 10,000 "
            f"round trips; median of {max(1, a.repeats)} runs (the ceiling of 'loop' case (b)); a "
            "CPU wake-up latency request of 0 us held, then none ('idle cores halt'); a hop is "
            "half a round trip"
        )
        for label, v in r.items():
            runs = ", ".join(f"{x:,.0f}" for x in v["runs"])
            rt = v["round_trips_per_s"]
            print(
                f"  {label:40s} {rt:9,.0f} round trips/s  {0.5e6 / rt:6.1f} us a hop  (runs: "
                f"{runs})"
            )
    if a.what == "soak":
        events = tuple(e for e in a.events.split(",") if e)
        print(
            f"soak: the graph by processes (generator, controller, plant, recorder), {a.seconds:g} "
            f"s simulated, events in turn: {', '.join(events)}",
            flush=True,
        )
        print_soak(bench_soak(a.seconds, events, progress=lambda line: print(line, flush=True)))
    if a.what == "loop":
        rows = [x.strip() for x in a.rows.split(";") if x.strip()] if a.rows else None
        unknown = set(rows or ()) - {name for name, _ in LOOP_ROWS}
        if unknown:
            p.error(f"--rows: no row {sorted(unknown)} (rows: {[n for n, _ in LOOP_ROWS]})")
        r = bench_loop(max(1, a.repeats), rows=rows)
        print_loop(r, max(1, a.repeats))
        from piezo_scanner.ros.cpu import NO_REQUEST_US, in_force

        now = in_force()
        print(
            "  CPU wake-up latency in force after the runs: "
            f"{now if now is not None else 'unknown'} us ({NO_REQUEST_US}: no request)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
