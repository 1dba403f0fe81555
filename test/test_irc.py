"""Integral resonant control (core/irc.py): the design against the state-space
interconnection of plant and controller (core/closed_loop.py, which uses none of the design
formulas), its damping, its robustness to the resonance moving from x0.5 to x1.5, and `design
--controller irc`."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from piezo_scanner.core.closed_loop import analyse, interconnect
from piezo_scanner.core.controller import IRCLaw, design_for
from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.irc import characteristic, design_irc
from piezo_scanner.core.plant import StateSpace, load_axis_model
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.spec import ScanSpec

DT = 1.0 / 20000.0


@pytest.fixture(scope="module", params=["voltage", "charge"])
def plant(request):
    return load_axis_model(request.param)


def _k(gamma, D):
    """K(s) = Gamma / (s - Gamma D) built here from the scheme (z = (Gamma / s)(v + D z))."""
    return StateSpace(
        np.array([[gamma * D]]), np.array([[gamma]]), np.array([[1.0]]), np.zeros((1, 1))
    )


def _min_damping_ratio(poles):
    return float(np.min(-poles.real / np.abs(poles)))


def test_the_feedthrough_puts_the_zeros_of_g_plus_d_below_the_poles(plant):
    des = design_irc(plant, 2.0)
    assert math.isclose(des.D, -2.0 * (plant.k1 / plant.omega_sq + plant.d1), rel_tol=1e-12)
    # zeros of G + D: the numerator of (k1 + (d1 + D) den) / den, found by np.roots
    zeros = np.roots(plant.k1 * np.array([0, 0, 1.0]) + (plant.d1 + des.D) * plant.den())
    assert np.all(zeros.real < 0) and np.all(np.abs(zeros.imag) > 0.98 * np.abs(zeros))
    assert np.allclose(np.abs(zeros), des.zero_rad_s, rtol=1e-3)
    assert des.zero_rad_s < 0.9 * plant.omega
    # without the feed-through the zeros of G_vv are not there (real, one in the right half plane)
    g_zeros = np.roots(plant.tf_y()[0])
    assert np.any(g_zeros.real > 0) or np.all(np.abs(g_zeros) > plant.omega)


def test_the_interconnection_has_the_design_polynomials_poles(plant):
    des = design_irc(plant)
    cl = interconnect(plant.state_space(), _k(des.gamma, des.D)).poles()
    want = np.roots(characteristic(plant, des.D, des.gamma))
    assert np.allclose(np.sort_complex(cl), np.sort_complex(want), rtol=1e-9)


def test_the_gain_gives_the_largest_damping_ratio_of_the_interconnection(plant):
    des = design_irc(plant)
    best = _min_damping_ratio(interconnect(plant.state_space(), _k(des.gamma, des.D)).poles())
    for f in (0.7, 0.9, 0.99, 1.01, 1.1, 1.4):
        other = interconnect(plant.state_space(), _k(f * des.gamma, des.D)).poles()
        assert _min_damping_ratio(other) <= best + 1e-9, f
    assert math.isclose(best, des.damping_ratio, rel_tol=1e-6)


def test_irc_damps_the_resonance_more_than_pvpf(plant):
    """The damping of the frequency response (open-loop peak against the closed loop, dB) of the
    interconnection, continuous and sampled at 20 kHz: more than 30 dB, and more than PVPF's
    (eq. 52's shift)."""
    des = design_irc(plant)
    k = _k(des.gamma, des.D)
    cont = analyse(plant, plant.state_space(), k)
    samp = analyse(plant, zoh(plant.state_space(), DT), zoh(k, DT))
    pvpf = analyse(plant, plant.state_space(), design_for(plant, "pvpf").state_space())
    assert cont.stable and samp.stable
    for a in (cont, samp):
        assert a.damping_vv.at_resonance_db > 30.0 and a.damping_dv.at_resonance_db > 30.0
    assert abs(cont.damping_dv.at_resonance_db - samp.damping_dv.at_resonance_db) < 0.5
    assert cont.damping_dv.at_resonance_db > pvpf.damping_dv.at_resonance_db


@pytest.mark.parametrize("scale", np.linspace(0.5, 1.5, 21))
def test_the_nominal_design_is_stable_for_the_resonance_scaled(plant, scale):
    """The design for the nominal plant, closed around the plant whose resonance is scaled (the
    same mode at scale x omega; and an added or removed mass), continuous and ZOH-sampled at
    20 kHz: every pole in the left half plane, inside the unit circle."""
    des = design_irc(plant)
    k = _k(des.gamma, des.D)
    for moved in (plant.with_frequency_scaled(scale), plant.with_added_mass(scale)):
        cont = interconnect(moved.state_space(), k).poles()
        samp = interconnect(zoh(moved.state_space(), DT), zoh(k, DT)).poles()
        assert np.all(cont.real < 0), (scale, cont)
        assert np.all(np.abs(samp) < 1), (scale, np.abs(samp).max())


def test_the_loops_dc_gain_is_the_feedthrough_factors():
    """r -> u at DC: 1 / (1 - G(0) / |D|) = f / (f - 1), from the interconnection."""
    plant = load_axis_model("voltage")
    for f in (1.5, 2.0, 4.0):
        des = design_irc(plant, f)
        cl = interconnect(plant.state_space(), _k(des.gamma, des.D))
        u_dc = cl.freqresp(np.array([0.0]))[0, 2, 0].real
        assert math.isclose(u_dc, f / (f - 1.0), rel_tol=1e-9)


def test_the_law_steps_the_zoh_of_k():
    cfg = InstrumentConfig.load("voltage")
    law = IRCLaw(cfg, feedthrough_factor=3.0, gain_rad_s=5000.0)
    kd = zoh(_k(5000.0, -3.0 * cfg.axis.dc_gain_y()), cfg.dt)
    assert np.allclose(law.linear_form().A, kd.A, rtol=1e-12) and law.design.gamma == 5000.0


@pytest.mark.parametrize("perturb", [0.5, 1.5])
def test_a_scan_under_irc_stays_bounded_with_the_added_mass_moved(perturb):
    """The emulated instrument (coupling, hysteresis) with the mass added or removed to the
    limits of `perturb`: the plant refuses no drive and the drive stays within the rails."""
    cfg = InstrumentConfig.load("voltage", perturb=perturb)
    res, m = simulate(cfg, ScanSpec(duration_s=0.1, controller="irc", amplitude=10.0))
    assert m["rejected_inputs"] == 0 and m["saturated_samples"] == 0
    assert np.all(np.isfinite(res.d)) and np.max(np.abs(res.u)) < 3 * 10.0


def _design(*args):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "design", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_design_controller_irc_prints_the_design_and_its_json():
    r = _design("--controller", "irc")
    assert r.returncode == 0, r.stderr
    assert "IRC design" in r.stdout and "Gamma" in r.stdout and "dB" in r.stdout
    out = json.loads(_design("--controller", "irc", "--json").stdout)
    assert out["controller_type"] == "irc" and out["stable"] and out["discrete"]["stable"]
    plant = load_axis_model("voltage")
    k = _k(out["gamma"], out["D"])
    poles = interconnect(plant.state_space(), k).poles()
    want = np.array([complex(*p) for p in out["closed_loop_poles"]])
    assert np.allclose(np.sort_complex(poles), np.sort_complex(want), rtol=1e-9)
    three = json.loads(
        _design("--controller", "irc", "--law-param", "feedthrough_factor=3", "--json").stdout
    )
    assert math.isclose(three["D"], -3.0 * three["G0"]) and three["gamma"] != out["gamma"]


@pytest.mark.parametrize(
    "args, option",
    [
        (["--controller", "irc", "--shift", "100"], "'--shift'"),
        (["--controller", "irc", "--law-param", "gain_rad_s=-1"], "'law.gain_rad_s'"),
        (["--controller", "pvpf", "--law-param", "feedthrough_factor=2"], "'--law-param'"),
    ],
)
def test_design_refuses_irc_options_in_one_line(args, option):
    r = _design(*args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and option in lines[0], r.stderr


def test_irc_stays_stable_where_pvpf_does_not(plant):
    """The resonance scaled up x1.8: the sampled PVPF loop (eq. 52's design) is unstable, the IRC
    loop is not, nor for any scale from x0.05 to x5 (every coefficient of its characteristic
    polynomial stays positive and its Hurwitz determinant too: core/irc.py)."""
    des = design_irc(plant)
    k_irc, k_pvpf = zoh(_k(des.gamma, des.D), DT), zoh(design_for(plant, "pvpf").state_space(), DT)

    def radius(k, scale):
        moved = zoh(plant.with_frequency_scaled(scale).state_space(), DT)
        return np.abs(interconnect(moved, k).poles()).max()

    assert radius(k_pvpf, 1.5) < 1 < radius(k_pvpf, 1.8)
    assert all(radius(k_irc, s) < 1 for s in np.geomspace(0.05, 5.0, 60))
