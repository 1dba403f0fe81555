"""The ROS 2 graph, launch-free: the tests start the nodes themselves, each with its own rclpy
Context."""

import os
import time
from dataclasses import replace

import numpy as np
import pytest
from common import Lines, wait_for  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import ClosedLoop, simulate  # noqa: E402
from piezo_scanner.ros.composed import run_composed  # noqa: E402
from piezo_scanner.ros.plant_emulator_node import PlantEmulator  # noqa: E402
from piezo_scanner.ros.processes import run_processes
from piezo_scanner.ros.pvpf_controller_node import PVPFController  # noqa: E402
from piezo_scanner.ros.raster_generator_node import RasterGenerator  # noqa: E402
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


@pytest.mark.parametrize("intra_process", [True, False])
def test_composed_graph_gives_the_offline_samples(voltage, intra_process):
    spec = ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    run = run_composed("config/voltage.yaml", spec, progress=False, intra_process=intra_process)
    plant = run.statuses["plant_emulator"]
    if intra_process:  # every message went one way: intra-process (nobody outside listened)
        sent = len(run.result.t) + plant["retransmissions"]
        assert (plant["intra_process"], plant["through_dds"]) == (sent, 0)
    else:
        assert "intra_process" not in plant
    off, _ = simulate(voltage, spec, "stepped")
    assert run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name
    # and the block-LTI offline run to round-off
    blk, m = simulate(replace(voltage, hysteresis=None), spec, "block")
    assert np.max(np.abs(run.result.d - blk.d)) < 1e-9 * np.max(np.abs(blk.d))


def test_pvpf_in_the_graph_cuts_the_corrugations(voltage):
    """The open loop decays with a 33 ms time constant: its run is long enough (0.25 s) for the
    metrics to be taken in periodic steady state (after 166 ms); the closed loop settles in a few
    ms."""
    ol = run_composed(
        "config/voltage.yaml",
        ScanSpec(duration_s=0.25, controller="off", y_amplitude=0.0),
        progress=False,
    ).metrics
    cl = run_composed(
        "config/voltage.yaml",
        ScanSpec(duration_s=0.1, controller="pvpf", y_amplitude=0.0),
        progress=False,
    ).metrics
    assert ol["window"]["steady_state"] and cl["window"]["steady_state"]
    assert ol["harmonics_db"]["h21"] - cl["harmonics_db"]["h21"] >= 15.0
    assert cl["harmonics_db"]["h21"] < 10.0 and cl["harmonics_db"]["h23"] < 10.0


def test_graph_closed_loop_feedforward_tracks_within_0_1_pct():
    m = run_composed(
        "config/voltage.yaml",
        ScanSpec(duration_s=0.1, controller="pvpf", feedforward="closed-loop", y_amplitude=0.0),
        progress=False,
    ).metrics
    assert m["tracking"]["rms_central80_pct"] < 0.1
    assert m["real_time_factor"] > 0


class Graph:
    """The three nodes composed in one thread, on the context of the ``ros`` fixture
    (common.InProcess, torn down after the test whatever it did); a tester node beside them.
    ``ticks``: the loop's turns that polled the nodes (its timers)."""

    def __init__(
        self,
        ros,
        n,
        plant_params=(),
        ctrl_params=(),
        gen_params=(),
        with_controller=True,
        plant_args=None,
    ):
        self.ros, self.ctx = ros, ros.ctx
        self.plant = ros.add(
            PlantEmulator(
                context=self.ctx,
                parameter_overrides=[Parameter("max_samples", value=n), *plant_params],
                cli_args=plant_args,
            )
        )
        self.nodes = [self.plant]
        if with_controller:
            self.ctrl = ros.add(
                PVPFController(context=self.ctx, parameter_overrides=list(ctrl_params))
            )
            self.gen = ros.add(
                RasterGenerator(
                    context=self.ctx,
                    parameter_overrides=[
                        Parameter("scan.duration_s", value=n / 20000.0),
                        *gen_params,
                    ],
                )
            )
            self.nodes += [self.ctrl, self.gen]
        self.samples = []
        self.plant.on_sample = lambda *a: self.samples.append(a)
        self.ticks = 0
        self.thread = ros.spin_in_thread(
            self.nodes, should_stop=lambda: self.plant.done, on_tick=self._tick
        )
        self.tester = ros.node("tester")
        self.ex = ros.executor(self.tester)

    def _tick(self, now):
        self.ticks += 1

    @property
    def stop(self):
        return self.ros.stop

    @stop.setter
    def stop(self, value):
        self.ros.stop = value

    def start(self):
        self.thread.start()
        return self

    def call(self, future, timeout=10.0):
        self.ex.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), "no answer from the parameter service"
        return future.result()

    def polled_twice(self, what):
        """Until the loop has polled its nodes twice more: a turn that began before a change is
        over."""
        t = self.ticks
        wait_for(lambda: self.ticks >= t + 2, 10, what)

    def close(self):
        self.ros.close()


@pytest.fixture
def graph(ros):
    """``graph(n, ...)``: a Graph on the test's own context (see Graph), closed after the test."""
    return lambda *args, **kwargs: Graph(ros, *args, **kwargs)


def test_switching_the_controller_at_run_time_takes_effect_at_a_sample_boundary(graph, voltage):
    n = 100000  # 5 s simulated: long enough for three requests to be answered while the loop runs
    g = graph(
        n,
        ctrl_params=[
            Parameter("controller.enabled", value=False),
            Parameter("retransmit_s", value=5.0),
        ],
        plant_params=[Parameter("timeout_s", value=30.0), Parameter("retransmit_s", value=5.0)],
    ).start()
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


@pytest.mark.skipif(
    not os.access("/dev/cpu_dma_latency", os.W_OK), reason="/dev/cpu_dma_latency not writable"
)
def test_loop_nodes_hold_the_cpu_latency_request_only_while_the_loop_runs(graph):
    from piezo_scanner.ros.cpu import in_force

    def held_here() -> bool:
        """This process has /dev/cpu_dma_latency open (the request lasts while the file is open;
        the value in force is the machine's, which another process may hold too)."""
        fds = f"/proc/{os.getpid()}/fd"
        return any(
            os.path.realpath(os.path.join(fds, fd)) == "/dev/cpu_dma_latency"
            for fd in os.listdir(fds)
        )

    n = 400000  # 20 s simulated: the loop still runs when the request is looked at (close ends it)
    g = graph(n)
    # not before the loop starts
    assert not g.plant.cpu_latency.active and not g.ctrl.cpu_latency.active
    g.start()
    try:
        wait_for(lambda: len(g.samples) > 2000, what="2000 samples")
        wait_for(
            lambda: g.plant.cpu_latency.active and g.ctrl.cpu_latency.active and held_here(),
            what="the request held",
        )
        assert in_force() == 0 and len(g.samples) < n
        assert g.plant.cpu_latency.latency_us == 0  # the default
    finally:
        g.close()
    assert not g.plant.cpu_latency.active and not g.ctrl.cpu_latency.active
    assert not held_here()


@pytest.mark.skipif(
    not os.access("/dev/cpu_dma_latency", os.W_OK), reason="/dev/cpu_dma_latency not writable"
)
def test_a_controller_whose_plant_went_away_gives_the_request_up(graph):
    from piezo_scanner.ros.cpu import IDLE_RELEASE_S

    g = graph(40000, plant_params=[Parameter("timeout_s", value=30.0)])
    g.start()
    try:
        wait_for(lambda: g.ctrl.cpu_latency.active, what="the controller's request held")
        g.stop = True  # the plant (and the whole composed loop) stops answering
        g.thread.join(10)

        def poll():
            g.ctrl.poll(time.monotonic())
            time.sleep(0.05)

        wait_for(
            lambda: not g.ctrl.cpu_latency.active,
            IDLE_RELEASE_S + 0.5,
            "the request given up",
            poll=poll,
        )
        assert not g.ctrl.cpu_latency.active
    finally:
        g.close()


def test_a_bad_cpu_latency_is_refused_by_name(ros):
    from piezo_scanner.core.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        PlantEmulator(
            context=ros.ctx, parameter_overrides=[Parameter("cpu_wake_latency_us", value=-5)]
        )
    assert "cpu_wake_latency_us" in str(e.value) and "[-1, 1000000]" in str(e.value)


def test_plant_times_out_drives_zero_and_resumes(graph):
    """The controller stops answering: the plant waits timeout_s, drives zero, flags a fault; it
    resumes."""
    g = graph(
        0,
        plant_params=[
            Parameter("timeout_s", value=0.05),
            Parameter("retransmit_s", value=10.0),
            Parameter("min_clock_subscribers", value=0),
        ],
        with_controller=False,
    )
    from piezo_scanner_msgs.msg import DriveCommand, Measurement, ScannerStatus

    from piezo_scanner.ros.qos import SAMPLE_QOS, STATUS_QOS

    pub = g.tester.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    got, status = [], []
    g.tester.create_subscription(Measurement, "measurement", lambda m: got.append(m), SAMPLE_QOS)
    g.tester.create_subscription(ScannerStatus, "status", lambda m: status.append(m), STATUS_QOS)
    g.start()
    try:

        def spin_until(pred, what):
            wait_for(pred, 20, what, poll=lambda: g.ex.spin_once(timeout_sec=0.01))

        spin_until(lambda: pub.get_subscription_count() > 0, "plant discovery")
        for k in range(3):
            pub.publish(DriveCommand(sample=k, x_plus=1.0, y_plus=0.0))
            spin_until(lambda: len(got) > k, f"measurement {k}")
        spin_until(lambda: len(got) >= 6, "zero-drive samples after the timeout")
        assert g.plant.side.counters.timeouts >= 3
        spin_until(lambda: any(s.mode == "fault" and s.faults for s in status), "a fault status")
        # a plant in fault gives its CPU wake-up latency request up (idle cores would spin for
        # nothing)
        spin_until(lambda: not g.plant.cpu_latency.active, "the request given up in the fault")
        # NaN and out-of-order drives are rejected and counted, never stepped
        before = g.plant.side.next_sample
        pub.publish(DriveCommand(sample=before, x_plus=float("nan"), y_plus=0.0))
        pub.publish(DriveCommand(sample=before + 7, x_plus=0.0, y_plus=0.0))
        spin_until(
            lambda: (
                g.plant.side.counters.rejected_nonfinite == 1
                and g.plant.side.counters.rejected_index == 1
            ),
            "rejections",
        )
        # the controller answers again: the loop resumes and the fault clears
        g.plant.timeout_s = 5.0
        # (no zero drive of the old one in flight)
        g.polled_twice("the plant to poll with the new timeout")
        k = g.plant.side.next_sample
        pub.publish(DriveCommand(sample=k, x_plus=2.0, y_plus=0.0))
        spin_until(lambda: any(m.sample == k for m in got) and not g.plant.side.faults, "resume")
        if os.access("/dev/cpu_dma_latency", os.W_OK):
            spin_until(
                lambda: g.plant.cpu_latency.active, "the request held again once the loop moves"
            )
    finally:
        g.close()
    samples = [m.sample for m in got]
    assert samples == sorted(set(samples))  # every sample once, in order


def test_plant_starts_only_once_the_generator_can_hear_clock(graph):
    """The generator paces its reference blocks by /clock: a loop started before it hears /clock
    would stall four blocks in (the plant would then time out and drive zero). The plant waits for a
    /clock subscriber."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rosgraph_msgs.msg import Clock

    from piezo_scanner.ros.qos import CLOCK_QOS, SAMPLE_QOS

    # a /clock of its own: no reader left over from another test in this domain can start the loop
    clock = "/clock_wait_test"
    g = graph(0, with_controller=False, plant_args=["--ros-args", "-r", f"/clock:={clock}"])
    pub = g.tester.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
    got = []
    g.tester.create_subscription(
        Measurement, "measurement", lambda m: got.append(m.sample), SAMPLE_QOS
    )
    g.start()
    try:

        def retransmit():
            pub.publish(
                DriveCommand(sample=0, x_plus=1.0, y_plus=0.0)
            )  # as the controller retransmits
            g.ex.spin_once(timeout_sec=0.05)

        wait_for(lambda: pub.get_subscription_count() > 0, what="plant discovery")
        t0 = time.monotonic()
        while (
            time.monotonic() - t0 < 1.0
        ):  # the thing under test: 1 s of drives, no start without a /clock reader
            retransmit()
        assert got == [] and not g.plant.side.started
        g.tester.create_subscription(Clock, clock, lambda m: None, CLOCK_QOS)
        wait_for(
            lambda: bool(got),
            20.0,
            "the first measurement once /clock has a reader",
            poll=retransmit,
        )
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
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "run",
            "--duration",
            "60",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    out_lines, err_lines = Lines(p.stdout), Lines(p.stderr)
    try:

        def moving(count):
            """``count`` progress lines past t_sim 0 (the loop runs; one more: it has run on for
            a while)."""
            assert p.poll() is None, err_lines.text
            return (
                sum("samples" in ln and "t_sim   0.000" not in ln for ln in err_lines.lines)
                >= count
            )

        wait_for(lambda: moving(1), 60, "the loop's progress")
        wait_for(lambda: moving(2), 60, "the next progress line")
        os.killpg(p.pid, signal.SIGINT)
        p.wait(timeout=30)
        out_lines.join(30)
        err_lines.join(30)
        stdout, stderr = out_lines.text, err_lines.text
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stdout + stderr
    assert "INTERRUPTED" in stdout
    arrays, meta = load_run(str(out))
    n = meta["metrics"]["samples"]
    assert 0 < n < 60 * 20000 and arrays["d"].shape == (n, 2) and not np.isnan(arrays["d"]).any()
