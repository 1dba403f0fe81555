"""The README's node-by-node lines, run as written (each `ros2 run piezo_scanner EXE ARGS` as
`.venv/bin/EXE ARGS`, in the order given, the recorder first, no min_subscribers): every sample is
recorded from sample 0, and all four processes exit 0 by themselves after the scan."""

import os
import re
import shlex
import signal
import subprocess
import time

import numpy as np
from common import Lines

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, ".venv", "bin")
LINE = re.compile(r"`ros2 run piezo_scanner (\w+) (--ros-args[^`]*)`")


def readme_node_lines() -> list[tuple[str, list[str]]]:
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as fh:
        text = fh.read()
    return [(exe, shlex.split(args)) for exe, args in LINE.findall(text)]


def test_the_readme_lines_start_the_recorder_first_and_end_the_scan():
    lines = readme_node_lines()
    names = [exe for exe, _ in lines]
    assert names[:4] == ["recorder", "raster_generator", "pvpf_controller", "plant_emulator"]
    gen = dict(lines)["raster_generator"]
    durations = [a for a in gen if a.startswith("scan.duration_s:=")]
    assert durations and float(durations[0].split(":=")[1]) > 0  # a scan that ends


def test_the_readme_lines_record_every_sample_and_end_by_themselves(tmp_path):
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "run.mcap")
    procs = {}
    errs = {}
    duration_s = 0.2  # the README's scan, shortened
    try:
        for exe, args in readme_node_lines()[:4]:
            args = [
                a.replace("bags/run.mcap", out)
                if a.startswith("output:=")
                else re.sub(r"scan\.duration_s:=.*", f"scan.duration_s:={duration_s}", a)
                for a in args
            ]
            procs[exe] = subprocess.Popen(
                [os.path.join(BIN, exe), *args],
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )
            errs[exe] = Lines(procs[exe].stderr)
            if exe == "recorder":  # started first: it is up before the loop's nodes start
                t0 = time.monotonic()
                while not errs[exe].has("recording") and time.monotonic() - t0 < 30:
                    assert procs[exe].poll() is None, errs[exe].text
                    time.sleep(0.05)
        for exe, p in procs.items():
            try:
                p.wait(timeout=120)
            except subprocess.TimeoutExpired:
                raise AssertionError(
                    f"{exe} still running 120 s after the start:\n{errs[exe].text[-3000:]}"
                ) from None
        for exe, p in procs.items():
            errs[exe].join(10)
            assert p.returncode == 0, f"{exe}: exit {p.returncode}\n{errs[exe].text[-3000:]}"
            assert "Traceback" not in errs[exe].text, errs[exe].text
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    n = int(round(duration_s * 20000))
    rec = load(out)
    assert not rec.recovered
    assert np.array_equal(rec.measurement[:, 0], np.arange(n))
    assert np.array_equal(np.unique(rec.drive[:, 0]), np.arange(n))
    assert errs["recorder"].has("the scan ended at sample")
