"""The soak benchmark runs, stops by itself and prints its table: a tiny scan with one event (the
benchmark's figures come from `python -m benchmarks.bench soak`, not from this test)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_soak_runs_one_event_and_prints_its_table():
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.bench",
            "soak",
            "--seconds",
            "2",
            "--events",
            "stop:pvpf_controller",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "traffic after each event" in out
    assert "event" in out and "back to 1.00 after" in out
    assert "stop:pvpf_controller" in out.splitlines()[-1]
    assert "40,000 samples" in out
