"""Faults of the graph with real node processes: a stall (SIGSTOP), a node killed and started again,
the scan's end from the generator alone, rogue publishers, two graphs in one domain. A tester node
in this process counts every message."""

import os
import signal
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
from common import (
    PARAMS,
    RATE_HZ,
    Listener,
    ended_by_themselves,
    favoured,
    stop_all,
    wait_for,  # noqa: E402
)
from rclpy._rclpy_pybind11 import RCLError

from piezo_scanner.loop import wire  # noqa: E402
from piezo_scanner.ros.processes import (
    node_command,
    recorder_command,
    spawn_node,
    start_node_processes,
)
from piezo_scanner.ros.qos import SAMPLE_QOS  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"), pytest.mark.slow]


@pytest.fixture
def node_processes():
    """Start node processes with start(ov); the tester hears everything (min_subscribers 2); all
    torn down."""
    tester = Listener()
    procs = {}

    def start(ov, extra_args=()):
        procs.update(
            start_node_processes(
                PARAMS,
                dict(ov, min_subscribers=ov.get("min_subscribers", 2)),
                pin=False,
                extra_args=extra_args,
            )
        )
        return procs

    start.tester, start.procs = tester, procs
    try:
        yield start
    finally:
        stop_all(procs)
        tester.close()


def test_a_stall_does_not_start_a_retransmission_echo(node_processes):
    """SIGSTOP of the controller for 0.5 s: after it, one drive and one measurement per sample (it
    used to be two of each for the rest of the scan)."""
    n = 40000
    procs = node_processes({"scan.duration_s": n / RATE_HZ})
    t = node_processes.tester
    t.spin_until(lambda: t.newest() >= 4000, 60, "4000 samples", procs)
    os.killpg(procs["pvpf_controller"].pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    t.spin_until(lambda: time.monotonic() - t_stop >= 0.5, 5, "0.5 s")
    stalled_at = t.newest()
    os.killpg(procs["pvpf_controller"].pid, signal.SIGCONT)
    t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
    t.spin_until(lambda: t.drives[n - 1] >= 1, 10, "the last drive")
    after = stalled_at + 5
    # The echo sent every sample twice for the rest of the scan. A loaded machine can still
    # preempt a node for longer than the retransmission interval now and then, and the retransmit
    # of that sample is the protocol working: at most 1 % of the samples after the stall.
    twice = [k for k in range(after, n) if t.drives[k] > 1 or t.meas[k] > 1]
    assert all(t.drives[k] >= 1 and t.meas[k] >= 1 for k in range(after, n))
    assert len(twice) <= 0.01 * (n - after), (
        f"{len(twice)} of {n - after} samples sent twice after the stall (first {twice[:5]})"
    )
    extra = sum(c - 1 for c in t.drives.values() if c > 1) + sum(
        c - 1 for c in t.meas.values() if c > 1
    )
    assert extra <= 0.01 * n, f"{extra} extra copies of drives and measurements in {n} samples"
    assert set(ended_by_themselves(t, procs, 30).values()) == {0}


def test_a_plant_stopped_past_its_lease_resumes_the_offline_loop_or_names_its_zero_drives(
    node_processes,
):
    """SIGSTOP of the plant for 3 s, longer than its timeout (1 s) and its participant's lease
    (2 s): once the plant runs again it waits RESUME_GRACE_S (0.5 s) for the drive that waited for
    it (the peers find each other again first) before its own timer looks, and its timeout counts
    from the resume. No sample is driven zero and the samples are the offline run's bit for bit
    (11 of 11 runs); should finding each other take longer than the timeout, the plant drives the
    samples it has no drive for zero and names them (a fault that ends): then a few, right after
    the stop, and the samples before them are the offline run's."""
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros.run_graph import prepare
    from piezo_scanner.scan.spec import ScanSpec

    spec = ScanSpec(duration_s=1.5, controller="pvpf")
    cfg, n, ov = prepare(PARAMS, spec)
    procs = node_processes(ov)
    t = node_processes.tester
    t.spin_until(lambda: t.newest() >= 4000, 60, "4000 samples", procs)
    os.killpg(procs["plant_emulator"].pid, signal.SIGSTOP)
    t_stop, at_stop = time.monotonic(), t.newest()
    t.spin_until(lambda: time.monotonic() - t_stop >= 3.0, 10, "3 s")
    os.killpg(procs["plant_emulator"].pid, signal.SIGCONT)
    t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
    assert set(ended_by_themselves(t, procs, 30).values()) == {0}
    t.spin_until(
        lambda: "plant_emulator" in t.status and t.status["plant_emulator"].mode == "finished",
        10,
        "the plant's last status",
    )
    status = t.status["plant_emulator"]
    off, _ = simulate(InstrumentConfig.load(PARAMS), spec, "stepped")
    _, u = t.loop_samples("drive", n)
    _, vd = t.loop_samples("measurement", n)
    if status.timeouts:  # named, few, right after the stop; the loop the offline run's until then
        named = [f for f in status.faults if "driving zero: samples" in f]
        assert named and status.timeouts <= 5, list(status.faults)
        first = int(named[0].split("samples ")[1].split("-")[0].split(",")[0])
        assert at_stop - 5 <= first <= at_stop + 50, (at_stop, named)
        assert np.array_equal(u[:first], off.u[:first])
        return
    # the drives are the offline run's bit for bit: the controller computed each from the
    # measurements the loop exchanged, so those were the offline run's too
    assert np.array_equal(u, off.u)
    # this listener's own copy of the measurements may lack the few the plant published as it
    # resumed, before the listener had found it again (its lease had ended): those alone
    held = np.isfinite(vd[:, 2])
    lacks = np.flatnonzero(~held)
    assert lacks.size < 100 and (lacks.size == 0 or at_stop - 5 <= lacks.min()), lacks
    assert np.array_equal(vd[held, 2:], off.d[held])


def test_the_generators_scan_length_alone_ends_every_node(node_processes):
    """Only scan.duration_s (the generator's) sets the length: the plant reads the end from the
    reference's last block; plant, controller and generator each finish, log it, and exit 0."""
    n = 4000
    procs = node_processes({"scan.duration_s": n / RATE_HZ})
    t = node_processes.tester
    codes = ended_by_themselves(t, procs, 60)
    assert set(codes.values()) == {0}, codes
    t.spin_until(
        lambda: (
            t.status.get("plant_emulator") is not None
            and t.status["plant_emulator"].mode == "finished"
        ),
        10,
        "the plant's last status",
    )
    assert t.status["plant_emulator"].sample == n - 1
    assert sorted(t.meas) == list(range(n))


@pytest.mark.parametrize("victim", ["pvpf_controller", "plant_emulator", "raster_generator"])
def test_a_node_killed_and_started_again_rejoins_the_loop(node_processes, victim):
    """kill -9 of one node while the loop runs: the others report the gap as a fault; a new process
    of that node learns where the loop stands and joins there; the scan finishes with the fault
    interval in the status."""
    n = 60000
    ov = {"scan.duration_s": n / RATE_HZ}
    procs = node_processes(ov)
    t = node_processes.tester
    t.spin_until(lambda: t.newest() >= 6000, 60, "6000 samples", procs)
    procs[victim].kill()
    procs[victim].wait()
    watcher, fault = {
        "pvpf_controller": ("plant_emulator", "controller not answering"),
        "plant_emulator": ("pvpf_controller", "plant not answering"),
        "raster_generator": ("pvpf_controller", "no reference"),
    }[victim]
    t.spin_until(
        lambda: (
            watcher in t.status
            and t.status[watcher].mode == "fault"
            and any(f.startswith(fault) for f in t.status[watcher].faults)
        ),
        30,
        f"{watcher}: {fault}",
        procs,
    )
    gap_at = t.newest()
    procs[victim] = spawn_node(node_command(victim, PARAMS, dict(ov, min_subscribers=2), pin=False))
    t.spin_until(lambda: t.newest() >= gap_at + 2000, 60, "the loop moving again", procs)
    t.spin_until(
        lambda: watcher in t.status and t.status[watcher].mode in ("running", "finished"),
        30,
        f"{watcher} healthy again",
        procs,
    )
    codes = ended_by_themselves(t, procs, 120)
    assert set(codes.values()) == {0}, codes
    t.spin_until(lambda: t.status[watcher].mode == "finished", 10, f"{watcher} finished")
    assert any(f.startswith(f"ended: {fault}") for f in t.status[watcher].faults), t.status[
        watcher
    ].faults
    assert t.newest() == n - 1
    # after the join: one drive per sample again
    assert all(t.drives[k] <= 1 for k in range(gap_at + 1000, n))
    # /diagnostics said the same: an error naming the fault while it lasted, then a warning that
    # names it as ended
    ours = [d for d in t.diagnostics if d[0] == f"piezo_scanner: /{watcher}"]
    assert any(lvl == 2 and fault in text for _, lvl, text, _ in ours), ours[-3:]
    t.spin_until(
        lambda: t.last_diagnostics(watcher)[2].startswith("finished"), 10, "final diagnostics"
    )
    name, level, text, values = t.last_diagnostics(watcher)
    assert level == 1 and f"ended: {fault}" in text, (level, text)
    assert values["mode"] == "finished" and int(values["sample"]) == n - 1


def _count_in(lines, what):
    """The count N of a status line 'N <what> ...' (or 'ended: N <what> ...'), summed over its
    senders."""
    import re

    return sum(
        int(m.group(1))
        for f in lines
        for m in [re.match(r"(?:ended: )?(\d+) " + re.escape(what), f)]
        if m
    )


def test_rogue_publishers_are_rejected_and_reported(node_processes, tmp_path):
    """A rogue node answers the loop's drives of every fourth sample with a measurement of the same
    index, and their measurements with the next drive, before the loop's own answer can arrive:
    plausible values (the loop's last ones, altered) under a sender id of its own; and for every
    twentieth sample a copy of 1e30 under the loop's own sender id (spoofed). The loop takes
    neither: its samples are the offline ones bit for bit, it is not slowed into a timeout, the
    rogue's messages are counted in both nodes' status, and bag.load of the recording gives the
    loop's samples, the rogue's copies counted as foreign."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement

    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.read import load
    from piezo_scanner.ros.run_graph import prepare
    from piezo_scanner.scan.spec import ScanSpec

    spec = ScanSpec(duration_s=2.0, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    cfg, n, ov = prepare(PARAMS, spec)
    # The rogue's window: samples 2000 .. n/2. It ends half a scan before the loop does, so that a
    # tester starved of CPU (it publishes a rogue copy per message it takes) has sent its last copy
    # long before the controller and the plant finish and stop counting them.
    ROGUE_END = n // 2
    ANSWER_EVERY = 4  # the samples the rogue answers: every fourth
    bag = str(tmp_path / "rogue.mcap")
    t = node_processes.tester
    # the config: bag.load checks the limits of the run
    rec = spawn_node(recorder_command({"output": bag, "config_file": PARAMS}))
    node_processes.procs["recorder"] = rec
    rogue_m = t.node.create_publisher(Measurement, "measurement", SAMPLE_QOS)
    rogue_d = t.node.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    rogue, last, sent = 0x0BAD0BAD0BAD0BAD, {}, Counter()

    def send(pub, data) -> int:
        """Publish a rogue copy; 0 when its reliable writer refuses it (a history still full of
        copies the loop's readers have not acknowledged: a loaded machine throttles the rogue)."""
        try:
            pub.publish(data)
            return 1
        except RCLError:
            return 0

    def hook(topic, f):
        k, sender = f[0], f[-1]
        if sender == rogue or not (2000 <= k < ROGUE_END) or abs(f[3]) > 1e20:
            return
        if k % ANSWER_EVERY:  # (each answer is a publish to three readers: the tester's CPU)
            return
        last[topic] = f
        # the loop's plant is about to answer drive k
        if topic == "drive" and "measurement" in last:
            m = last["measurement"]
            sent["measurement"] += send(
                rogue_m,
                wire.pack_measurement(
                    k, f[1], f[2], m[3] * 0.97 + 1e-3, m[4], m[5] * 1.03, m[6], rogue
                ),
            )
            if k % 10 == 0:
                send(rogue_m, wire.pack_measurement(k, f[1], f[2], 1e30, 0.0, 0.0, 0.0, m[-1]))
        # the loop's controller is about to send drive k + 1
        elif topic == "measurement" and "drive" in last:
            d = last["drive"]
            sec, ns = wire.stamp_of(k + 1, RATE_HZ)
            sent["drive"] += send(
                rogue_d, wire.pack_drive(k + 1, sec, ns, d[3] * 1.05 - 0.2, d[4], rogue)
            )
            if k % 10 == 0:
                send(rogue_d, wire.pack_drive(k + 1, sec, ns, 1e30, 0.0, d[-1]))

    t.hook = hook
    t0 = time.monotonic()
    # The tester takes every message of the loop and answers most of them: a reliable keep-all
    # reader that the loop's writers wait for once it lags 5,000 samples behind (their publishes
    # refused, then the plant's timeout). On a machine short of CPU it runs before other jobs, so
    # that they slow the loop, not the tester behind it (the nodes, started first, at their own
    # priority).
    procs = node_processes(dict(ov, min_subscribers=3))  # the peer, the tester and the recorder
    loop_nodes = {k: p for k, p in procs.items() if k != "recorder"}
    with favoured():
        # the end of the scan: the tester heard the last sample, or the loop's nodes ended by
        # themselves (a tester starved of CPU, publishing a rogue copy per message, can lag behind
        # their final acknowledgement wait)
        t.spin_until(
            lambda: t.newest() >= n - 1 or all(p.poll() is not None for p in loop_nodes.values()),
            120,
            "the end of the scan",
            procs,
        )
    wall = time.monotonic() - t0
    t.hook = None
    codes = ended_by_themselves(t, loop_nodes, 30)
    assert set(codes.values()) == {0}, codes
    t.spin_until(
        lambda: (
            {"plant_emulator", "pvpf_controller"} <= set(t.status)
            and t.status["pvpf_controller"].mode == "finished"
            and t.status["plant_emulator"].mode == "finished"
        ),
        10,
        "last statuses",
    )
    os.killpg(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=60) == 0
    assert sent["measurement"] > 2000 and sent["drive"] > 2000  # (4,500 each, unless refused)
    # the loop's samples (its senders' first valid copies, as the tester heard them) are the offline
    # ones
    off, _ = simulate(InstrumentConfig.load(PARAMS, perturb=spec.perturb), spec, "stepped")
    # all n, unless the tester lagged (the recording below must hold every sample)
    heard = t.newest() + 1
    ctrl_id, u = t.loop_samples("drive", heard)
    plant_id, vd = t.loop_samples("measurement", heard)
    assert (
        rogue not in (ctrl_id, plant_id) and heard > ROGUE_END
    )  # (the rogue's window ends half a scan before the end)
    assert np.array_equal(u, off.u[:heard]) and np.array_equal(vd[:, :2], off.V[:heard])
    assert np.array_equal(vd[:, 2:], off.d[:heard])
    # one message per sample from the loop (no answer to the rogue), no timeout
    ctrl, plant = t.status["pvpf_controller"], t.status["plant_emulator"]
    assert plant.timeouts == 0 and plant.saturated_samples == 0
    assert ctrl.rejected_duplicate + plant.rejected_duplicate <= 4
    # the rogue counted: its plausible copies by sender, the spoofed 1e30 ones by range
    assert _count_in(ctrl.faults, "messages from another plant") == sent["measurement"]
    assert _count_in(plant.faults, "messages from another controller") == sent["drive"]
    assert ctrl.rejected_nonfinite > 0 and plant.rejected_nonfinite > 0
    assert any(f.startswith("rejected out of range") for f in ctrl.faults)
    logged = [f for s in t.status_log for f in s.faults]
    assert any("publishers on '/measurement'" in f for f in logged)
    assert any("publishers on '/drive'" in f for f in logged)
    # the recording: the loop's samples, the rogue's copies foreign
    got = load(bag)
    smp = got.samples()
    assert smp.n == n and smp.complete
    assert (
        np.array_equal(smp.u, off.u)
        and np.array_equal(smp.m[:, :2], off.V)
        and np.array_equal(smp.m[:, 2:], off.d)
    )
    assert {t: got.senders[t] for t in ("drive", "measurement")} == {
        "drive": ctrl_id,
        "measurement": plant_id,
    }
    assert got.foreign == {
        "drive": sent["drive"],
        "measurement": sent["measurement"],
        "reference": 0,
    }
    print(
        f"rogue: {sent['drive']} drives and {sent['measurement']} measurements; loop of {n} "
        f"samples in {wall:.1f} s with start-up"
    )


def test_two_graphs_in_one_domain_run_side_by_side_in_their_namespaces():
    """Two graphs, each in a namespace of its own (its /clock is <namespace>/clock): both finish, no
    plant sees the other's (they used to deadlock: 41 samples in 300 s)."""
    n = 4000
    procs = {}
    try:
        for ns in ("g1", "g2"):
            got = start_node_processes(
                PARAMS,
                {"scan.duration_s": n / RATE_HZ},
                pin=False,
                extra_args=["-r", f"__ns:=/{ns}"],
            )
            procs.update({f"{ns}/{k}": p for k, p in got.items()})
        wait_for(
            lambda: all(p.poll() is not None for p in procs.values()),
            90,
            "both graphs to finish",
            interval_s=0.05,
            detail=lambda: {k: p.poll() for k, p in procs.items()},
        )
        assert {k: p.returncode for k, p in procs.items()} == {k: 0 for k in procs}
    finally:
        stop_all(procs)


def test_two_runs_in_their_namespaces_at_once_give_the_offline_samples(tmp_path):
    """`run --processes --namespace g1` and `--namespace g2` at once in one domain: both finish with
    the offline simulator's samples, bit for bit."""
    from piezo_scanner.app.cli import build_parser
    from piezo_scanner.app.cli.common import scan_spec
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.write import load_run

    argv = ["run", "--processes", "--duration", "0.2", "--quiet", "--config", PARAMS]
    runs = {
        ns: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "piezo_scanner.app.cli",
                *argv,
                "--namespace",
                ns,
                "--out",
                str(tmp_path / f"{ns}.npz"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for ns in ("g1", "g2")
    }
    out = {ns: p.communicate(timeout=120)[0] for ns, p in runs.items()}
    assert {ns: p.returncode for ns, p in runs.items()} == {"g1": 0, "g2": 0}, out
    spec = scan_spec(build_parser().parse_args(argv))
    off, _ = simulate(InstrumentConfig.load(PARAMS, perturb=spec.perturb), spec, "stepped")
    for ns in runs:
        arrays, _ = load_run(str(tmp_path / f"{ns}.npz"))
        for name in ("u", "V", "d"):
            assert np.array_equal(arrays[name], getattr(off, name)), (ns, name)


def test_two_graphs_in_one_namespace_say_so_within_seconds():
    """A second graph started in the namespace of a running one: within a few seconds a plant and a
    controller report, in their status, the drives of a controller or the measurements of a plant
    they do not follow (by sender) and the second publishers; whatever happens to the loops then is
    a named fault."""
    n = 400000
    tester = Listener(namespace="/g3")
    procs = {}
    try:
        first = start_node_processes(
            PARAMS,
            {"scan.duration_s": n / RATE_HZ, "min_subscribers": 2},
            pin=False,
            extra_args=["-r", "__ns:=/g3"],
        )
        procs.update({f"a/{k}": p for k, p in first.items()})
        tester.spin_until(lambda: tester.newest() >= 2000, 60, "the first graph's loop", procs)
        second = start_node_processes(
            PARAMS, {"scan.duration_s": n / RATE_HZ}, pin=False, extra_args=["-r", "__ns:=/g3"]
        )
        procs.update({f"b/{k}": p for k, p in second.items()})
        t0 = time.monotonic()
        seen = len(tester.status_log)

        def named(role, what):
            return any(
                s.node == role and any(what in f for f in s.faults)
                for s in tester.status_log[seen:]
            )

        tester.spin_until(
            lambda: (
                named("plant_emulator", "messages from another controller")
                and named("pvpf_controller", "messages from another plant")
            ),
            20,
            "both roles to report the other graph's sender",
            procs,
        )
        took = time.monotonic() - t0
        assert named("plant_emulator", "publishers on '/g3/drive'") or named(
            "plant_emulator", "publishers on '/g3/measurement'"
        )
        assert took < 10, took  # (process start-up included: about 2 s)
        # a while later, every loop node that is not finished is in a named fault: the statuses of
        # 2 to 4 s after both roles reported (counted from then, not from the start of the second
        # graph, whose three processes can take 5 s to start on a loaded machine, which left the
        # window empty)
        t_seen = time.monotonic()
        tester.spin_until(lambda: time.monotonic() - t_seen > 2, 10, "2 s")
        later = len(tester.status_log)
        tester.spin_until(lambda: time.monotonic() - t_seen > 4, 10, "4 s")
        recent = [
            s for s in tester.status_log[later:] if s.node in ("plant_emulator", "pvpf_controller")
        ]
        assert recent and all(s.mode in ("fault", "finished", "waiting") for s in recent), [
            (s.node, s.mode, list(s.faults)) for s in recent
        ]
        assert all(s.faults for s in recent if s.mode == "fault")
        print(
            f"second graph reported after {took:.1f} s: "
            + "; ".join(sorted({f for s in recent for f in s.faults if not f.startswith('ended')}))[
                :600
            ]
        )
    finally:
        stop_all(procs)
        tester.close()
