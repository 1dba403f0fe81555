"""`piezo-scanner design`: JSON keys, readable output, and errors without tracebacks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from piezo_scanner.core.closed_loop import interconnect
from piezo_scanner.core.plant import load_axis_model
from piezo_scanner.core.pvpf import PVPFDesign


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "design", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_json_has_the_documented_keys_and_consistent_values():
    r = run("--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in (
        "drive",
        "K",
        "gamma1",
        "gamma2",
        "two_xi_omega_c",
        "omega_c_sq",
        "xi",
        "omega_c",
        "controller",
        "closed_loop_poles",
        "damping_db",
        "discrete",
    ):
        assert key in out, key
    assert out["drive"] == "voltage" and len(out["K"]) == 4
    assert set(out["controller"]) == {"num", "den"} and set(out["damping_db"]) == {"vv", "dv"}
    disc = out["discrete"]
    assert disc["method"] == "zoh" and disc["rate_hz"] == 20000.0
    assert set(disc["damping_db"]) == {"vv", "dv"} and len(disc["closed_loop_poles"]) == 4
    # the JSON controller, rebuilt and closed around the plant, has the JSON closed-loop poles
    num, den = out["controller"]["num"], out["controller"]["den"]
    assert den[0] == 1.0 and np.isclose(out["omega_c"] ** 2, den[2])
    ctrl = PVPFDesign(
        "pvpf", (), tuple(out["K"]), 0, 0, num[0], num[1], den[1], den[2]
    ).state_space()
    plant = load_axis_model("voltage")
    poles = interconnect(plant.state_space(), ctrl).poles()
    want = np.array([complex(*p) for p in out["closed_loop_poles"]])
    assert np.allclose(np.sort(np.abs(poles)), np.sort(np.abs(want)), rtol=1e-6)


def test_poles_option_charge_and_tustin():
    r = run(
        "--drive",
        "charge",
        "--poles",
        "-2039.5+5424.4j,-2039.5-5424.4j,-2039.5+5424.4j,-2039.5-5424.4j",
        "--method",
        "tustin",
        "--rate",
        "40000",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["drive"] == "charge" and out["discrete"]["method"] == "tustin"
    assert out["discrete"]["rate_hz"] == 40000.0 and out["discrete"]["stable"]


def test_readable_summary():
    r = run()
    assert r.returncode == 0
    assert "K(s) = (" in r.stdout and "G_vv" in r.stdout and "dB" in r.stdout


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--poles", "-10+5337j,-10-5337j,-10+5337j,-10-5337j"], "(39)"),
        (["--poles", "-50+50j,-50-50j,-50+50j,-50-50j"], "(40)"),
        (["--poles", "-1+2j,-1-2j"], "exactly 4"),
        (["--poles", "abc"], "--poles"),
        (["--shift", "-3"], "--shift"),
        (["--rate", "10"], "--rate"),
        (["--rate", "nan"], "--rate"),
        (["--drive", "current"], "--drive"),
        (["--shift", "100", "--poles", "-1+1j"], "not allowed with"),
        (["--config", "/nonexistent.yaml"], "file not found"),
    ],
)
def test_bad_arguments_give_one_clear_line_and_exit_2(args, needle):
    r = run(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
