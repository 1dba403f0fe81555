"""Faults of the command line that end in one line and a documented exit code, never a traceback,
a NaN in JSON or a wrong name: bad frequencies, a zero amplitude, a directory as input, unknown
config keys, a full disk under `run --out`, a node that died, Ctrl-C of the plain example."""

import errno
import json
import os
import signal
import subprocess
import sys

import pytest
from common import Lines, wait_for

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PVPF_BAG = os.path.join(ROOT, "bags", "pvpf.mcap")
EXAMPLE = os.path.join(ROOT, "examples", "plain_rclpy_controller.py")


def cli(capsys, *argv) -> tuple[int, str, str]:
    from piezo_scanner.app.cli import main

    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str, command: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert lines and lines[-1].startswith(f"piezo-scanner {command}: error: "), err
    return lines[-1]


def strict_json(text: str):
    """The JSON of ``text``, refusing NaN and infinities (which are not JSON)."""

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize(
    "option, value, accepted",
    [
        ("--frequency", "0", "(0, 5000] Hz"),
        ("--frequency", "nan", "(0, 5000] Hz"),
        ("--low-frequency", "0", "Hz, dividing the loop rate 20000 Hz"),
        ("--amplitude", "0", "(0, 2000] V"),
    ],
)
def test_plot_hysteresis_refuses_a_frequency_or_amplitude_no_run_can_take(
    capsys, tmp_path, option, value, accepted
):
    code, _, err = cli(capsys, "plot-hysteresis", option, value, "--out", str(tmp_path))
    line = one_error_line(err, "plot-hysteresis")
    assert code == 2
    assert f"parameter '{option}'" in line and accepted in line, line
    assert not os.listdir(tmp_path)  # refused before any run


def test_simulate_json_of_a_zero_amplitude_is_json_with_null_and_the_reason(capsys):
    code, out, _ = cli(capsys, "simulate", "--amplitude", "0", "--duration", "0.05", "--json")
    assert code == 0
    m = strict_json(out)
    assert m["tracking"]["rms_central80_pct"] is None and m["tracking"]["peak_pct"] is None
    assert "amplitude of 0" in m["tracking"]["reason"]
    assert m["harmonics_db"]["h21"] is None and "x amplitude 0" in m["harmonics_db"]["reason"]
    # and the text says n/a, not nan
    code, out, _ = cli(capsys, "simulate", "--amplitude", "0", "--duration", "0.05")
    assert code == 0 and "nan" not in out.lower() and "tracking: n/a (" in out, out


def test_every_json_line_is_strict_json_and_names_what_was_not_finite():
    import numpy as np

    from piezo_scanner.app.cli.common import finite_json

    text = finite_json(
        {"a": float("nan"), "b": {"c": [1.0, float("inf")]}, "d": np.float64(-np.inf), "e": 2}
    )
    doc = strict_json(text)
    assert doc["a"] is None and doc["b"]["c"] == [1.0, None] and doc["d"] is None and doc["e"] == 2
    assert doc["non_finite"] == {"a": "nan", "b.c[1]": "inf", "d": "-inf"}


@pytest.mark.parametrize("value", ["nan", "inf", "0", "-40"])
def test_analyze_frequency_not_a_positive_number_is_refused_by_name(capsys, value):
    with pytest.raises(SystemExit) as exc:
        cli(capsys, "analyze", PVPF_BAG, "--frequency", value)
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "argument --frequency: --frequency must be a finite number > 0" in err, err
    assert "convert" not in err and "Traceback" not in err


@pytest.mark.parametrize("value", ["7", "1e9"])
def test_analyze_frequency_the_recording_cannot_take_names_the_option_and_range(capsys, value):
    code, _, err = cli(capsys, "analyze", PVPF_BAG, "--frequency", value)
    line = one_error_line(err, "analyze")
    assert code == 2
    assert "parameter '--frequency'" in line and "(0, 5000] Hz, dividing" in line, line


def test_check_controller_refuses_a_wait_that_is_not_a_number(capsys):
    code, _, err = cli(capsys, "check-controller", "nobody", "--wait", "nan")
    assert code == 2 and "parameter '--wait': nan (accepted: [0, 3600] s)" in one_error_line(
        err, "check-controller"
    )


@pytest.mark.parametrize("command", ["analyze", "plot", "identify", "replay"])
def test_a_directory_as_input_is_named_a_directory_with_its_recordings(capsys, tmp_path, command):
    (tmp_path / "b.mcap").write_bytes(b"")
    (tmp_path / "a.mcap").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("")
    code, _, err = cli(capsys, command, str(tmp_path))
    line = one_error_line(err, command)
    assert code == 2
    assert f"{tmp_path} is a directory, holding {tmp_path}/a.mcap, {tmp_path}/b.mcap (" in line
    assert "not found" not in line and "notes.txt" not in line
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli(capsys, command, str(empty))
    assert code == 2 and f"{empty} is a directory (accepted:" in one_error_line(err, command)


@pytest.mark.parametrize("processes", [False, True], ids=["composed", "processes"])
def test_run_refuses_unknown_config_keys_as_simulate_does(capsys, tmp_path, processes):
    text = open(os.path.join(ROOT, "config", "voltage.yaml"), encoding="utf-8").read()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("    drive: voltage", "    drive: voltage\n    bogus_key: 3.0", 1))
    for command in ("simulate", "run"):
        argv = [command, "--config", str(bad), "--duration", "0.05"]
        if command == "run" and processes:
            argv.append("--processes")
        code, _, err = cli(capsys, *argv)
        line = one_error_line(err, command)
        assert code == 2 and "parameter 'bogus_key': unknown parameter in" in line, line


def test_a_full_disk_under_the_composed_run_keeps_the_partial_recording_and_writes_no_png(
    capsys, tmp_path, monkeypatch
):
    """ENOSPC injected into the recording's writes after its first complete chunk."""
    from piezo_scanner.recordings import mcap_writer
    from piezo_scanner.recordings.read import load

    real_write = mcap_writer._DirectFile.write
    room = 1_500_000  # bytes the disk takes: one 1 MiB chunk and a part of the next

    def write(self, data):
        if self.tell() + len(data) > room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self.path)
        return real_write(self, data)

    monkeypatch.setattr(mcap_writer._DirectFile, "write", write)
    out = tmp_path / "scan.mcap"
    code, stdout, err = cli(capsys, "run", "--out", str(out), "--duration", "1.0", "--quiet")
    lines = [ln for ln in err.splitlines() if ln.startswith("piezo-scanner run")]
    assert code == 3, err
    assert "Traceback" not in err
    assert len(lines) == 1 and f"the disk of {out} is full: it holds " in lines[0], err
    assert "readable up to its last complete chunk; no plot written" in lines[0]
    assert out.exists() and not (tmp_path / "scan.png").exists()
    rec = load(str(out))
    assert rec.recovered and 0 < rec.samples().n < 20000
    assert "20000 samples" in stdout  # the loop went on to its end


def test_an_output_cut_short_that_reads_a_chunk_is_kept_and_an_empty_png_removed(tmp_path):
    import shutil
    import time

    from piezo_scanner.recordings.cut_short import remove_cut_short

    start = time.time()
    rec = tmp_path / "scan.mcap"
    data = open(PVPF_BAG, "rb").read()
    rec.write_bytes(data[: len(data) * 3 // 4])  # no summary, no footer: a killed writer's
    empty = tmp_path / "scan.mcap.header"
    empty.write_bytes(data[:40])
    png = tmp_path / "scan.png"
    png.write_bytes(b"")
    shutil.copy(empty, tmp_path / "head.mcap")
    removed = remove_cut_short([str(rec), str(png), str(tmp_path / "head.mcap")], start)
    assert rec.exists() and sorted(removed) == sorted([str(png), str(tmp_path / "head.mcap")])


def test_a_node_that_died_exits_4_with_its_name_and_signal(capsys, monkeypatch):
    from piezo_scanner.core.errors import NodeDied
    from piezo_scanner.ros import processes

    def died(*args, **kwargs):
        raise NodeDied("plant_emulator", -signal.SIGKILL, 3116, 20000)

    monkeypatch.setattr(processes, "run_processes", died)
    code, _, err = cli(capsys, "run", "--processes", "--duration", "1.0", "--quiet")
    line = one_error_line(err, "run")
    assert code == 4
    assert "node plant_emulator ended by signal SIGKILL at sample 3116 of 20000" in line, line
    code, _, err = cli(capsys, "run", "--respawn", "--duration", "1.0", "--quiet")
    assert code == 2 and "parameter '--respawn': without --processes" in one_error_line(err, "run")


def test_the_plain_example_ends_cleanly_on_ctrl_c(tmp_path):
    design = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "design", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert design.returncode == 0, design.stderr
    (tmp_path / "pvpf.json").write_text(design.stdout)
    p = subprocess.Popen(
        [sys.executable, EXAMPLE, str(tmp_path / "pvpf.json")],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = Lines(p.stdout)
        wait_for(lambda: lines.has("waiting for the reference and the plant"), 60, "the node")
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0, lines.text
        lines.join()
        assert "Traceback" not in lines.text and "Error" not in lines.text, lines.text
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
