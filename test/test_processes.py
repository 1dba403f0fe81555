"""Issue 11, item 9: the node processes of `run --processes` end with it, and the recording is
finished.

Real processes: `piezo-scanner run --processes --out X.mcap` is killed mid-run (SIGKILL, SIGHUP);
within a few seconds no node process it started is left, and the MCAP has its summary (bag.load
reads it without ``recovered``).
"""

import os
import re
import signal
import subprocess
import sys

import pytest

from common import Lines, alive, children_of, wait_for

pytest.importorskip("rclpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Run:
    """`run --processes --out` in a process of its own; its progress lines read by a thread."""

    def __init__(self, out: str, duration_s: float = 30.0):
        self.p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "piezo_scanner.app.cli",
                "run",
                "--processes",
                "--duration",
                str(duration_s),
                "--out",
                out,
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.samples = 0
        self.err = Lines(self.p.stderr, on_line=self._progress).lines

    def kill(self, kids) -> None:
        """Teardown: the node processes ``kids`` and the run itself, killed if still alive, and
        reaped."""
        for k in kids:
            if alive(k):
                os.kill(k, signal.SIGKILL)
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()

    def _progress(self, line):
        m = re.search(r"samples (\d+)/", line)
        if m:
            self.samples = int(m.group(1))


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
