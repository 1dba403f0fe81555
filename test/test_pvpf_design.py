"""PVPF pole placement, eqs. (29)-(50), checked against the paper's printed numbers and an
independent interconnection."""

import numpy as np
import pytest

from piezo_scanner.core.closed_loop import analyse, interconnect
from piezo_scanner.core.errors import InfeasibleDesign, PiezoScannerError
from piezo_scanner.core.plant import load_axis_model
from piezo_scanner.core.pvpf import (
    design_ppf,
    design_pvpf,
    linear_constraint_coefficients,
    poly_from_poles,
    shifted_poles,
)

# eq. (52) and eq. (66), as printed
POLES_52 = [-2030.1 + 5337.3j, -2030.1 - 5337.3j, -2030.1 + 5337.3j, -2030.1 - 5337.3j]
POLES_66 = [-2039.5 + 5424.4j, -2039.5 - 5424.4j, -2039.5 + 5424.4j, -2039.5 - 5424.4j]


def sig(x, n):
    """x rounded to n significant digits."""
    return float(f"{x:.{n - 1}e}")


@pytest.fixture
def voltage():
    return load_axis_model("voltage")


@pytest.fixture
def charge():
    return load_axis_model("charge")


def test_voltage_design_reproduces_K_and_controller_53(voltage):
    d = design_pvpf(voltage, POLES_52)
    K1, K2, K3, K4 = d.K
    # Section V: K1 = 8.1204e3, K2 = 8.1701e7, K3 = 2.6479e11, K4 = 1.0633e15 (printed "10^18" by
    # the OCR)
    assert (sig(K1, 5), sig(K2, 5), sig(K3, 5), sig(K4, 5)) == (
        8.1204e3,
        8.1701e7,
        2.6479e11,
        1.0633e15,
    )
    # (53): K(s) = (-1915 s + 2.626e7) / (s^2 + 8582 s + 4.558e7)
    assert sig(d.gamma1, 4) == -1915.0
    assert sig(d.gamma2, 4) == 2.626e7
    assert sig(d.two_xi_omega_c, 4) == 8582.0
    assert sig(d.omega_c_sq, 4) == 4.558e7


def test_charge_design_against_printed_controller_67(charge):
    """(67): (-6564 s + 9.302e7) / (s^2 + 8591 s + 4.649e7).

    From the poles (66) as printed (0.1 rad/s), every term agrees with (67) within 0.15 %. From the
    unrounded shift of the Table II poles (what (66) rounds), Gamma1, 2 xi wc and wc^2 agree to all
    4 printed digits and Gamma2 is 9.3026e7 against the printed 9.302e7 (0.06 %). README:
    'Charge design against (67)'."""
    printed = {
        "gamma1": -6564.0,
        "gamma2": 9.302e7,
        "two_xi_omega_c": 8591.0,
        "omega_c_sq": 4.649e7,
    }
    d66 = design_pvpf(charge, POLES_66)
    for name, value in printed.items():
        assert abs(getattr(d66, name) / value - 1) < 1.5e-3, name
    d = design_pvpf(charge, shifted_poles(charge, 2000.0))
    for name in ("gamma1", "two_xi_omega_c", "omega_c_sq"):
        assert sig(getattr(d, name), 4) == printed[name], name
    assert abs(d.gamma2 / printed["gamma2"] - 1) < 1e-3
    # Section VI-E: K1 = 8.158e3, K2 = 8.381e7, K3 = 2.74e11, K4 = 1.128e15
    K1, K2, K3, K4 = d66.K
    assert (sig(K1, 4), sig(K2, 4), sig(K3, 3), sig(K4, 4)) == (8.158e3, 8.381e7, 2.74e11, 1.128e15)


def match_poles(got, want):
    """Pair each wanted pole with the nearest remaining computed one; the largest distance."""
    got = list(got)
    worst = 0.0
    for w in want:
        k = min(range(len(got)), key=lambda i: abs(got[i] - w))
        worst = max(worst, abs(got.pop(k) - w))
    return worst


@pytest.mark.parametrize("drive,poles", [("voltage", POLES_52), ("charge", POLES_66)])
def test_interconnection_poles_equal_requested(drive, poles):
    plant = load_axis_model(drive)
    d = design_pvpf(plant, poles)
    cl = interconnect(plant.state_space(), d.state_space())
    # a double pole pair: the eigenvalues of a nearly defective matrix split by ~sqrt(eps)|p| (0.1
    # rad/s)
    assert match_poles(cl.poles(), poles) < 1e-4 * abs(poles[0])
    # an independent route: the characteristic polynomial den_G den_K - num_G num_K by polynomial
    # algebra
    num_y, den_y = plant.tf_y()
    char = np.polysub(np.polymul(den_y, d.den), np.polymul(num_y, d.num))
    assert np.allclose(char / char[0], np.poly(poles), rtol=1e-9)


def test_interconnection_places_distinct_poles_exactly(voltage):
    poles = [-1500 + 5000j, -1500 - 5000j, -2500 + 6000j, -2500 - 6000j]
    d = design_pvpf(voltage, poles)
    got = interconnect(voltage.state_space(), d.state_space()).poles()
    assert match_poles(got, poles) < 1e-8 * 6000


def closed_loop_gain_db(plant, d, channel, w):
    """|r -> y| or |r -> d| of the closed loop by transfer-function algebra: G / (1 - G_y K)."""
    s = 1j * w
    gy = plant.G_y(s)
    g = gy if channel == "y" else plant.G_d(s)
    return 20 * np.log10(abs(g / (1 - gy * d.K_of_s(s)))), 20 * np.log10(abs(g))


@pytest.mark.parametrize("drive,poles", [("voltage", POLES_52), ("charge", POLES_66)])
def test_damping_about_30_db(drive, poles):
    """Fig. 12 (voltage) and Fig. 25 (charge): 'a damping of around 30 dB at the resonance'.

    Independently of the package's analysis: the open-loop peak frequency from a dense grid, the
    closed loop by transfer-function algebra. Computed: 29.8 dB (voltage), 27.5 dB (charge). The
    paper's figure is read off a plot, so the voltage case is held to 30 +- 1 dB, the charge case to
    30 +- 3 dB, and both to the package's own figure to 0.05 dB.
    """
    plant = load_axis_model(drive)
    d = design_pvpf(plant, poles)
    w = np.linspace(0.9 * plant.omega, 1.1 * plant.omega, 200001)
    for channel, key in (("y", "damping_vv"), ("d", "damping_dv")):
        cl_db, ol_db = closed_loop_gain_db(plant, d, channel, w)
        k = np.argmax(ol_db)
        ours = ol_db[k] - cl_db[k]
        tol = 1.0 if drive == "voltage" else 3.0
        assert abs(ours - 30.0) < tol
        a = analyse(plant, plant.state_space(), d.state_space())
        assert abs(getattr(a, key).at_resonance_db - ours) < 0.05


def test_shifted_poles_are_eq_52(voltage):
    p = np.array(shifted_poles(voltage, 2000.0))
    assert np.allclose(np.sort_complex(p), np.sort_complex(np.array(POLES_52)), atol=0.05)


def test_infeasible_request_names_constraint_39(voltage):
    # the sum of the poles (K1) below 2 zeta omega forces 2 xi omega_c < 0
    with pytest.raises(InfeasibleDesign, match=r"\(39\)") as info:
        design_pvpf(voltage, [-10 + 5337j, -10 - 5337j, -10 + 5337j, -10 - 5337j])
    assert "-10+5337j" in str(info.value)


def test_infeasible_request_names_constraint_40(voltage):
    # slow poles: omega1^2 = K2 - omega^2 - 2 zeta omega (K1 - 2 zeta omega) < 0, so omega_c^2 < 0
    # (38)
    poles = [-50 + 50j, -50 - 50j, -50 + 50j, -50 - 50j]
    a_coef, b_coef = linear_constraint_coefficients(voltage)
    K1, K2, K3, K4 = poly_from_poles(poles)
    # the request really violates (42)
    assert b_coef[0] * K1 + b_coef[1] * K2 + b_coef[2] * K4 <= b_coef[3]
    assert a_coef[0] * K1 + a_coef[1] * K2 + a_coef[2] * K3 > a_coef[3]  # and not (41)
    with pytest.raises(InfeasibleDesign, match=r"\(40\)"):
        design_pvpf(voltage, poles)


def test_linear_inequalities_41_42_agree_with_39_40(voltage, charge):
    rng = np.random.default_rng(1)
    for plant in (voltage, charge):
        (a1, a2, a3, a4), (b1, b2, b3, b4) = linear_constraint_coefficients(plant)
        for _ in range(200):
            re = -rng.uniform(50, 6000, 2)
            im = rng.uniform(100, 12000, 2)
            poles = [
                complex(re[0], im[0]),
                complex(re[0], -im[0]),
                complex(re[1], im[1]),
                complex(re[1], -im[1]),
            ]
            K1, K2, K3, K4 = poly_from_poles(poles)
            lhs39 = a1 * K1 + a2 * K2 + a3 * K3 - a4
            lhs40 = b1 * K1 + b2 * K2 + b3 * K4 - b4
            try:
                d = design_pvpf(plant, poles)
            except InfeasibleDesign:
                assert lhs39 <= 0 or lhs40 <= 0
                continue
            assert np.isclose(lhs39, d.two_xi_omega_c, rtol=1e-6, atol=1e-6 * abs(a4))
            assert np.isclose(lhs40, d.omega_c_sq, rtol=1e-6, atol=1e-9 * abs(b4))


def test_bad_pole_requests_are_refused(voltage):
    with pytest.raises(PiezoScannerError, match="exactly 4"):
        design_pvpf(voltage, [-1 + 1j, -1 - 1j])
    with pytest.raises(PiezoScannerError, match="conjugate"):
        design_pvpf(voltage, [-100 + 5000j, -10 - 5000j, -10 + 5000j, -10 - 5000j])
    with pytest.raises(PiezoScannerError, match="finite"):
        design_pvpf(voltage, [complex("nan"), 0, 0, 0])
    with pytest.raises(PiezoScannerError, match="shift"):
        shifted_poles(voltage, -5.0)


def test_ppf_cannot_reach_eq_52_but_reaches_its_own_family(voltage):
    d = design_ppf(voltage, POLES_52)
    assert d.gamma1 == 0.0
    got = interconnect(voltage.state_space(), d.state_space()).poles()
    # not the requested double pair ...
    assert match_poles(got, POLES_52) > 100.0
    # ... but stable, damped, and with the requested sum, pair sum and product of poles (K1, K2, K4)
    assert np.all(got.real < 0)
    K = np.poly(got).real[1:]
    assert np.allclose(K[[0, 1, 3]], np.array(poly_from_poles(POLES_52))[[0, 1, 3]], rtol=1e-8)
    # a request taken from a PPF loop's own poles is reached exactly
    again = design_ppf(voltage, got)
    got2 = interconnect(voltage.state_space(), again.state_space()).poles()
    assert match_poles(got2, got) < 1e-6 * 6000
