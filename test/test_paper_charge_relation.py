"""Eqs. (58)-(60) evaluated with Table I's voltage models, against Table II. The
closed form of core/plant.py is checked against (58)-(59) evaluated point by point, and the table
of docs/paper.md ("Eqs. (58)-(60) against Table II") is the one computed here."""

import math
import os

import numpy as np

from piezo_scanner.core.plant import (
    charge_drive_from_voltage,
    charge_drive_off_resonance,
    implied_C_p,
    load_axis_model,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _models():
    v, q = load_axis_model("voltage"), load_axis_model("charge")
    cp = implied_C_p(v, q)
    return v, q, cp, charge_drive_from_voltage(v, cp), charge_drive_off_resonance(v, cp)


def test_the_closed_form_is_eqs_58_and_59_point_by_point():
    v, _, cp, exact, _ = _models()
    s = 1j * np.geomspace(1.0, 1e6, 2000)
    assert np.allclose(exact.G_y(s), v.G_y(s) / (cp * (1 + v.G_y(s))), rtol=1e-9, atol=0)
    assert np.allclose(exact.G_d(s), v.G_d(s) / (cp * (1 + v.G_y(s))), rtol=1e-9, atol=0)
    # the resonance is where 1 + G_vv has its zeros: the poles of (58)
    poles = np.roots(np.polyadd((1 + v.d1) * v.den(), [v.k1]))
    assert np.allclose(np.abs(poles), exact.omega, rtol=1e-12)


def test_c_p_is_the_one_that_makes_g_dq0_table_iis():
    v, q, cp, exact, _ = _models()
    assert math.isclose(exact.dc_gain_d(), q.dc_gain_d(), rel_tol=1e-12)
    # the config's charge amplifier has this C_p, to its printed digits
    from piezo_scanner.instrument.instrument import InstrumentConfig

    assert round(cp, 2) == InstrumentConfig.load("charge").charge_C_p


def test_the_charge_driven_tube_is_stiffer_by_58():
    """Section VI-B: 'the tube appears slightly stiffer with slightly higher resonance frequencies'.
    By (58) the resonance rises from omega to omega sqrt(1 + k1 / ((1 + d1) omega^2)); Table II's is
    higher than Table I's too."""
    v, q, _, exact, approx = _models()
    assert exact.omega > v.omega and q.omega > v.omega
    assert math.isclose(
        exact.omega, v.omega * math.sqrt(1 + v.k1 / ((1 + v.d1) * v.omega_sq)), rel_tol=1e-12
    )
    assert approx.omega == v.omega  # (60) keeps Table I's resonance


def table_rows() -> list[str]:
    """The rows of docs/paper.md's table, as computed."""
    _, q, _, exact, approx = _models()

    def row(label, fmt, get):
        return f"| {label} | " + " | ".join(format(get(m), fmt) for m in (exact, approx, q)) + " |"

    return [
        row("resonance ω/2π, Hz", ".1f", lambda m: m.omega / (2 * math.pi)),
        row("damping ratio ζ", ".4f", lambda m: m.zeta),
        row("k1, V/µC·rad²/s²", ".4g", lambda m: m.k1),
        row("G_qq(0) = k1/ω² + d1, V/µC", ".4f", lambda m: m.dc_gain_y()),
        row("feed-through d1 = G_qq(∞), V/µC", ".4f", lambda m: m.d1),
        row("G_dq(0) = c3/ω², µm/µC", ".5f", lambda m: m.dc_gain_d()),
        row("feed-through c1 = G_dq(∞), µm/µC", ".5f", lambda m: m.c1),
        row("c2, µm/µC·rad/s", ".4g", lambda m: m.c2),
    ]


def test_docs_paper_md_states_the_computed_table():
    with open(os.path.join(ROOT, "docs", "paper.md"), encoding="utf-8") as fh:
        doc = fh.read()
    _, _, cp, _, _ = _models()
    assert f"C_p = {cp:.4f} µC/V" in doc
    missing = [r for r in table_rows() if r not in doc]
    assert not missing, "docs/paper.md lacks the computed rows:\n" + "\n".join(missing)
