"""Faults of the graph with real node processes: a stall (SIGSTOP), a node killed and started again, the scan's
end from the generator alone, rogue publishers. A tester node in this process counts every message."""
import os
import signal
import subprocess
import time
from collections import Counter

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.serialization import deserialize_message  # noqa: E402

from piezo_scanner import wire  # noqa: E402
from piezo_scanner.ros_io import LEAN_SUB, SAMPLE_QOS, STATUS_QOS, RawLoop, init_context  # noqa: E402
from piezo_scanner.run_graph import node_command, spawn_node, start_node_processes  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"), pytest.mark.slow]

PARAMS = os.path.abspath("config/voltage.yaml") if os.path.exists("config/voltage.yaml") else os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "config", "voltage.yaml")
RATE_HZ = 20000.0


class Listener:
    """Counts drives and measurements by sample and keeps every node's newest status."""

    def __init__(self):
        from piezo_scanner_msgs.msg import DriveCommand, Measurement, ScannerStatus

        self.ctx = init_context([])
        self.node = rclpy.create_node("fault_tester", context=self.ctx)
        self.drives, self.meas = Counter(), Counter()
        self.status = {}
        self.status_log = []
        self.msgs = (DriveCommand, Measurement, ScannerStatus)
        subs = [self.node.create_subscription(DriveCommand, "drive", lambda b: None, SAMPLE_QOS, raw=True, **LEAN_SUB),
                self.node.create_subscription(Measurement, "measurement", lambda b: None, SAMPLE_QOS, raw=True,
                                              **LEAN_SUB),
                self.node.create_subscription(ScannerStatus, "status", lambda b: None, STATUS_QOS, raw=True)]
        self.loop = RawLoop(self.ctx, [(subs[0], self.on_drive), (subs[1], self.on_meas), (subs[2], self.on_status)])

    def on_drive(self, b):
        self.drives[wire.unpack_drive(b)[0]] += 1

    def on_meas(self, b):
        self.meas[wire.unpack_measurement(b)[0]] += 1

    def on_status(self, b):
        msg = deserialize_message(b, self.msgs[2])
        self.status[msg.node] = msg
        self.status_log.append(msg)

    def spin_until(self, pred, timeout, what, procs=None):
        t0 = time.monotonic()
        while not pred():
            self.loop.spin_once(0.01)
            if time.monotonic() - t0 > timeout:
                states = {k: p.poll() for k, p in (procs or {}).items()}
                raise AssertionError(f"timed out after {timeout} s waiting for {what}; newest sample "
                                     f"{max(self.meas, default=-1)}; processes {states}; status "
                                     f"{ {k: (s.mode, list(s.faults)) for k, s in self.status.items()} }")

    def newest(self):
        return max(self.meas, default=-1)

    def close(self):
        self.node.destroy_node()
        self.ctx.try_shutdown()


def stop_all(procs):
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture
def graph():
    """Start node processes with start(ov); the tester hears everything (min_subscribers 2); all torn down."""
    tester = Listener()
    procs = {}

    def start(ov):
        procs.update(start_node_processes(PARAMS, dict(ov, min_subscribers=2), pin=False))
        return procs

    start.tester, start.procs = tester, procs
    try:
        yield start
    finally:
        stop_all(procs)
        tester.close()


def ended_by_themselves(tester, procs, timeout):
    """Wait for every node process to exit by itself (the listener goes on taking: a reader that does not
    take its messages slows the loop's reliable writers); their exit codes."""
    tester.spin_until(lambda: all(p.poll() is not None for p in procs.values()), timeout,
                      "every node to exit by itself", procs)
    return {k: p.returncode for k, p in procs.items()}


def test_a_stall_does_not_start_a_retransmission_echo(graph):
    """SIGSTOP of the controller for 0.5 s: after it, one drive and one measurement per sample (it used to be
    two of each for the rest of the scan)."""
    n = 40000
    procs = graph({"scan.duration_s": n / RATE_HZ})
    t = graph.tester
    t.spin_until(lambda: t.newest() >= 4000, 60, "4000 samples", procs)
    os.killpg(procs["pvpf_controller"].pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    t.spin_until(lambda: time.monotonic() - t_stop >= 0.5, 5, "0.5 s")
    stalled_at = t.newest()
    os.killpg(procs["pvpf_controller"].pid, signal.SIGCONT)
    t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
    t.spin_until(lambda: t.drives[n - 1] >= 1, 10, "the last drive")
    copies = {k: c for k, c in t.drives.items() if c > 1}
    copies_m = {k: c for k, c in t.meas.items() if c > 1}
    after = stalled_at + 5
    assert all(t.drives[k] == 1 and t.meas[k] == 1 for k in range(after, n)), (
        f"{sum(1 for k in range(after, n) if t.drives[k] > 1)} samples sent twice after the stall")
    assert sum(copies.values()) - len(copies) <= 4 and sum(copies_m.values()) - len(copies_m) <= 4
    assert set(ended_by_themselves(t, procs, 30).values()) == {0}


def test_the_generators_scan_length_alone_ends_every_node(graph):
    """Only scan.duration_s (the generator's) sets the length: the plant reads the end from the reference's last
    block; plant, controller and generator each finish, log it, and exit 0."""
    n = 4000
    procs = graph({"scan.duration_s": n / RATE_HZ})
    t = graph.tester
    codes = ended_by_themselves(t, procs, 60)
    assert set(codes.values()) == {0}, codes
    t.spin_until(lambda: t.status.get("plant_emulator") is not None and t.status["plant_emulator"].mode == "finished",
                 10, "the plant's last status")
    assert t.status["plant_emulator"].sample == n - 1
    assert sorted(t.meas) == list(range(n))


@pytest.mark.parametrize("victim", ["pvpf_controller", "plant_emulator", "raster_generator"])
def test_a_node_killed_and_started_again_rejoins_the_loop(graph, victim):
    """kill -9 of one node while the loop runs: the others report the gap as a fault; a new process of that node
    learns where the loop stands and joins there; the scan finishes with the fault interval in the status."""
    n = 60000
    ov = {"scan.duration_s": n / RATE_HZ}
    procs = graph(ov)
    t = graph.tester
    t.spin_until(lambda: t.newest() >= 6000, 60, "6000 samples", procs)
    procs[victim].kill()
    procs[victim].wait()
    watcher, fault = {"pvpf_controller": ("plant_emulator", "controller not answering"),
                      "plant_emulator": ("pvpf_controller", "plant not answering"),
                      "raster_generator": ("pvpf_controller", "no reference")}[victim]
    t.spin_until(lambda: watcher in t.status and t.status[watcher].mode == "fault"
                 and any(f.startswith(fault) for f in t.status[watcher].faults), 30, f"{watcher}: {fault}", procs)
    gap_at = t.newest()
    procs[victim] = spawn_node(node_command(victim, PARAMS, dict(ov, min_subscribers=2), pin=False))
    t.spin_until(lambda: t.newest() >= gap_at + 2000, 60, "the loop moving again", procs)
    t.spin_until(lambda: watcher in t.status and t.status[watcher].mode in ("running", "finished"), 30,
                 f"{watcher} healthy again", procs)
    codes = ended_by_themselves(t, procs, 120)
    assert set(codes.values()) == {0}, codes
    t.spin_until(lambda: t.status[watcher].mode == "finished", 10, f"{watcher} finished")
    assert any(f.startswith(f"ended: {fault}") for f in t.status[watcher].faults), t.status[watcher].faults
    assert t.newest() == n - 1
    # after the join: one drive per sample again
    assert all(t.drives[k] <= 1 for k in range(gap_at + 1000, n))


def test_rogue_publishers_are_rejected_and_reported(graph):
    """A second node publishes measurements of 1e30 at the index the controller expects, and out-of-range
    drives: they are rejected and counted, the loop is not slowed into a fault, and both loop nodes report
    the second publisher."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement

    n = 40000
    procs = graph({"scan.duration_s": n / RATE_HZ})
    t = graph.tester
    rogue_m = t.node.create_publisher(Measurement, "measurement", SAMPLE_QOS)
    rogue_d = t.node.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    t.spin_until(lambda: t.newest() >= 2000, 60, "2000 samples", procs)
    sent = 0
    while t.newest() < n - 4000 and sent < 3000:
        k = t.newest() + 1
        rogue_m.publish(Measurement(sample=k, v_x_minus=1e30, v_y_minus=0.0))
        rogue_d.publish(DriveCommand(sample=k + 1, x_plus=1e30, y_plus=0.0))
        sent += 1
        t.loop.spin_once(0.0005)
    t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
    codes = ended_by_themselves(t, procs, 30)
    assert set(codes.values()) == {0}, codes
    t.spin_until(lambda: {"plant_emulator", "pvpf_controller"} <= set(t.status)
                 and t.status["pvpf_controller"].mode == "finished" and t.status["plant_emulator"].mode == "finished",
                 10, "last statuses")
    ctrl, plant = t.status["pvpf_controller"], t.status["plant_emulator"]
    assert ctrl.rejected_nonfinite > 0 and plant.rejected_nonfinite > 0
    assert any(f.startswith("rejected out of range") for f in ctrl.faults)
    logged = [f for s in t.status_log for f in s.faults]
    assert any("publishers on '/measurement'" in f for f in logged)
    assert any("publishers on '/drive'" in f for f in logged)
    assert plant.timeouts == 0 and plant.saturated_samples == 0


def test_two_graphs_in_one_domain_run_side_by_side_in_their_namespaces():
    """Two graphs, each in a namespace of its own (its /clock is <namespace>/clock): both finish, no plant
    sees the other's (they used to deadlock: 41 samples in 300 s)."""
    n = 4000
    procs = {}
    try:
        for ns in ("g1", "g2"):
            got = start_node_processes(PARAMS, {"scan.duration_s": n / RATE_HZ}, pin=False,
                                       extra_args=["-r", f"__ns:=/{ns}"])
            procs.update({f"{ns}/{k}": p for k, p in got.items()})
        t0 = time.monotonic()
        while any(p.poll() is None for p in procs.values()):
            assert time.monotonic() - t0 < 90, {k: p.poll() for k, p in procs.items()}
            time.sleep(0.05)
        assert {k: p.returncode for k, p in procs.items()} == {k: 0 for k in procs}
    finally:
        stop_all(procs)
