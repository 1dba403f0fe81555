"""examples/plain_rclpy_controller.py, a controller that uses nothing of the package but the
message types, against the package's plant and generator (node processes) with the recorder: the
scan completes, the recording is complete, its samples are the offline simulator's with the same
PVPF bit for bit; and check-controller passes it."""

import ast
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from common import wait_for

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "examples", "plain_rclpy_controller.py")
FAST = os.path.join(ROOT, "examples", "fast_controller.py")
PARAMS = os.path.join(ROOT, "config", "voltage.yaml")


def test_the_example_imports_nothing_of_the_package_but_the_messages():
    tree = ast.parse(open(EXAMPLE, encoding="utf-8").read())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any(m.split(".")[0] == "piezo_scanner" for m in mods), mods
    assert "piezo_scanner_msgs.msg" in mods


def _design(tmp_path) -> str:
    path = tmp_path / "pvpf.json"
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "design", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    path.write_text(r.stdout)
    return str(path)


@pytest.mark.parametrize("example", [EXAMPLE, FAST], ids=["plain", "fast"])
def test_the_example_controller_runs_a_scan_with_the_offline_samples(tmp_path, example):
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.read import load
    from piezo_scanner.ros.processes import node_command, recorder_command, spawn_node
    from piezo_scanner.ros.run_graph import prepare
    from piezo_scanner.scan.spec import ScanSpec

    spec = ScanSpec(duration_s=0.1, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
    cfg, n, ov = prepare(PARAMS, spec)
    ov.update(min_subscribers=2, cpu_wake_latency_us=-1)  # the controller and the recorder
    bag = str(tmp_path / "plain.mcap")
    design = _design(tmp_path)
    procs = {}
    try:
        procs["recorder"] = spawn_node(recorder_command({"output": bag, "config_file": PARAMS}))
        for name in ("raster_generator", "plant_emulator"):
            procs[name] = spawn_node(node_command(name, PARAMS, ov, pin=False))
        ctrl = subprocess.Popen(
            [sys.executable, example, design, "--min-subscribers", "2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        procs["plain_controller"] = ctrl
        out, _ = ctrl.communicate(timeout=180)
        assert ctrl.returncode == 0, out
        assert f"scan finished: {n} samples" in out, out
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
    off, _ = simulate(InstrumentConfig.load(PARAMS), spec, "stepped")
    assert np.array_equal(smp.u, off.u)
    assert np.array_equal(smp.m[:, :2], off.V) and np.array_equal(smp.m[:, 2:], off.d)
    assert json.loads(open(design).read())["discrete"]["method"] == "zoh"


def test_check_controller_passes_the_plain_controller(tmp_path):
    from piezo_scanner.ros.check_controller import check_controller

    ctrl = subprocess.Popen(
        [sys.executable, EXAMPLE, _design(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        check = check_controller("plain_controller", PARAMS, samples=1000, wait_s=60)
        out, _ = ctrl.communicate(timeout=60)
    finally:
        if ctrl.poll() is None:
            os.killpg(ctrl.pid, signal.SIGKILL)
            ctrl.wait()
    verdicts = {rule: (ok, detail) for rule, ok, detail in check.verdicts()}
    assert all(ok for ok, _ in verdicts.values()), verdicts
    assert "scan finished: 1000 samples" in out, out
