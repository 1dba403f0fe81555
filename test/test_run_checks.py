"""`run` checks its recording against the loop: a recorder that ends early (SIGTERM: a complete file
with part of the scan; SIGKILL: an unfinished one) makes `run` say how much is missing and exit 3,
while the loop itself goes on to the end of the scan."""

import os
import re
import signal
import time

import pytest
from common import Run, children_of, cmdline, wait_for


def _running_with_its_recorder(run: "Run") -> tuple[list, int]:
    """Once `run`'s loop has 4,000 samples: its node processes, and its recorder's pid."""
    wait_for(lambda: run.samples >= 4000 or run.p.poll() is not None, 120, "the loop to run")
    assert run.p.poll() is None, "".join(run.err)
    kids = children_of(run.p.pid)
    rec = [k for k in kids if "recorder_node" in cmdline(k)]
    assert len(rec) == 1, [cmdline(k) for k in kids]
    return kids, rec[0]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_run_reports_a_recorder_that_ended_early(tmp_path, sig):
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "scan.mcap")
    run = Run(out, duration_s=3.0)
    kids = []
    try:
        kids, rec = _running_with_its_recorder(run)
        os.kill(rec, sig)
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


@pytest.mark.slow
def test_a_recorder_stopped_past_its_lease_warns_of_its_gap_and_run_names_it(tmp_path):
    """The recorder of `run --processes --out` stopped (SIGSTOP, a Ctrl-Z) for 4 s, twice its
    participant's lease: the loop waits for it, then goes on without it, and runs every sample.
    The recorder warns of the samples missing as soon as it runs again, the file names them as
    its gaps, and `run` counts each sample missing once (exit 3)."""
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "scan.mcap")
    run = Run(out, duration_s=3.0)
    kids = []
    try:
        kids, rec = _running_with_its_recorder(run)
        os.kill(rec, signal.SIGSTOP)
        time.sleep(4.0)
        os.kill(rec, signal.SIGCONT)
        assert run.p.wait(timeout=180) == 3, "".join(run.err[-5:])
        text = "".join(run.err)
        warned = [
            (t, int(a), int(b))
            for t, a, b in re.findall(r"\]: (\w+): samples (\d+)-(\d+) missing so far", text)
        ]
        got = load(out)
        gaps = {
            (t.rsplit("/", 1)[-1], a, b)
            for t, runs in got.metadata["piezo_scanner.recording"]["gaps"].items()
            for a, b in runs
        }
        # each gap of the file was warned of as it opened (a backlog that came late may have
        # filled part of a warned run)
        assert gaps and all(
            any(t == wt and wa <= a and b <= wb for wt, wa, wb in warned) for t, a, b in gaps
        ), (warned, gaps)
        m = re.search(r"holds (\d+) of the (\d+) samples the loop ran \((\d+) missing", text)
        assert m, text[-2000:]
        held, ran, missing = map(int, m.groups())
        lost = max(b - a + 1 for _, a, b in gaps)
        assert ran == 60000 and missing == ran - held and missing >= lost > 0
    finally:
        run.kill(kids)


@pytest.mark.slow
def test_run_processes_ends_a_loop_that_stalls_for_longer_than_its_timeout_alone():
    """``timeout_s`` bounds the wall time without progress, not the run: with a bound of 8 s, the
    plant and the controller stopped together (SIGSTOP) for 6 s, once the loop runs, leave a run
    that still completes, although it takes longer than 8 s in all (the stop, the start-up, the
    loop's own 40,000 samples); stopped for 20 s, the run ends with one line that says the loop
    made no progress and what never came."""
    import threading

    from piezo_scanner.core.errors import PiezoScannerError
    from piezo_scanner.ros.processes import run_processes
    from piezo_scanner.scan.spec import ScanSpec

    def switches(pid: int) -> int:
        """The voluntary context switches of a process's main thread: a few while it starts and
        waits, about one a message once the loop runs."""
        with open(f"/proc/{pid}/status") as fh:
            return next(int(ln.split()[1]) for ln in fh if ln.startswith("voluntary_ctxt"))

    def stop_loop_nodes(for_s: float) -> None:
        t0 = time.monotonic()
        loop = []
        while time.monotonic() - t0 < 120:  # the loop runs: each node has taken ~5,000 messages
            loop = [
                k
                for k in children_of(os.getpid())
                if "plant_emulator_node" in cmdline(k) or "pvpf_controller_node" in cmdline(k)
            ]
            try:
                if len(loop) == 2 and min(switches(k) for k in loop) > 5000:
                    break
            except OSError:
                pass
            time.sleep(0.2)
        for sig in (signal.SIGSTOP, signal.SIGCONT):
            for k in loop:
                try:
                    os.kill(k, sig)
                except ProcessLookupError:  # (a node the run already ended)
                    pass
            if sig == signal.SIGSTOP:
                time.sleep(for_s)

    spec = ScanSpec(duration_s=2.0, controller="pvpf")
    t = threading.Thread(target=stop_loop_nodes, args=(6.0,), daemon=True)
    t.start()
    run = run_processes("config/voltage.yaml", spec, progress=False, timeout_s=8.0)
    t.join()
    assert run.metrics["samples"] == 40000 and run.wall_s > 8.0
    t = threading.Thread(target=stop_loop_nodes, args=(20.0,), daemon=True)
    t.start()
    with pytest.raises(PiezoScannerError) as err:
        run_processes("config/voltage.yaml", spec, progress=False, timeout_s=8.0)
    t.join()
    assert "the loop made no progress for 8 s of wall time" in str(err.value)
    assert "measurements came" in str(err.value)
