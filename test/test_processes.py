"""The node processes of `run --processes` end with it, and the recording is
finished.

Real processes: `piezo-scanner run --processes --out X.mcap` is killed mid-run (SIGKILL, SIGHUP);
within a few seconds no node process it started is left, and the MCAP has its summary (bag.load
reads it without ``recovered``).
"""

import signal

import pytest
from common import Run, alive, children_of, wait_for


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP])
def test_the_nodes_end_with_run_processes_and_the_recording_is_finished(tmp_path, sig):
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "scan.mcap")
    run = Run(out)
    kids = []
    try:
        wait_for(lambda: run.samples >= 2000 or run.p.poll() is not None, 120, "the loop to run")
        assert run.p.poll() is None, "".join(run.err)
        kids = children_of(run.p.pid)
        assert len(kids) == 4, kids  # recorder, generator, controller, plant
        run.p.send_signal(sig)
        wait_for(
            lambda: not any(alive(k) for k in kids),
            15,
            f"the node processes to end after {sig.name}",
        )
        run.p.wait(timeout=30)
        rec = load(out)
        assert not rec.recovered
        assert rec.counts.get("/measurement", 0) >= 1000
        assert "piezo_scanner.recording" in rec.metadata
    finally:
        run.kill(kids)
