"""A law of the plug-in interface in the ROS 2 graph: the example law
(examples/velocity_feedback.py) and IRC composed in one process, the example law in a controller
started as `ros2 run piezo_scanner pvpf_controller --ros-args -p law:=...` starts it (the venv's
console script) beside the package's plant and generator, and under `check-controller`: every
sample the offline simulator's, bit for bit; a bad law ends the node in one line."""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from common import wait_for

from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import simulate  # noqa: E402
from piezo_scanner.ros.composed import run_composed  # noqa: E402
from piezo_scanner.scan.spec import ScanSpec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
PARAMS = os.path.join(ROOT, "config", "voltage.yaml")
EXAMPLE = os.path.join(ROOT, "examples", "velocity_feedback.py") + ":VelocityFeedback"

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

SPECS = {
    "example": ScanSpec(
        duration_s=0.05, controller=EXAMPLE, law_params={"gain": 1e-4}, y_amplitude=5.0
    ),
    "irc": ScanSpec(
        duration_s=0.05,
        controller="irc",
        feedforward="closed-loop",
        law_params={"feedthrough_factor": 3.0},
        amplitude=10.0,
    ),
}


@pytest.mark.parametrize("which", list(SPECS))
def test_a_law_composed_gives_the_offline_samples(which):
    spec = SPECS[which]
    run = run_composed(PARAMS, spec, progress=False)
    off, m = simulate(InstrumentConfig.load(PARAMS), spec, "stepped")
    assert run.metrics["samples"] == len(off.t)
    for name in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, name), getattr(off, name)), name
    assert np.array_equal(run.result.desired_dx_m, off.desired_dx_m)


def _console(exe: str, args: list[str]) -> list[str]:
    """A node's command line through the venv's console script, as `ros2 run piezo_scanner EXE`
    starts it (``args``: from ``--ros-args`` on)."""
    return [os.path.join(BIN, exe), *args]


def test_the_example_law_in_its_own_node_gives_the_offline_samples(tmp_path):
    from piezo_scanner.recordings.read import load
    from piezo_scanner.ros.processes import node_command, recorder_command, spawn_node
    from piezo_scanner.ros.run_graph import prepare

    spec = SPECS["example"]
    cfg, n, ov = prepare(PARAMS, spec)
    assert ov["law"] == EXAMPLE and ov["law.gain"] == 1e-4
    ov.update(min_subscribers=2, cpu_wake_latency_us=-1)  # the peer and the recorder
    bag = str(tmp_path / "law.mcap")
    procs = {}
    try:
        procs["recorder"] = spawn_node(recorder_command({"output": bag, "config_file": PARAMS}))
        for name in ("raster_generator", "plant_emulator"):
            procs[name] = spawn_node(node_command(name, PARAMS, ov, pin=False))
        cmd = node_command("pvpf_controller", PARAMS, ov, pin=False)
        args = cmd[cmd.index("--ros-args") :]
        assert f"law:={EXAMPLE}" in args and "law.gain:=0.0001" in args
        ctrl = subprocess.Popen(
            _console("pvpf_controller", args),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        procs["pvpf_controller"] = ctrl
        out, _ = ctrl.communicate(timeout=180)
        assert ctrl.returncode == 0, out
        assert "VelocityFeedback at 20000 Hz, on" in out, out
        wait_for(lambda: procs["plant_emulator"].poll() is not None, 30, "the plant to finish")
        os.killpg(procs["recorder"].pid, signal.SIGINT)
        assert procs["recorder"].wait(timeout=60) == 0
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    smp = load(bag).samples()
    assert smp.n == n and smp.complete
    off, _ = simulate(cfg, spec, "stepped")
    assert np.array_equal(smp.u, off.u)
    assert np.array_equal(smp.m[:, :2], off.V) and np.array_equal(smp.m[:, 2:], off.d)


def test_check_controller_passes_the_example_law_in_its_own_node():
    ctrl = subprocess.Popen(
        _console(
            "pvpf_controller",
            ["--ros-args", "-p", f"law:={EXAMPLE}", "-p", "cpu_wake_latency_us:=-1"],
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "piezo_scanner.app.cli",
                "check-controller",
                "pvpf_controller",
                "--samples",
                "1000",
                "--wait",
                "60",
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
        out, _ = ctrl.communicate(timeout=60)
    finally:
        if ctrl.poll() is None:
            os.killpg(ctrl.pid, signal.SIGKILL)
            ctrl.wait()
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "FAIL" not in r.stdout and r.stdout.count("PASS") >= 7, r.stdout
    assert "VelocityFeedback at 20000 Hz" in out and "scan finished: last drive 999" in out, out


@pytest.mark.parametrize(
    "args, name",
    [
        (["-p", "law:=nopkg.mod:Law"], "'law'"),
        (["-p", "law:=collections:OrderedDict"], "'law'"),
        (["-p", f"law:={EXAMPLE}", "-p", "law.gain:=1.0"], "'law.gain'"),
        (["-p", f"law:={EXAMPLE}", "-p", "law.gian:=1.0e-4"], "'law.gian'"),
        (["-p", "controller.type:=irc", "-p", "law.feedthrough_factor:=0.5"], "'law.feedthrough"),
    ],
)
def test_a_controller_node_refuses_a_bad_law_in_one_line(args, name):
    r = subprocess.run(
        _console("pvpf_controller", ["--ros-args", *args]),
        capture_output=True,
        text=True,
        timeout=60,
    )
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(errors) == 1 and name in errors[0] and "accepted" in errors[0], r.stderr
