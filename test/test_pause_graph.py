"""Pause, step and resume of the running graph through the plant's services, as a ROS user calls
them (``/plant_emulator/pause``, ``/resume``: std_srvs/Trigger; ``/step``:
piezo_scanner_msgs/StepSimulation): composed (`piezo-scanner run`) and one process per node
(`run --processes`). A pause longer than the timeouts raises no fault, the status of every loop
node says ``paused``, and the samples are the offline simulator's bit for bit."""

import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from common import InProcess, wait_for  # noqa: E402
from piezo_scanner_msgs.msg import ScannerStatus  # noqa: E402
from piezo_scanner_msgs.srv import StepSimulation  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from test_graph import Graph  # noqa: E402

from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import simulate  # noqa: E402
from piezo_scanner.ros.composed import run_composed  # noqa: E402
from piezo_scanner.ros.processes import run_processes
from piezo_scanner.ros.qos import STATUS_QOS  # noqa: E402
from piezo_scanner.scan.spec import ScanSpec  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
LOOP = ("plant_emulator", "pvpf_controller", "raster_generator")


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


class Operator:
    """A ROS user beside the graph, on a context of its own: the plant's services, the nodes'
    newest status, the plant's newest /clock (as a sample index)."""

    def __init__(self, ros, rate_hz: float = 20000.0, namespace: str = ""):
        self.ns = namespace  # the graph's namespace ("" the root one), e.g. "/p1"
        self.node = ros.node("operator", **({"namespace": namespace} if namespace else {}))
        self.ex = ros.executor(self.node)
        self.status: dict[str, ScannerStatus] = {}
        self.clock = -1
        self.node.create_subscription(
            ScannerStatus, "status", lambda m: self.status.__setitem__(m.node, m), STATUS_QOS
        )
        self.node.create_subscription(
            Clock, "clock", lambda c: setattr(self, "clock", self._sample(c, rate_hz)), 10
        )
        self.pause = self.node.create_client(Trigger, f"{namespace}/plant_emulator/pause")
        self.resume = self.node.create_client(Trigger, f"{namespace}/plant_emulator/resume")
        self.step = self.node.create_client(StepSimulation, f"{namespace}/plant_emulator/step")

    @staticmethod
    def _sample(c, rate_hz):
        return int(round((c.clock.sec + c.clock.nanosec * 1e-9) * rate_hz))

    def spin(self):
        self.ex.spin_once(timeout_sec=0.01)

    def wait(self, predicate, what, timeout_s=30.0):
        return wait_for(predicate, timeout_s, what, poll=self.spin)

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=20), client.srv_name
        fut = client.call_async(request)
        self.ex.spin_until_future_complete(fut, timeout_sec=10)
        assert fut.done(), f"no answer from {client.srv_name}"
        return fut.result()

    def modes(self):
        return {k: (self.status[k].mode, list(self.status[k].faults)) for k in self.status}

    def all_paused(self):
        return all(
            k in self.status and self.status[k].mode == "paused" and not self.status[k].faults
            for k in LOOP
        )

    def pause_hold_resume(self, at_sample: int, hold_s: float) -> dict:
        """Pause once the clock passes ``at_sample``, check every loop node says paused without
        a fault, hold ``hold_s``, check again, resume; what it saw. The services are found before
        the loop gets there, so that the call goes out as soon as the clock passes it."""
        for client in (self.pause, self.resume):
            assert client.wait_for_service(timeout_sec=30), client.srv_name
        self.wait(lambda: self.clock >= at_sample, f"/clock at sample {at_sample}")
        got = self.call(self.pause, Trigger.Request())
        assert got.success, got.message
        self.wait(self.all_paused, "every loop node paused", 10)
        clock = self.clock
        t0 = time.monotonic()
        while time.monotonic() - t0 < hold_s:
            self.spin()
        assert self.all_paused(), self.modes()
        assert self.clock == clock  # the simulated time stood still
        back = self.call(self.resume, Trigger.Request())
        assert back.success, back.message
        return {"paused": got.message, "resumed": back.message, "held_s": time.monotonic() - t0}


def operate_in_thread(fn, namespace: str = ""):
    """``fn(operator)`` in a thread with an rclpy context of its own (the run's is in the main
    thread); its result or exception in the returned dict."""
    out = {}

    def body():
        ros = InProcess()
        try:
            out["result"] = fn(Operator(ros, namespace=namespace))
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["error"] = exc
        finally:
            ros.close()

    t = threading.Thread(target=body, daemon=True)
    t.start()
    out["thread"] = t
    return out


def paused_sample(text: str) -> int:
    return int(text.rsplit(" ", 1)[1])


def check_bit_for_bit(run, off):
    assert not run.interrupted and run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name


def test_a_5_s_pause_of_the_composed_run_leaves_its_samples_bit_for_bit(voltage):
    # 2 s simulated: about a second of wall time composed, time enough for the call to arrive
    spec = ScanSpec(duration_s=2.0, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    n = int(spec.duration_s * voltage.rate_hz)
    op = operate_in_thread(lambda o: o.pause_hold_resume(n // 4, 5.0), "/pause_c")
    run = run_composed("config/voltage.yaml", spec, progress=False, namespace="pause_c")
    op["thread"].join(30)
    if "error" in op:
        raise op["error"]
    seen = op["result"]
    k = paused_sample(seen["paused"])
    assert 0 < k < n and seen["resumed"] == f"resumed at sample {k}"
    assert run.wall_s > 5.0 and 5.0 <= run.metrics["paused_s"] < run.wall_s
    # the loop's own real-time factor leaves the pause out
    busy = run.wall_s - run.metrics["paused_s"]
    assert run.metrics["real_time_factor"] > spec.duration_s / busy
    off, _ = simulate(voltage, spec, "stepped")
    check_bit_for_bit(run, off)
    for name in ("plant_emulator", "pvpf_controller"):
        st = run.statuses[name]
        assert st["timeouts"] == 0 and st["rejected_index"] == 0, (name, st)
    assert run.metrics["zero_driven"] == []


@pytest.mark.slow
def test_a_pause_of_run_processes_leaves_its_samples_bit_for_bit(voltage):
    """One process per node: the pause (longer than the 1 s timeouts) goes through DDS to the
    controller's and the generator's processes."""
    spec = ScanSpec(duration_s=0.5, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    n = int(spec.duration_s * voltage.rate_hz)
    op = operate_in_thread(lambda o: o.pause_hold_resume(n // 3, 2.0), "/pause_p")
    run = run_processes(
        "config/voltage.yaml", spec, progress=False, timeout_s=60, namespace="pause_p"
    )
    op["thread"].join(30)
    if "error" in op:
        raise op["error"]
    k = paused_sample(op["result"]["paused"])
    assert 0 < k < n and run.metrics["paused_s"] >= 1.5  # as the plant's status said it
    off, _ = simulate(voltage, spec, "stepped")
    check_bit_for_bit(run, off)
    assert not any(run.statuses["loop_gaps"].values()) and run.metrics["zero_driven"] == []
    assert set(run.statuses["exit_codes"].values()) <= {0}


def test_step_100_gives_exactly_100_new_samples(ros, voltage):
    n = 40000  # 2 s simulated: the loop still plays when the first requests are answered
    g = Graph(ros, n).start()
    op = Operator(ros)
    try:
        op.wait(lambda: len(g.samples) > 1000, "1000 samples")
        # the service refuses a step while the loop plays
        refused = op.call(op.step, StepSimulation.Request(steps=100))
        assert not refused.success and "pause" in refused.status_message
        assert op.call(op.pause, Trigger.Request()).success
        op.wait(op.all_paused, "every loop node paused", 10)
        held = len(g.samples)
        for _ in range(2):
            got = op.call(op.step, StepSimulation.Request(steps=100))
            assert got.success and got.first_sample == held, got.status_message
            op.wait(lambda: len(g.samples) >= held + 100, "100 samples stepped")
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:  # beyond the timeouts: nothing more, no fault
                op.spin()
            assert len(g.samples) == held + 100
            assert [s[0] for s in g.samples[held:]] == list(range(held, held + 100))
            assert op.all_paused(), op.modes()
            held += 100
        assert op.call(op.resume, Trigger.Request()).success
        op.wait(lambda: g.plant.done, "the end of the scan")
    finally:
        g.close()
    assert [s[0] for s in g.samples] == list(range(n))
    spec = ScanSpec(duration_s=n / voltage.rate_hz, controller="pvpf")
    off, _ = simulate(voltage, spec, "stepped")
    got = np.array([s[1:] for s in g.samples])
    assert np.array_equal(got, np.column_stack([off.u, off.V, off.d]))
    assert g.plant.side.counters.timeouts == 0 and g.ctrl.side.counters.timeouts == 0


def test_pause_is_refused_once_the_scan_has_finished(ros):
    g = Graph(ros, 1000, plant_params=[Parameter("status_period_s", value=0.05)])
    op = Operator(ros)
    g.start()
    op.wait(lambda: g.plant.done, "the end of the scan")
    g.thread.join(10)
    # the loop's thread has ended; serve the plant's services from the operator's executor
    op.ex.add_node(g.plant)
    got = op.call(op.pause, Trigger.Request())
    assert not got.success and "finished" in got.message


def test_the_live_view_shows_the_paused_loop(ros):
    pytest.importorskip("foxglove")
    from piezo_scanner.ros.live_view_node import LiveView
    from piezo_scanner.ros.spin import take_all

    live = ros.add(LiveView(context=ros.ctx, parameter_overrides=[Parameter("port", value=0)]))
    g = Graph(ros, 40000).start()
    op = Operator(ros)

    def state(key):
        for sub, handler in live.subs:  # the live view's queue, taken as its own loop would
            take_all(sub, handler)
        return (live.loop_state or {}).get(key)

    try:
        op.wait(lambda: state("mode") == "running", "live: running")
        assert op.call(op.pause, Trigger.Request()).success
        op.wait(lambda: state("paused"), "live: paused", 10)
        assert live.loop_state["mode"] == "paused"
        assert op.call(op.resume, Trigger.Request()).success
        op.wait(lambda: state("paused") is False, "live: playing again", 10)
        op.wait(lambda: g.plant.done, "the end of the scan")
    finally:
        g.close()


def test_reset_starts_the_composed_scan_again_from_rest(ros, voltage):
    """Reset while playing, then while paused (and step): each time the loop starts again at
    sample 0, and the samples from there are a fresh offline run's, bit for bit."""
    n = 40000
    g = Graph(ros, n).start()
    op = Operator(ros)
    reset = op.node.create_client(Trigger, "/plant_emulator/reset")
    seen = []
    op.node.create_subscription(
        ScannerStatus,
        "status",
        lambda m: seen.append(m.mode) if m.node == "plant_emulator" else None,
        STATUS_QOS,
    )
    try:
        op.wait(lambda: len(g.samples) > 3000, "3000 samples")
        got = op.call(reset, Trigger.Request())
        assert got.success and got.message.startswith("reset at sample ")
        op.wait(lambda: "reset" in seen, "the plant's status 'reset'")
        op.wait(lambda: g.ctrl.side.resets == 1 and g.plant.side.next_sample > 2000, "replay")
        assert op.call(op.pause, Trigger.Request()).success
        op.wait(op.all_paused, "every loop node paused", 10)
        got = op.call(reset, Trigger.Request())
        assert got.success and got.message.endswith("(paused)")
        op.wait(lambda: g.ctrl.side.resets == 2, "the controller's second reset")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:  # paused at 0 beyond the timeouts: no sample, no fault
            op.spin()
        assert g.plant.side.next_sample == 0 and op.all_paused(), op.modes()
        step = op.call(op.step, StepSimulation.Request(steps=100))
        assert step.success and step.first_sample == 0, step.status_message
        op.wait(lambda: g.plant.side.next_sample == 100, "100 samples from 0")
        assert op.call(op.resume, Trigger.Request()).success
        op.wait(lambda: g.plant.done, "the end of the scan")
    finally:
        g.close()
    ks = [s[0] for s in g.samples]
    starts = [i for i, k in enumerate(ks) if k == 0]
    assert len(starts) == 3 and ks[starts[1] - 1] > 3000
    spec = ScanSpec(duration_s=n / voltage.rate_hz, controller="pvpf")
    off, _ = simulate(voltage, spec, "stepped")
    want = np.column_stack([off.u, off.V, off.d])
    runs = [g.samples[a:b] for a, b in zip(starts, starts[1:] + [len(ks)])]
    for run in runs[:2]:  # each cut short by the next reset, from rest
        got = np.array([s[1:] for s in run])
        assert [s[0] for s in run] == list(range(len(run)))
        assert np.array_equal(got, want[: len(run)])
    last = np.array([s[1:] for s in runs[2]])
    assert np.array_equal(last, want)
    for side in (g.plant.side, g.ctrl.side):
        assert side.counters.timeouts == 0 and not side.faults


def test_a_recording_with_a_reset_is_refused_by_analyze(tmp_path, voltage):
    from piezo_scanner.core.errors import PiezoScannerError
    from piezo_scanner.recordings.analysis import analyze, analyze_loaded

    spec = ScanSpec(duration_s=6.0, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    n = int(spec.duration_s * voltage.rate_hz)
    out = str(tmp_path / "reset.mcap")

    def reset_once(o):
        client = o.node.create_client(Trigger, f"{o.ns}/plant_emulator/reset")
        assert client.wait_for_service(timeout_sec=30)  # found before the loop gets there
        o.wait(lambda: o.clock >= n // 4, f"/clock at sample {n // 4}")
        return o.call(client, Trigger.Request())

    op = operate_in_thread(reset_once, "/reset_c")
    run = run_composed("config/voltage.yaml", spec, progress=False, record=out, namespace="reset_c")
    op["thread"].join(30)
    if "error" in op:
        raise op["error"]
    assert op["result"].success
    # the run's own figures: the run after the reset, whole, bit for bit
    assert run.statuses["resets"] == 1
    off, _ = simulate(voltage, spec, "stepped")
    check_bit_for_bit(run, off)
    for read in (analyze, analyze_loaded):
        with pytest.raises(PiezoScannerError, match=r"reset 1 time\(s\) while it was recorded"):
            read(out)


def hold_the_reset_status(monkeypatch, drives: int = 20) -> None:
    """The run's collector (run --processes) handles the plant's 'reset' status only after
    ``drives`` more drives: as when that status is taken after the first messages of the scan
    that follows it (another topic, taken in the same turn: seen once in a loaded CI run)."""
    from rclpy.serialization import deserialize_message

    from piezo_scanner.ros import processes

    real = processes.RawLoop

    def loop(ctx, pairs, *a, **kw):
        (dsub, on_drive), (msub, on_meas), (ssub, on_status) = pairs[:3]
        held, since = [], [0]

        def status(b):
            if deserialize_message(b, ScannerStatus).mode == "reset":
                held.append(b)
                since[0] = 0
            else:
                on_status(b)

        def drive(b):
            on_drive(b)
            if held:
                since[0] += 1
                if since[0] >= drives:
                    on_status(held.pop(0))

        return real(ctx, [(dsub, drive), (msub, on_meas), (ssub, status), *pairs[3:]], *a, **kw)

    monkeypatch.setattr(processes, "RawLoop", loop)


@pytest.mark.slow
@pytest.mark.parametrize("status_late", [False, True], ids=["as_it_comes", "status_taken_late"])
def test_a_reset_of_run_processes_gives_the_scan_again_from_rest(voltage, monkeypatch, status_late):
    """One process per node: the plant's status 'reset' reaches the controller's and the
    generator's processes and the run's collector; the run's samples are those of the scan after
    the reset, whole, bit for bit; also when the collector takes that status only after 20 drives
    of the new scan (they are the new scan's record, not the old one's)."""
    if status_late:
        hold_the_reset_status(monkeypatch)
    spec = ScanSpec(duration_s=0.5, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    n = int(spec.duration_s * voltage.rate_hz)

    def reset_once(o):
        o.wait(lambda: o.clock >= n // 3, f"/clock at sample {n // 3}")
        return o.call(
            o.node.create_client(Trigger, f"{o.ns}/plant_emulator/reset"), Trigger.Request()
        )

    op = operate_in_thread(reset_once, "/reset_p")
    run = run_processes(
        "config/voltage.yaml", spec, progress=False, timeout_s=60, namespace="reset_p"
    )
    op["thread"].join(30)
    if "error" in op:
        raise op["error"]
    assert op["result"].success and run.statuses["resets"] == 1
    off, _ = simulate(voltage, spec, "stepped")
    check_bit_for_bit(run, off)
    assert not any(run.statuses["loop_gaps"].values()) and run.metrics["zero_driven"] == []
    assert set(run.statuses["exit_codes"].values()) <= {0}


def test_the_restart_of_a_reset_scan_is_found_among_the_latest_messages():
    """restart_index: the messages of the scan after a reset, among a topic's latest ones as they
    came, begin at the last sample 0 that follows a higher index; a copy sent again stays with
    its scan; with no message of the new scan yet (the first scan's own start among them, or
    not), nothing is the new scan's."""
    from piezo_scanner.loop.run_record import restart_index

    old = list(range(3400, 3471))
    assert restart_index(old + [0, 1, 2, 3, 4]) == len(old)  # the new scan's 0..4
    assert restart_index(old + [3470, 0, 0, 1]) == len(old) + 1  # a copy of 3470, then of 0
    assert restart_index(old) == len(old)  # the status came first: nothing to move
    assert restart_index(list(range(0, 120))) == 120  # a short first scan from its own 0
    assert restart_index(list(range(0, 120)) + [0, 1]) == 120
    assert restart_index([]) == 0 and restart_index([0]) == 1
