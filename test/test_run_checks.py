"""`run` checks its recording against the loop: a recorder that ends early (SIGTERM: a complete file
with part of the scan; SIGKILL: an unfinished one) makes `run` say how much is missing and exit 3,
while the loop itself goes on to the end of the scan."""

import os
import re
import signal

import pytest
from common import Run, children_of, cmdline, wait_for


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_run_reports_a_recorder_that_ended_early(tmp_path, sig):
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "scan.mcap")
    run = Run(out, duration_s=3.0)
    kids = []
    try:
        wait_for(lambda: run.samples >= 4000 or run.p.poll() is not None, 120, "the loop to run")
        assert run.p.poll() is None, "".join(run.err)
        kids = children_of(run.p.pid)
        rec = [k for k in kids if "recorder_node" in cmdline(k)]
        assert len(rec) == 1, [cmdline(k) for k in kids]
        os.kill(rec[0], sig)
        assert run.p.wait(timeout=180) == 3, "".join(run.err[-5:])
        text = "".join(run.err)
        assert "the recorder exited" in text and "the loop goes on" in text
        m = re.search(r"holds (\d+) of the (\d+) samples the loop ran \((\d+) missing", text)
        assert m, text[-2000:]
        held, ran, missing = map(int, m.groups())
        assert ran == 60000 and 0 <= held < ran and missing == ran - held
        if sig == signal.SIGTERM:  # a finished file with part of the scan
            assert not load(out).recovered and held >= 1000
    finally:
        run.kill(kids)


def test_run_processes_reports_the_plants_saturated_samples():
    """The plant's own count comes through its status, as in the composed run: the same as
    offline, not 0."""
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.ros.processes import run_processes
    from piezo_scanner.scan.spec import ScanSpec

    spec = dict(amplitude=250.0, controller="off", duration_s=0.05)
    _, off = simulate(InstrumentConfig.load("voltage"), ScanSpec(**spec))
    run = run_processes("config/voltage.yaml", ScanSpec(**spec), progress=False, timeout_s=120)
    assert off["saturated_samples"] > 100
    assert run.metrics["saturated_samples"] == off["saturated_samples"]
