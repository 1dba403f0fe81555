"""What a rogue costs the loop: the recorded main job (`run --out`, PVPF with closed-loop
feed-forward), composed in one process and one process per node, each without and with a rogue
beside it for the whole run. The rogue is a plain rclpy node in a process of its own that
publishes plausible drives (finite, within the rails, consecutive indices, an id of its own) at
``--rate-hz`` (2 kHz), reliable keep-all as the controller does. The runs are interleaved, round by
round; each figure is the median of the loop's real-time factors (start-up left out), with the
samples the recording missed and whether the samples were the offline run's.

    python -m benchmarks.rogue_cost [--repeats 3] [--composed-seconds 4] [--processes-seconds 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ROGUE = """
import sys, time
import rclpy
from piezo_scanner.loop import wire
from piezo_scanner.ros.lifecycle import init_context
from piezo_scanner.ros.qos import SAMPLE_QOS
from piezo_scanner_msgs.msg import DriveCommand

ctx = init_context([])
node = rclpy.create_node("rogue_driver", context=ctx)
pub = node.create_publisher(DriveCommand, sys.argv[2], SAMPLE_QOS)
sender, period, k = wire.new_sender_id(), 1.0 / float(sys.argv[1]), 0
print("ready", flush=True)
t = time.monotonic()
try:
    while True:
        sec, ns = wire.stamp_of(k, 20000.0)
        pub.publish(wire.pack_drive(k, sec, ns, 5.0, 0.0, sender))
        k += 1
        t += period
        time.sleep(max(0.0, t - time.monotonic()))
except KeyboardInterrupt:
    pass
"""


def start_rogue(rate_hz: float, topic: str = "drive") -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", ROGUE, str(rate_hz), topic],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    if p.stdout.readline().strip() != "ready":
        p.kill()
        raise RuntimeError(f"the rogue did not start: {p.stderr.read()[-2000:]}")
    return p


def one_run(processes: bool, seconds: float, rogue_hz: float | None, topic: str = "drive") -> dict:
    rogue = start_rogue(rogue_hz, topic) if rogue_hz else None
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "scan.mcap")
        cmd = [
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "run",
            "--config",
            "config/voltage.yaml",
            "--controller",
            "pvpf",
            "--feedforward",
            "closed-loop",
            "--duration",
            str(seconds),
            "--out",
            out,
            "--json",
            "--quiet",
        ] + (["--processes"] if processes else [])
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        finally:
            if rogue is not None:
                rogue.kill()
                rogue.wait()
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        return {"rtf": float("nan"), "missing": None, "code": r.returncode, "err": r.stderr[-500:]}
    m = json.loads(lines[-1])
    return {
        "rtf": m["real_time_factor"],
        "missing": m.get("recording", {}).get("missing"),
        "code": r.returncode,
        "zero": sum(b - a + 1 for a, b in m.get("zero_driven", [])),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--composed-seconds", type=float, default=4.0)
    ap.add_argument("--processes-seconds", type=float, default=1.0)
    ap.add_argument("--rate-hz", type=float, default=2000.0, help="the rogue's drives a second")
    a = ap.parse_args(argv)
    # "+ its CPU": the same process publishing as often on a topic nobody reads (the share of the
    # cost that is the rogue's own CPU on a machine of few cores, not the graph's work)
    rows = [
        ("composed", False, a.composed_seconds, None, "drive"),
        ("composed + rogue's CPU", False, a.composed_seconds, a.rate_hz, "unread"),
        ("composed + rogue", False, a.composed_seconds, a.rate_hz, "drive"),
        ("processes", True, a.processes_seconds, None, "drive"),
        ("processes + rogue's CPU", True, a.processes_seconds, a.rate_hz, "unread"),
        ("processes + rogue", True, a.processes_seconds, a.rate_hz, "drive"),
    ]
    got = {name: [] for name, *_ in rows}
    for i in range(a.repeats):
        for name, processes, seconds, hz, topic in rows:
            r = one_run(processes, seconds, hz, topic)
            got[name].append(r)
            print(f"round {i + 1} {name}: {r}", file=sys.stderr, flush=True)
    print("| row | RTF, median | of the same without a rogue | missing samples | zero drives |")
    print("|---|---|---|---|---|")
    for name, *_ in rows:
        med = statistics.median(r["rtf"] for r in got[name])
        base = statistics.median(r["rtf"] for r in got[name.split(" + ")[0]])
        missing = sorted({r["missing"] for r in got[name]}, key=str)
        zero = sorted({r.get("zero") for r in got[name]}, key=str)
        print(f"| {name} | {med:.3f} | {100 * med / base:.0f} % | {missing} | {zero} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
