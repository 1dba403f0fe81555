"""Table I / Table II models: values, poles, and the state space of eqs. (10)-(11) against the
transfer functions."""

import numpy as np
import pytest

from piezo_scanner.core.plant import load_axis_model


@pytest.fixture(params=["voltage", "charge"])
def plant(request):
    return load_axis_model(request.param)


def test_table_values_are_loaded_from_config():
    v = load_axis_model("voltage")
    assert (v.k1, v.two_zeta_omega, v.omega_sq, v.d1) == (1.6711e7, 60.2, 2.8488e7, -0.2723)
    assert (v.c1, v.c2, v.c3) == (0.0055, -112.3, 1.807e6)
    q = load_axis_model("charge")
    assert (q.k1, q.two_zeta_omega, q.omega_sq, q.d1) == (4.8753e6, 78.9826, 2.9426e7, -0.078)
    assert (q.c1, q.c2, q.c3) == (0.0015, 0.1185, 5.874e5)


def test_open_loop_poles_match_eqs_51_and_65():
    # (51): -30.1 +- j5337.3;  (65): -39.5 +- j5424.4 (printed to 0.1 rad/s)
    for drive, (re, im) in {"voltage": (-30.1, 5337.3), "charge": (-39.5, 5424.4)}.items():
        p = load_axis_model(drive).poles()
        up = p[np.argmax(p.imag)]
        assert round(up.real, 1) == re and round(up.imag, 1) == im
        assert np.isclose(p[np.argmin(p.imag)], np.conj(up))


def test_state_space_equals_transfer_functions(plant):
    ss = plant.state_space()
    w = np.geomspace(10.0, 2e5, 400)
    H = ss.freqresp(w)
    num_y, den = plant.tf_y()
    num_d, _ = plant.tf_d()
    s = 1j * w
    assert np.allclose(H[:, 0, 0], np.polyval(num_y, s) / np.polyval(den, s), rtol=1e-9)
    assert np.allclose(H[:, 1, 0], np.polyval(num_d, s) / np.polyval(den, s), rtol=1e-9)
    assert np.allclose(np.sort_complex(ss.poles()), np.sort_complex(np.roots(den)))


def test_dc_gains_and_feedthrough(plant):
    H0 = plant.state_space().freqresp(np.array([0.0]))[0]
    assert np.isclose(H0[0, 0].real, plant.k1 / plant.omega_sq + plant.d1)
    assert np.isclose(H0[1, 0].real, plant.c3 / plant.omega_sq)
    # far above the resonance G_y tends to its feed-through d1 and G_d to c1 (eqs. 5, 6)
    Hinf = plant.state_space().freqresp(np.array([1e9]))[0]
    assert np.isclose(Hinf[0, 0].real, plant.d1, atol=1e-3)
    assert np.isclose(Hinf[1, 0].real, plant.c1, atol=1e-4)


def test_charge_drive_relation_eq_58_holds_roughly():
    """Eq. (58): G_qq = G_vv / (Cp (1 + G_vv)). Tables I and II were fitted separately, so the
    implied 1/Cp from the DC values of G_qq and G_dq agree only roughly (within 15 %)."""
    v, q = load_axis_model("voltage"), load_axis_model("charge")
    inv_cp_from_qq = q.dc_gain_y() * (1 + v.dc_gain_y()) / v.dc_gain_y()
    inv_cp_from_dq = q.dc_gain_d() * (1 + v.dc_gain_y()) / v.dc_gain_d()
    assert abs(inv_cp_from_qq / inv_cp_from_dq - 1) < 0.15
    # and the charge-driven tube is stiffer: higher resonance (Section VI-B)
    assert q.omega > v.omega


def test_frequency_scaling_of_the_mode_split_keeps_damping_ratio_and_dc_gains(plant):
    """The coupling's two bending modes (tube.TwoAxisTube.modes): same damping ratio, same DC
    gains."""
    p2 = plant.with_frequency_scaled(0.95)
    assert np.isclose(p2.omega, 0.95 * plant.omega)
    assert np.isclose(p2.zeta, plant.zeta)
    assert np.isclose(p2.dc_gain_y(), plant.dc_gain_y())
    assert np.isclose(p2.dc_gain_d(), plant.dc_gain_d())


@pytest.mark.parametrize("alpha", [0.9, 0.95, 1.05])
def test_added_mass_scales_decay_rate_and_residues_with_alpha_squared(plant, alpha):
    """Figs. 9, 17: an added mass at the same stiffness and dashpot, m' = m / alpha^2. The poles,
    found here as the roots of the new denominator, have their real part (-c / 2m) times alpha^2 and
    their modulus (sqrt(k/m)) times alpha; the DC gains and the feed-throughs stay; the residues
    (force over mass) of the modal part scale with alpha^2 against the same pole pair."""
    a2 = alpha * alpha
    p2 = plant.with_added_mass(alpha)
    poles0 = np.roots([1.0, plant.two_zeta_omega, plant.omega_sq])
    poles1 = np.roots([1.0, p2.two_zeta_omega, p2.omega_sq])
    up0, up1 = poles0[np.argmax(poles0.imag)], poles1[np.argmax(poles1.imag)]
    lo1 = poles1[np.argmin(poles1.imag)]
    assert up1.real == pytest.approx(a2 * up0.real, rel=1e-12)
    assert abs(up1) == pytest.approx(alpha * abs(up0), rel=1e-12)
    # the damping is c/m: 2 zeta omega scales with alpha^2, not with alpha (the damping ratio with
    # alpha)
    assert p2.two_zeta_omega == pytest.approx(a2 * plant.two_zeta_omega, rel=1e-12)
    assert abs(p2.two_zeta_omega - alpha * plant.two_zeta_omega) > 0.01 * plant.two_zeta_omega
    assert p2.zeta == pytest.approx(alpha * plant.zeta, rel=1e-12)
    # DC gains and feed-throughs, from the transfer functions themselves
    assert p2.G_y(0.0).real == pytest.approx(plant.G_y(0.0).real, rel=1e-12)
    assert p2.G_d(0.0).real == pytest.approx(plant.G_d(0.0).real, rel=1e-12)
    big = 1e12j
    assert p2.G_y(big).real == pytest.approx(plant.d1, abs=1e-9)
    assert p2.G_d(big).real == pytest.approx(plant.c1, abs=1e-9)
    # residues at the upper pole, numerically: (s - p) G(s) at s next to p
    eps = 1e-6 * abs(up1)
    res_y = eps * (p2.G_y(up1 + eps) - p2.d1)
    res_d = eps * (p2.G_d(up1 + eps) - p2.c1)
    want_y = a2 * plant.k1 / (up1 - lo1)
    want_d = (
        a2
        * (
            (plant.c2 - plant.c1 * plant.two_zeta_omega) * up1
            + plant.c3
            - plant.c1 * plant.omega_sq
        )
        / (up1 - lo1)
    )
    assert abs(res_y / want_y - 1) < 1e-5
    assert abs(res_d / want_d - 1) < 1e-5
    # lightly damped: the residue of G_y itself grows by about alpha (k1 / (2 j omega_d), k1 times
    # alpha^2)
    res0 = plant.k1 / (up0 - poles0[np.argmin(poles0.imag)])
    assert abs(res_y) / abs(res0) == pytest.approx(alpha, rel=1e-3)


def test_instrument_perturbation_is_the_added_mass():
    from piezo_scanner.instrument.instrument import InstrumentConfig

    cfg = InstrumentConfig.load("voltage", perturb=0.95)
    assert cfg.tube().axis == cfg.axis.with_added_mass(0.95)
    assert InstrumentConfig.load("voltage").tube().axis == cfg.axis
