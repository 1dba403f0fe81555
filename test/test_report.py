"""`piezo-scanner report --short`: every figure of the paper's experiments, through the ROS 2
graph."""

import json
import os

from piezo_scanner.app.cli import main
from piezo_scanner.app.report import FIGURES


def test_short_report_through_the_graph_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", "--short", "--out", str(out)]) == 0
    names = [n for group in FIGURES.values() for n in group]
    for n in names:
        assert os.path.getsize(out / n) > 5000, n  # a PNG with content
    md = (out / "report.md").read_text()
    assert all(f"]({n})" in md for n in names)
    assert "ROS 2 graph" in md and "| 12-13, 15 |" in md
    nums = json.loads((out / "report.json").read_text())
    # the paper: about 30 dB of damping, predicted and measured; feed-forward + PVPF tracks well
    for drive in ("voltage", "charge"):
        d = nums[f"{drive}_damping_db"]
        assert d["V"]["model_peak_db"] > 25 and d["V"]["measured_at_resonance_db"] > 25, drive
    v = nums["voltage_scans"]
    assert v["cl_ff"]["rms_pct"] < 0.1 < v["ol"]["rms_pct"]
    assert v["ol"]["h21_db"] > v["cl"]["h21_db"] + 15
    assert nums["hysteresis_width_pct"]["charge"] < nums["hysteresis_width_pct"]["voltage"]
    assert "report.md" in capsys.readouterr().out
    # a second run into the same directory needs --force
    assert main(["report", "--short", "--out", str(out)]) == 2
