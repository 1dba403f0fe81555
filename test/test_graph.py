"""The ROS 2 graph, launch-free: the tests start the nodes themselves, each with its own rclpy Context."""
import os
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from piezo_scanner.ros.spin import spin_nodes  # noqa: E402
from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.ros.plant_emulator_node import PlantEmulator  # noqa: E402
from piezo_scanner.ros.pvpf_controller_node import PVPFController  # noqa: E402
from piezo_scanner.ros.raster_generator_node import RasterGenerator  # noqa: E402
from piezo_scanner.ros.ros_io import init_context  # noqa: E402
from piezo_scanner.ros.run_graph import run_composed, run_processes  # noqa: E402
from piezo_scanner.instrument.simulator import ClosedLoop, ScanSpec, make_references, simulate  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def wait_for(pred, timeout=20.0, what="condition"):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


def test_composed_graph_gives_the_offline_samples(voltage):
    spec = ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    run = run_composed("config/voltage.yaml", spec, progress=False)
    off, _ = simulate(voltage, spec, "stepped")
    assert run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name
    # and the block-LTI offline run to round-off
    blk, m = simulate(replace(voltage, hysteresis=None), spec, "block")
    assert np.max(np.abs(run.result.d - blk.d)) < 1e-9 * np.max(np.abs(blk.d))


def test_pvpf_in_the_graph_cuts_the_corrugations(voltage):
    """The open loop decays with a 33 ms time constant: its run is long enough (0.25 s) for the metrics to be
    taken in periodic steady state (after 166 ms); the closed loop settles in a few ms."""
    ol = run_composed("config/voltage.yaml", ScanSpec(duration_s=0.25, controller="off", y_amplitude=0.0),
                      progress=False).metrics
    cl = run_composed("config/voltage.yaml", ScanSpec(duration_s=0.1, controller="pvpf", y_amplitude=0.0),
                      progress=False).metrics
    assert ol["window"]["steady_state"] and cl["window"]["steady_state"]
    assert ol["harmonics_db"]["h21"] - cl["harmonics_db"]["h21"] >= 15.0
    assert cl["harmonics_db"]["h21"] < 10.0 and cl["harmonics_db"]["h23"] < 10.0


def test_graph_closed_loop_feedforward_tracks_within_0_1_pct():
    m = run_composed("config/voltage.yaml", ScanSpec(duration_s=0.1, controller="pvpf", feedforward="closed-loop",
                                                     y_amplitude=0.0), progress=False).metrics
    assert m["tracking"]["rms_central80_pct"] < 0.1
    assert m["real_time_factor"] > 0


class Graph:
    """The three nodes composed in one thread, with a context of its own; a tester node beside them."""

    def __init__(self, n, plant_params=(), ctrl_params=(), gen_params=(), with_controller=True, plant_args=None):
        self.ctx = init_context([])
        self.plant = PlantEmulator(context=self.ctx, parameter_overrides=[Parameter("max_samples", value=n),
                                                                          *plant_params], cli_args=plant_args)
        self.nodes = [self.plant]
        if with_controller:
            self.ctrl = PVPFController(context=self.ctx, parameter_overrides=list(ctrl_params))
            self.gen = RasterGenerator(context=self.ctx, parameter_overrides=[
                Parameter("scan.duration_s", value=n / 20000.0), *gen_params])
            self.nodes += [self.ctrl, self.gen]
        self.samples = []
        self.plant.on_sample = lambda *a: self.samples.append(a)
        self.stop = False
        self.thread = threading.Thread(target=spin_nodes, args=(self.nodes, self.ctx),
                                       kwargs=dict(should_stop=lambda: self.stop or self.plant.done), daemon=True)
        self.tester = rclpy.create_node("tester", context=self.ctx)
        self.ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.tester)

    def start(self):
        self.thread.start()
        return self

    def call(self, future, timeout=10.0):
        self.ex.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), "no answer from the parameter service"
        return future.result()

    def close(self):
        self.stop = True
        self.thread.join(10)
        for n in self.nodes + [self.tester]:
            n.destroy_node()
        self.ex.shutdown()
        self.ctx.try_shutdown()


def test_switching_the_controller_at_run_time_takes_effect_at_a_sample_boundary(voltage):
    n = 6000
    g = Graph(n, ctrl_params=[Parameter("controller.enabled", value=False),
                              Parameter("retransmit_s", value=5.0)],
              plant_params=[Parameter("timeout_s", value=30.0), Parameter("retransmit_s", value=5.0)]).start()
    try:
        wait_for(lambda: len(g.samples) > 1000, what="1000 samples")
        cli = AsyncParameterClient(g.tester, "pvpf_controller")
        assert cli.wait_for_services(timeout_sec=10)
        res = g.call(cli.set_parameters([Parameter("controller.enabled", value=True)]))
        assert res.results[0].successful
        # out of range and read-only requests are refused, with a reason
        bad = g.call(cli.set_parameters([Parameter("status_period_s", value=-1.0)])).results[0]
        assert not bad.successful and bad.reason
        ro = g.call(cli.set_parameters([Parameter("loop_rate_hz", value=10000.0)])).results[0]
        assert not ro.successful and "loop_rate_hz" in ro.reason
        wait_for(lambda: g.plant.done, what="the end of the scan")
        switch = g.ctrl.side.switch_sample
    finally:
        g.close()
    assert 1000 < switch < n
    # offline: the same loop, off until the switch sample and on from there
    spec = ScanSpec(duration_s=n / 20000.0, controller="pvpf")
    refs = make_references(voltage, spec)
    loop = ClosedLoop(voltage, "pvpf")
    loop.controller.set_enabled(False)
    want = []
    for k, (rx, ry) in enumerate(refs.r.tolist()):
        if k == switch:
            loop.controller.set_enabled(True)
        want.append(loop.step(rx, ry))
    got = np.array([s[1:] for s in g.samples])
    assert np.array_equal(got, np.array(want))


@pytest.mark.skipif(not os.access("/dev/cpu_dma_latency", os.W_OK), reason="/dev/cpu_dma_latency not writable")
def test_loop_nodes_hold_the_cpu_latency_request_only_while_the_loop_runs():
    from piezo_scanner.ros.cpu import in_force

    before = in_force()
    n = 40000
    g = Graph(n)
    assert not g.plant.cpu_latency.active and not g.ctrl.cpu_latency.active  # not before the loop starts
    g.start()
    try:
        wait_for(lambda: len(g.samples) > 2000, what="2000 samples")
        wait_for(lambda: g.plant.cpu_latency.active and g.ctrl.cpu_latency.active, what="the request held")
        assert in_force() == 0
        assert g.plant.cpu_latency.latency_us == 0  # the default
    finally:
        g.close()
    assert not g.plant.cpu_latency.active and not g.ctrl.cpu_latency.active
    assert in_force() == before


@pytest.mark.skipif(not os.access("/dev/cpu_dma_latency", os.W_OK), reason="/dev/cpu_dma_latency not writable")
def test_a_controller_whose_plant_went_away_gives_the_request_up():
    from piezo_scanner.ros.cpu import IDLE_RELEASE_S

    g = Graph(40000, plant_params=[Parameter("timeout_s", value=30.0)])
    g.start()
    try:
        wait_for(lambda: g.ctrl.cpu_latency.active, what="the controller's request held")
        g.stop = True  # the plant (and the whole composed loop) stops answering
        g.thread.join(10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < IDLE_RELEASE_S + 0.5:
            g.ctrl.poll(time.monotonic())
            time.sleep(0.05)
        assert not g.ctrl.cpu_latency.active
    finally:
        g.close()


def test_a_bad_cpu_latency_is_refused_by_name():
    from piezo_scanner.core.errors import ConfigError

    ctx = init_context([])
    try:
        with pytest.raises(ConfigError) as e:
            PlantEmulator(context=ctx, parameter_overrides=[Parameter("cpu_wake_latency_us", value=-5)])
        assert "cpu_wake_latency_us" in str(e.value) and "[-1, 1000000]" in str(e.value)
    finally:
        ctx.try_shutdown()


def test_plant_times_out_drives_zero_and_resumes():
    """The controller stops answering: the plant waits timeout_s, drives zero, flags a fault; it resumes."""
    g = Graph(0, plant_params=[Parameter("timeout_s", value=0.05), Parameter("retransmit_s", value=10.0),
                               Parameter("min_clock_subscribers", value=0)], with_controller=False)
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ScannerStatus
    from piezo_scanner.ros.ros_io import SAMPLE_QOS, STATUS_QOS

    pub = g.tester.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    got, status = [], []
    g.tester.create_subscription(Measurement, "measurement", lambda m: got.append(m), SAMPLE_QOS)
    g.tester.create_subscription(ScannerStatus, "status", lambda m: status.append(m), STATUS_QOS)
    g.start()
    try:
        def spin_until(pred, what):
            t0 = time.monotonic()
            while not pred():
                g.ex.spin_once(timeout_sec=0.01)
                assert time.monotonic() - t0 < 20, what

        spin_until(lambda: pub.get_subscription_count() > 0, "plant discovery")
        for k in range(3):
            pub.publish(DriveCommand(sample=k, x_plus=1.0, y_plus=0.0))
            spin_until(lambda: len(got) > k, f"measurement {k}")
        spin_until(lambda: len(got) >= 6, "zero-drive samples after the timeout")
        assert g.plant.side.counters.timeouts >= 3
        spin_until(lambda: any(s.mode == "fault" and s.faults for s in status), "a fault status")
        # a plant in fault gives its CPU wake-up latency request up (idle cores would spin for nothing)
        spin_until(lambda: not g.plant.cpu_latency.active, "the request given up in the fault")
        # NaN and out-of-order drives are rejected and counted, never stepped
        before = g.plant.side.next_sample
        pub.publish(DriveCommand(sample=before, x_plus=float("nan"), y_plus=0.0))
        pub.publish(DriveCommand(sample=before + 7, x_plus=0.0, y_plus=0.0))
        spin_until(lambda: g.plant.side.counters.rejected_nonfinite == 1 and g.plant.side.counters.rejected_index == 1,
                   "rejections")
        # the controller answers again: the loop resumes and the fault clears
        g.plant.timeout_s = 5.0
        time.sleep(0.1)
        k = g.plant.side.next_sample
        pub.publish(DriveCommand(sample=k, x_plus=2.0, y_plus=0.0))
        spin_until(lambda: any(m.sample == k for m in got) and not g.plant.side.faults, "resume")
        if os.access("/dev/cpu_dma_latency", os.W_OK):
            spin_until(lambda: g.plant.cpu_latency.active, "the request held again once the loop moves")
    finally:
        g.close()
    samples = [m.sample for m in got]
    assert samples == sorted(set(samples))  # every sample once, in order


def test_plant_starts_only_once_the_generator_can_hear_clock():
    """The generator paces its reference blocks by /clock: a loop started before it hears /clock would stall
    four blocks in (the plant would then time out and drive zero). The plant waits for a /clock subscriber."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rosgraph_msgs.msg import Clock
    from piezo_scanner.ros.ros_io import CLOCK_QOS, SAMPLE_QOS

    # a /clock of its own: no reader left over from another test in this domain can start the loop
    clock = "/clock_wait_test"
    g = Graph(0, with_controller=False, plant_args=["--ros-args", "-r", f"/clock:={clock}"])
    pub = g.tester.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    got = []
    g.tester.create_subscription(Measurement, "measurement", lambda m: got.append(m.sample), SAMPLE_QOS)
    g.start()
    try:
        def spin_for(seconds, pred=lambda: False):
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds and not pred():
                pub.publish(DriveCommand(sample=0, x_plus=1.0, y_plus=0.0))  # as the controller retransmits
                g.ex.spin_once(timeout_sec=0.05)

        wait_for(lambda: pub.get_subscription_count() > 0, what="plant discovery")
        spin_for(1.0)
        assert got == [] and not g.plant.side.started
        g.tester.create_subscription(Clock, clock, lambda m: None, CLOCK_QOS)
        spin_for(20.0, lambda: bool(got))
        assert got and got[0] == 0
    finally:
        g.close()


@pytest.mark.slow
def test_one_process_per_node_gives_the_offline_samples(voltage):
    spec = ScanSpec(duration_s=0.05, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    run = run_processes("config/voltage.yaml", spec, progress=False, timeout_s=30)
    off, _ = simulate(voltage, spec, "stepped")
    assert not run.interrupted and run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name
    assert set(run.statuses["exit_codes"].values()) <= {0}


def test_ctrl_c_on_run_stops_cleanly_and_keeps_the_samples(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from piezo_scanner.recordings.write import load_run

    out = tmp_path / "partial.npz"
    p = subprocess.Popen([sys.executable, "-m", "piezo_scanner.app.cli", "run", "--duration", "60", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                         start_new_session=True)
    try:
        t0 = time.monotonic()
        buf = ""
        while "samples" not in buf or "t_sim   0.000" in buf.splitlines()[-1]:
            buf += p.stderr.readline()
            assert time.monotonic() - t0 < 60 and p.poll() is None, buf
        time.sleep(0.5)
        os.killpg(p.pid, signal.SIGINT)
        stdout, stderr = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stdout + stderr
    assert "INTERRUPTED" in stdout
    arrays, meta = load_run(str(out))
    n = meta["metrics"]["samples"]
    assert 0 < n < 60 * 20000 and arrays["d"].shape == (n, 2) and not np.isnan(arrays["d"]).any()
