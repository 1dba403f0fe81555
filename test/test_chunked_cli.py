"""`piezo-scanner simulate` by chunks: a long scan's peak RSS (a process of its own) with the
envelope plot, and the samples of --out those of the whole-array simulate."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.recordings.write import load_run
from piezo_scanner.scan.spec import ScanSpec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PEAK = """
import resource, sys
from piezo_scanner.app.cli import main
rc = main()
print("PEAK_RSS_MB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, file=sys.stderr)
sys.exit(rc)
"""


def cli(*args) -> tuple[float, str]:
    """(peak RSS in MB, stdout) of `piezo-scanner ARGS` in a process of its own."""
    p = subprocess.run(
        [sys.executable, "-c", PEAK, *args], capture_output=True, text=True, cwd=ROOT, timeout=900
    )
    assert p.returncode == 0, p.stderr[-2000:]
    line = [x for x in p.stderr.splitlines() if x.startswith("PEAK_RSS_MB")][-1]
    return float(line.split()[1]), p.stdout


@pytest.mark.slow
def test_a_long_simulate_runs_in_bounded_memory(tmp_path):
    """150 s simulated (3 million samples; the whole-array path held about 700 MB for them), its
    plot the envelope: under 300 MB."""
    png = str(tmp_path / "long.png")
    peak, out = cli(
        "simulate", "--duration", "150", "--config", "realistic", "--json", "--plot", png
    )
    print(f"simulate 150 s (block path): peak RSS {peak:.0f} MB")
    m = json.loads(out)
    assert m["samples"] == 3_000_000 and m["method"] == "block"
    assert m["tracking"]["lines"] > 11_000
    assert peak < 300, peak
    assert os.path.getsize(png) > 0


def test_the_samples_of_out_are_the_whole_array_ones(tmp_path):
    """--out keeps every sample: those of the whole-array simulate, and its figures."""
    out = str(tmp_path / "s.npz")
    _, text = cli("simulate", "--duration", "0.5", "--config", "realistic", "--json", "--out", out)
    res, want = simulate(InstrumentConfig.load("realistic"), ScanSpec(duration_s=0.5))
    assert json.loads(text) == json.loads(json.dumps(want))
    arrays, meta = load_run(out)
    for name in ("t", "r", "u", "V", "d", "desired_dx_m"):
        assert np.array_equal(arrays[name], getattr(res, name)), name
    assert meta["metrics"] == json.loads(text)
