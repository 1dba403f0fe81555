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


@pytest.mark.parametrize(
    "config, amplitude",
    [("realistic", 30.0), ("config/voltage.yaml", 45.0)],
    ids=["block", "stepped"],
)
def test_an_mcap_out_is_written_as_the_samples_come_the_file_of_the_whole_arrays(
    tmp_path, monkeypatch, config, amplitude
):
    """`simulate --out FILE.mcap` writes each chunk's samples as they come (chunks of 4096
    samples, so that the blocks of 1000 straddle them): the same file, byte for byte, as the
    whole-array simulate's samples written at once; also when the block path meets the hysteresis
    threshold (45 V) and the run starts again stepped (the file written so far abandoned, then
    written anew)."""
    from piezo_scanner.app.cli import main
    from piezo_scanner.core.lti import BlockSimulator
    from piezo_scanner.loop import chunked
    from piezo_scanner.recordings.write import save_run

    monkeypatch.setattr(BlockSimulator, "Z_ROWS", 64)
    monkeypatch.setattr(BlockSimulator, "CHUNK_BLOCKS", 64)
    monkeypatch.setattr(chunked, "CHUNK", 4096)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    streamed, whole = str(tmp_path / "a" / "s.mcap"), str(tmp_path / "b" / "s.mcap")
    args = ["simulate", "--duration", "0.5123", "--config", config, "--json"]
    assert main([*args, "--amplitude", str(amplitude), "--out", streamed]) == 0
    cfg = InstrumentConfig.load(config)
    res, metrics = simulate(cfg, ScanSpec(duration_s=0.5123, amplitude=amplitude))
    assert res.method == ("block" if amplitude < 37 else "stepped")
    save_run(whole, res, {**res.meta, "metrics": metrics, "params": cfg.params}, rate_hz=20000.0)
    with open(streamed, "rb") as a, open(whole, "rb") as b:
        assert a.read() == b.read()


@pytest.mark.slow
def test_a_long_simulate_out_mcap_runs_in_bounded_memory(tmp_path):
    """60 s simulated with --out FILE.mcap (1.2 M samples, each written as it comes): its peak RSS
    within 40 MB of the same scan's without --out (each a process of its own, on the same
    machine), where keeping the samples for the file took about 110 bytes a sample more (60 s:
    282 against 153 MB); the file holds every sample."""
    from piezo_scanner.recordings.analysis import analyze

    out = str(tmp_path / "long.mcap")
    args = ("simulate", "--duration", "60", "--config", "realistic")
    bare, _ = cli(*args)
    peak, _ = cli(*args, "--out", out)
    print(f"simulate 60 s: peak RSS {bare:.0f} MB; with --out FILE.mcap {peak:.0f} MB")
    assert peak - bare < 40, (bare, peak)
    m = analyze(out)
    assert m["samples"] == 1_200_000 and m["gaps"] == {"drive": [], "measurement": []}
