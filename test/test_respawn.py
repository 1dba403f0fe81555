"""A loop node of `run --processes` killed with SIGKILL mid-scan, with real processes: without
--respawn `run` names the node and the signal and exits 4; with --respawn the node is started
again, the loop resumes, the scan completes (exit 0), the recording holds every sample the loop
sent and the samples it ran without a message are named. No process of the graph outlives `run`.
"""

import json
import os
import signal
import subprocess
import sys

import pytest
from common import Lines, alive, children_of, cmdline, wait_for

from piezo_scanner.ros.processes import NODE_MODULES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DURATION_S = 0.75  # 15,000 samples
KILL_AT = 2500  # samples collected before the kill
MODULES = NODE_MODULES  # the loop nodes' modules, as run --processes starts them


def _left_in(directory) -> list[int]:
    """The processes working in ``directory``: a node process of the run started there (first or
    restarted: each inherits the run's working directory)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if os.readlink(f"/proc/{d}/cwd") == str(directory):
                    out.append(int(d))
            except OSError:
                continue
    return out


def _samples(line: str) -> int:
    if "[run] t_sim" not in line:
        return -1
    return int(line.split("samples")[1].split("/")[0])


def _run_and_kill(tmp_path, node: str, *extra):
    """`run --processes --out` with ``extra`` options; SIGKILL of ``node`` once KILL_AT samples are
    in. (the process, its stdout, its stderr Lines, the pids of the graph seen before the kill)"""
    out = tmp_path / "scan.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--processes", "--out", str(out)]
        + ["--duration", str(DURATION_S), "--json", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(tmp_path),
        start_new_session=True,
    )
    err = Lines(p.stderr)
    stdout = Lines(p.stdout)
    try:
        wait_for(
            lambda: any(_samples(ln) >= KILL_AT for ln in err.lines) or p.poll() is not None,
            240,
            f"{KILL_AT} samples",
            detail=lambda: err.text[-2000:],
        )
        assert p.poll() is None, err.text
        graph = children_of(p.pid)
        (victim,) = [pid for pid in graph if MODULES[node] in cmdline(pid)]
        os.kill(victim, signal.SIGKILL)
        p.wait(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    err.join()
    stdout.join()
    return p, stdout.text, err.text, graph, out


def test_a_killed_node_without_respawn_is_named_with_its_signal_and_exit_4(tmp_path):
    p, _, err, graph, _ = _run_and_kill(tmp_path, "plant_emulator")
    last = [ln for ln in err.splitlines() if ln.startswith("piezo-scanner run")]
    assert p.returncode == 4, err[-3000:]
    assert (
        len(last) == 1
        and "error: node plant_emulator ended by signal SIGKILL at sample" in (last[0])
    ), err[-3000:]
    assert "Traceback" not in err
    # no process of the graph outlives run
    assert not any(alive(pid) for pid in graph) and _left_in(tmp_path) == []


@pytest.mark.parametrize("node", list(MODULES))
def test_respawn_restarts_a_killed_loop_node_and_the_scan_completes(tmp_path, node):
    from piezo_scanner.recordings.read import load

    p, stdout, err, graph, out = _run_and_kill(tmp_path, node, "--respawn")
    assert p.returncode == 0, err[-4000:]
    assert "Traceback" not in err
    assert f"node {node} ended by signal SIGKILL at sample" in stdout, stdout
    m = json.loads(stdout.strip().splitlines()[-1])
    n = int(round(DURATION_S * 20000))
    assert m["samples"] == n and m["recording"]["missing"] == 0, m.get("recording")
    assert [r["node"] for r in m["restarts"]] == [node]
    assert m["restarts"][0]["ended_by"] == "signal SIGKILL"
    # the recording holds every sample the loop sent; what it ran without a message is named
    smp = load(str(out)).samples()
    assert smp.n == n and smp.gaps["measurement"] == []
    loop_gaps = m.get("loop_gaps", {"drive": [], "measurement": []})
    assert [list(g) for g in smp.gaps["drive"]] == loop_gaps["drive"]
    if loop_gaps["drive"]:
        a, b = loop_gaps["drive"][0]
        named = f"drive {a}" if a == b else f"drive {a}-{b}"
        assert "samples the loop ran without a message" in stdout and named in stdout, stdout
    assert node == "pvpf_controller" or not loop_gaps["drive"]
    # no process of the graph outlives run, the restarted one included
    assert not any(alive(pid) for pid in graph) and _left_in(tmp_path) == []
