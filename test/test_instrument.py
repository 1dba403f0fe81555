"""The emulated instrument, stepped one sample at a time, against the Table I/II models and the
paper's descriptions."""

import math
from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.instrument.tube import Coupling

RATE = 20000.0


def stepped(cfg, u):
    ins = Instrument(cfg)
    return np.array([ins.step(a, b) for a, b in np.asarray(u).tolist()]), ins


def uncoupled(drive):
    cfg = InstrumentConfig.load(drive)
    return replace(cfg, coupling=Coupling(), hysteresis=None)


def impulse_modes(y, dt):
    """Damped frequency (rad/s) and decay rate (1/s) of a ringing signal, by an independent route:
    FFT peak (parabolic interpolation) for the frequency, a log-linear fit of the peaks for the
    decay."""
    y = y - y[-200:].mean()
    n = len(y)
    Y = np.abs(np.fft.rfft(y * np.hanning(n), 16 * n))
    k = int(np.argmax(Y[1:])) + 1
    a, b, c = np.log(Y[k - 1 : k + 2])
    k_frac = k + 0.5 * (a - c) / (a - 2 * b + c)
    wd = 2 * math.pi * k_frac / (16 * n * dt)
    peaks = [i for i in range(1, n - 1) if y[i] > y[i - 1] and y[i] >= y[i + 1] and y[i] > 0]
    t = np.array(peaks) * dt
    slope = np.polyfit(t, np.log(y[peaks]), 1)[0]
    return wd, -slope


@pytest.mark.parametrize("drive", ["voltage", "charge"])
def test_stepped_plant_dc_gain_resonance_and_damping_equal_tables(drive):
    cfg = uncoupled(drive)
    a = cfg.axis
    n = 6000
    u = np.zeros((n, 2))
    u[:, 0] = 1.0  # unit step on x+
    y, _ = stepped(cfg, u)
    assert y[-1, 0] == pytest.approx(a.k1 / a.omega_sq + a.d1, rel=2e-4)  # G_vv(0), Table I/II
    assert y[-1, 2] == pytest.approx(a.c3 / a.omega_sq * 1e-6, rel=2e-4)  # G_dv(0), um -> m
    wd, sigma = impulse_modes(y[:, 0], 1 / RATE)
    # the poles of Table I/II: -zeta*omega +- j omega sqrt(1 - zeta^2)
    assert sigma == pytest.approx(a.two_zeta_omega / 2, rel=0.02)
    assert wd == pytest.approx(a.omega * math.sqrt(1 - a.zeta**2), rel=1e-3)


def test_charge_driven_tube_is_stiffer():
    """Section VI-B: under charge drive the resonance is higher (eqs. 58-59)."""
    wv, _ = impulse_modes(
        stepped(uncoupled("voltage"), np.tile([1.0, 0.0], (6000, 1)))[0][:, 0], 1 / RATE
    )
    wq, _ = impulse_modes(
        stepped(uncoupled("charge"), np.tile([1.0, 0.0], (6000, 1)))[0][:, 0], 1 / RATE
    )
    assert wq > wv * 1.01


def sine_gain(cfg, f_hz, inp=0, periods=30, settle_s=0.25):
    """The stepped instrument's complex gain to each output for a sine on input ``inp``, by the
    DFT."""
    P = RATE / f_hz
    n_settle = int(math.ceil(settle_s * f_hz)) * int(round(P))
    N = int(round(periods * P))
    t = np.arange(n_settle + N) / RATE
    u = np.zeros((t.size, 2))
    u[:, inp] = np.sin(2 * math.pi * f_hz * t)
    y, _ = stepped(cfg, u)
    yw, uw = y[n_settle:], u[n_settle:, inp]
    k = periods
    U = np.fft.rfft(uw)[k]
    return np.fft.rfft(yw, axis=0)[k] / U


@pytest.mark.parametrize("f_hz", [50, 400, 800, 850, 1000, 2500, 5000])
def test_sampled_plant_frequency_response_matches_continuous(f_hz):
    """Up to 5 kHz the stepped (ZOH) plant has the continuous model's response, but for the hold's
    half-sample delay on the dynamic part: within 0.5 dB and 2 degrees. The hold's droop and
    aliasing leave 0.47 dB on G_dv at 5 kHz (a quarter of the sample rate); below 2.5 kHz it is
    under 0.1 dB."""
    cfg = uncoupled("voltage")
    a = cfg.axis
    H = sine_gain(cfg, f_hz, settle_s=0.3 if f_hz in (800, 850) else 0.2)
    w = 2 * math.pi * f_hz
    delay = np.exp(-1j * w / RATE / 2)
    want_v = (a.G_y(1j * w) - a.d1) * delay + a.d1
    want_d = ((a.G_d(1j * w) - a.c1) * delay + a.c1) * 1e-6
    for got, want in ((H[0], want_v), (H[2], want_d)):
        assert abs(20 * math.log10(abs(got) / abs(want))) < (0.5 if f_hz > 2500 else 0.1)
        assert abs(math.degrees(np.angle(got / want))) < 2.0


def test_cross_coupling_negligible_off_resonance_significant_near_it_and_asymmetric():
    cfg = replace(InstrumentConfig.load("voltage"), hysteresis=None)
    for f in (50, 200, 500):
        Hx = sine_gain(cfg, f, inp=0, settle_s=0.2)
        Hy = sine_gain(cfg, f, inp=1, settle_s=0.2)
        for direct, cross in ((Hx[2], Hx[3]), (Hy[3], Hy[2]), (Hx[0], Hx[1]), (Hy[1], Hy[0])):
            assert 20 * math.log10(abs(cross) / abs(direct)) < -30.0
    f_res = cfg.axis.omega / (2 * math.pi)
    Hx = sine_gain(cfg, round(f_res), inp=0, settle_s=0.35)
    Hy = sine_gain(cfg, round(f_res), inp=1, settle_s=0.35)
    yx, xy = abs(Hx[3]) / abs(Hx[2]), abs(Hy[2]) / abs(Hy[3])
    # significant near the resonance
    assert 20 * math.log10(yx) > -20.0 and 20 * math.log10(xy) > -20.0
    assert abs(20 * math.log10(abs(Hx[3]) / abs(Hy[2]))) > 0.5  # G_yx != G_xy


def test_perturbation_is_an_added_mass_lower_resonance_slower_decay_same_dc_gains():
    """Figs. 9, 17: the added mass (m' = m / alpha^2, same stiffness and dashpot) moves the
    resonance by alpha and the decay rate c / 2m by alpha^2; the DC gains stay."""
    base = uncoupled("voltage")
    u = np.tile([1.0, 0.0], (8000, 1))
    y0, _ = stepped(base, u)
    y1, _ = stepped(replace(base, perturb=0.95), u)
    assert y1[-1, 0] == pytest.approx(y0[-1, 0], rel=1e-3)
    assert y1[-1, 2] == pytest.approx(y0[-1, 2], rel=1e-3)
    w0, s0 = impulse_modes(y0[:, 0], 1 / RATE)
    w1, s1 = impulse_modes(y1[:, 0], 1 / RATE)
    assert w1 / w0 == pytest.approx(0.95, rel=2e-3)
    assert s1 / s0 == pytest.approx(0.95**2, rel=0.01)


def test_saturation_is_counted_at_the_rails():
    cfg = InstrumentConfig.load("voltage")
    t = np.arange(2000) / RATE
    cmd = 250.0 * np.sin(2 * math.pi * 40 * t)
    _, ins = stepped(cfg, np.column_stack([cmd, np.zeros_like(cmd)]))
    assert ins.saturated_samples == int(np.sum(np.abs(cmd) > cfg.amp_rail_V))
    assert ins.saturated_samples > 0


def test_charge_compliance_voltage_limited_by_rails():
    cfg = replace(InstrumentConfig.load("charge"), hysteresis=None)
    t = np.arange(2000) / RATE
    q = 600.0 * np.sin(2 * math.pi * 40 * t)  # uC: q / C_p reaches 248 V
    ins = Instrument(cfg)
    v_load, y = [], []
    for qk in q:
        y.append(ins.step(qk, 0.0))
        v_load.append(ins.qamps[0].v_load)
    v_load = np.array(v_load)
    # the compliance voltage never passes the rails; every sample held at a rail is counted
    assert np.max(np.abs(v_load)) <= cfg.charge_rail_V
    assert ins.saturated_samples == int(np.sum(np.abs(v_load) == cfg.charge_rail_V)) > 0
    assert np.all(np.isfinite(y))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_inputs_are_rejected_and_never_propagated(bad):
    cfg = InstrumentConfig.load("voltage")
    good = np.column_stack([np.linspace(0, 5, 50), np.zeros(50)])
    y_ref, _ = stepped(cfg, np.vstack([good, good[-1:]]))  # the held last valid command
    y, ins = stepped(cfg, np.vstack([good, [[bad, 0.0]]]))
    assert ins.rejected_inputs == 1
    assert np.all(np.isfinite(y))
    assert np.array_equal(y, y_ref)
