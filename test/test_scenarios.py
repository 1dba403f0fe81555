"""`piezo-scanner check-controller --scenarios`: the built-in PVPF passes the shipped scenarios, a
deliberately fragile law fails one with a line naming it and why; thresholds gate."""

import json
import os

import pytest

from piezo_scanner.app.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRAGILE = os.path.join(ROOT, "examples", "fragile_pvpf.py") + ":FragilePVPF"


def cli(capsys, *argv) -> tuple[int, str, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_pvpf_passes_the_three_shipped_scenarios(capsys):
    code, out, _ = cli(capsys, "check-controller", "--scenarios", "--json")
    assert code == 0, out
    rows = {r["name"]: r for r in json.loads(out)["scenarios"]}
    assert set(rows) == {"scenario_noisy_sensor", "scenario_thermal_drift", "scenario_dropouts"}
    for r in rows.values():
        assert r["passed"] and r["stable"] and r["damping_db"] > 15.0, r
    assert rows["scenario_dropouts"]["lost"] > 20  # 1 % of 5000 samples
    assert rows["scenario_dropouts"]["resent"] >= rows["scenario_dropouts"]["lost"]
    assert rows["scenario_noisy_sensor"]["lost"] == 0


def test_a_fragile_law_fails_the_delayed_scenario_naming_it_and_why(capsys):
    code, out, _ = cli(capsys, "check-controller", "--scenarios", "--law", FRAGILE)
    assert code == 1
    lines = out.splitlines()
    fail = [ln for ln in lines if ln.strip().startswith("FAIL")]
    assert len(fail) == 1 and "scenario_noisy_sensor" in fail[0] and "UNSTABLE" in fail[0]
    why = [ln for ln in lines if "scenario_noisy_sensor fails:" in ln]
    assert why and "unstable" in why[0] and "saturated samples" in why[0]
    assert sum(ln.strip().startswith("PASS") for ln in lines) == 2
    assert "2 of 3 scenarios passed" in out


def test_thresholds_come_from_the_options(capsys):
    drift = os.path.join(ROOT, "config", "scenario_thermal_drift.yaml")
    code, out, _ = cli(capsys, "check-controller", "--scenarios", drift, "--max-e-rms", "0.1")
    assert code == 1 and "e_rms 0.59 % > 0.1 %" in out.replace("0.592", "0.59")
    code, out, _ = cli(capsys, "check-controller", "--scenarios", drift, "--min-damping-db", "40")
    assert code == 1 and "dB < 40 dB" in out


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--scenarios", "--max-e-rms", "-1"], "parameter '--max-e-rms'"),
        (["--scenarios", "nowhere.yaml"], "parameter '--scenarios': file not found"),
        (["pvpf_controller", "--scenarios"], "parameter 'NODE'"),
        (["--scenarios", "--inject", "delay_samples=101"], "parameter 'inject.delay_samples'"),
    ],
)
def test_bad_arguments_are_one_line(capsys, argv, needle):
    code, out, err = cli(capsys, "check-controller", *argv)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
