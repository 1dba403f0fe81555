"""What a watcher costs the loop: the main job (`run --out`, the nodes and the recorder composed in
one process, PVPF with closed-loop feed-forward) without a watcher, with one attached for the whole
run, and with one stopped (SIGSTOP) for 5 s in the middle. The watcher is what `ros2 topic echo
measurement` is to the graph: a plain rclpy node in a process of its own, reliable keep-last 10,
one callback a message that formats it as text (:data:`ECHO`). The runs of the rows are
interleaved, round by round; each figure is the median of the loop's real-time factors (start-up
left out), with the recorder's gaps and the loop's timeouts of each run.

    python -m benchmarks.watch_cost [--repeats 3] [--seconds 2] [--stopped-seconds 16]
                                    [--watch-rates 1000]

``--watch-rates``: the watch mirror's ``watch_rate_hz`` of the watcher rows, one pair of rows per
value (0: every message the mirror can write), interleaved with the others.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROWS = ("no watcher", "watcher (topic echo)", "watcher stopped 5 s")


def rate_config(tmp: str, watch_rate_hz: float) -> str:
    """config/voltage.yaml with ``watch_rate_hz`` set, written in ``tmp``."""
    import yaml

    with open("config/voltage.yaml") as f:
        doc = yaml.safe_load(f)
    doc["/**"]["ros__parameters"]["watch_rate_hz"] = float(watch_rate_hz)
    path = os.path.join(tmp, f"watch_rate_{watch_rate_hz:g}.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(doc, f)
    return path


def echo_source(topic: str) -> str:
    """The watcher's program (a ros2 topic echo of ``topic``, without ros2cli)."""
    return f"""
import sys
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from piezo_scanner_msgs.msg import Measurement

rclpy.init()
node = rclpy.create_node("echo_watcher")
n = [0]
out = open(sys.argv[1], "w") if len(sys.argv) > 1 else sys.stdout

def on_msg(m):
    n[0] += 1
    out.write(f"sample: {{m.sample}}\\nstamp:\\n  sec: {{m.stamp.sec}}\\n  nanosec: "
              f"{{m.stamp.nanosec}}\\nv_x_minus: {{m.v_x_minus}}\\nv_y_minus: {{m.v_y_minus}}\\n"
              f"d_x: {{m.d_x}}\\nd_y: {{m.d_y}}\\n---\\n")

qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(Measurement, {topic!r}, on_msg, qos)
print("ready", flush=True)
ex = SingleThreadedExecutor()
ex.add_node(node)
try:
    while rclpy.ok():
        ex.spin_once(timeout_sec=0.1)
except KeyboardInterrupt:
    pass
finally:
    sys.stderr.write(f"echoed {{n[0]}}\\n")
"""


def start_watcher(topic: str) -> subprocess.Popen:
    """A `ros2 topic echo`-like watcher of ``topic`` in a process of its own (its text to
    /dev/null), once it has subscribed."""
    p = subprocess.Popen(
        [sys.executable, "-c", echo_source(topic), os.devnull],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    line = p.stdout.readline().strip()
    if line != "ready":
        p.kill()
        raise RuntimeError(f"the watcher did not start: {p.stderr.read()[-2000:]}")
    return p


def stop_watcher(p: subprocess.Popen) -> int:
    """Stop the watcher; the messages it echoed."""
    try:
        os.killpg(p.pid, signal.SIGCONT)
        os.killpg(p.pid, signal.SIGINT)
        err = p.communicate(timeout=20)[1]
    except (ProcessLookupError, subprocess.TimeoutExpired):
        p.kill()
        p.wait()
        return 0
    found = [line for line in err.splitlines() if line.startswith("echoed ")]
    return int(found[-1].split()[1]) if found else 0


def one_run(
    row: str, seconds: float, stopped_seconds: float, tmp: str, config: str = "config/voltage.yaml"
) -> dict:
    """One run of ``row``: the loop's RTF, the recorder's gaps, the loop nodes' timeouts, the
    samples recorded against the scan's."""
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.ros.plant_emulator_node import PlantEmulator
    from piezo_scanner.ros.run_graph import Collector
    from piezo_scanner.scan.spec import ScanSpec

    ns = f"watch{os.getpid()}"
    dur = stopped_seconds if row == ROWS[2] else seconds
    spec = ScanSpec(duration_s=dur, controller="pvpf", feedforward="closed-loop")
    watcher = None
    timer = None
    if row != ROWS[0]:
        watcher = start_watcher(f"/{ns}/measurement")
        time.sleep(1.0)  # discovered before the loop starts
        if row == ROWS[2]:

            def stop_for_5_s():
                os.killpg(watcher.pid, signal.SIGSTOP)
                time.sleep(5.0)
                os.killpg(watcher.pid, signal.SIGCONT)

            timer = threading.Timer(2.0, stop_for_5_s)
            timer.daemon = True
    plants = []
    made = PlantEmulator.__init__
    on_sample = Collector.on_sample

    def init(self, *a, **kw):
        made(self, *a, **kw)
        plants.append(self)

    def first_sample_waits_for_the_watcher(self, k, *rest):
        # the loop's figures count from its first sample: a watcher matched from there on (DDS
        # discovery between two processes takes up to a participant announcement, 0.5 s)
        if k == 0 and watcher is not None:
            out = plants[0].sample_out
            t = time.monotonic()
            while not out.outside() and time.monotonic() - t < 10.0:
                time.sleep(0.005)
            if timer is not None:
                timer.start()
        on_sample(self, k, *rest)

    PlantEmulator.__init__ = init
    Collector.on_sample = first_sample_waits_for_the_watcher
    try:
        run = run_composed(
            config,
            spec,
            progress=False,
            record=os.path.join(tmp, "watch.mcap"),
            force=True,
            namespace=ns,
            log_level="warn",
        )
    finally:
        PlantEmulator.__init__ = made
        Collector.on_sample = on_sample
        if timer is not None and timer.is_alive():
            timer.join()
        echoed = stop_watcher(watcher) if watcher is not None else 0
    rec = run.statuses["recorder"]
    return {
        "rtf": run.metrics["real_time_factor"],
        "gaps": sum(len(g) for g in rec["gaps"].values()),
        "timeouts": sum(
            run.statuses[n].get("timeouts", 0) for n in ("plant_emulator", "pvpf_controller")
        ),
        "recorded": rec["samples"],
        "samples": int(round(dur * 20000)),
        "through_dds": run.statuses["plant_emulator"].get("through_dds", 0),
        "mirror": run.statuses.get("watch_mirror", {}),
        "echoed": echoed,
    }


def bench_watch(
    repeats: int = 3, seconds: float = 2.0, stopped_seconds: float = 16.0, rates=(1000.0,)
) -> dict:
    """The rows' runs, keyed by the row's name and, for the watcher rows, ``watch_rate_hz``."""
    from benchmarks.bench import _own_domain

    _own_domain()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [(ROWS[0], "config/voltage.yaml")] + [
            (f"{row}, watch_rate_hz {r:g}", rate_config(tmp, r)) for r in rates for row in ROWS[1:]
        ]
        out = {name: [] for name, _ in rows}
        for _ in range(repeats):
            for name, config in rows:
                row = next(r for r in ROWS if name.startswith(r))
                out[name].append(one_run(row, seconds, stopped_seconds, tmp, config))
    return out


def print_watch(r: dict, repeats: int) -> None:
    base = statistics.median(x["rtf"] for x in r[ROWS[0]])
    width = max(len(row) for row in r)
    print(
        f"the main job composed with its recorder; median of {repeats} interleaved runs; a "
        "watcher: ros2 topic echo of measurement (reliable keep-last 10, text per message)"
    )
    for row, runs in r.items():
        rtf = statistics.median(x["rtf"] for x in runs)
        each = ", ".join(f"{x['rtf']:.2f}" for x in runs)
        print(
            f"  {row:{width}s} RTF {rtf:5.2f}  {rtf / base:6.1%} of no watcher  "
            f"(runs {each}; gaps "
            f"{[x['gaps'] for x in runs]}, timeouts {[x['timeouts'] for x in runs]}, "
            f"recorded {[min(x['recorded'].values()) for x in runs]} of "
            f"{runs[0]['samples']}, through DDS {[x['through_dds'] for x in runs]}, mirrored "
            f"{[x['mirror'].get('sent', 0) for x in runs]}, dropped for the watcher "
            f"{[x['mirror'].get('dropped', 0) for x in runs]}, echoed "
            f"{[x['echoed'] for x in runs]})"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.watch_cost")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seconds", type=float, default=2.0, help="simulated length of a run, s")
    p.add_argument(
        "--stopped-seconds",
        type=float,
        default=16.0,
        help="simulated length of the run whose watcher is stopped for 5 s, s",
    )
    p.add_argument(
        "--watch-rates",
        default="1000",
        help="comma-separated watch_rate_hz values of the watcher rows (0: unlimited)",
    )
    a = p.parse_args(argv)
    from benchmarks.bench import machine

    rates = [float(x) for x in a.watch_rates.split(",")]
    print(f"machine: {machine()}")
    print_watch(bench_watch(a.repeats, a.seconds, a.stopped_seconds, rates), a.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
