"""Injected imperfections (instrument/injection.py), each on signals whose answer is known: the PSD
of injected noise, a delay of whole samples, the quantization step, the drifting resonance seen
through the identified resonance of short windows, lost measurements as lost messages."""

import dataclasses
import math

import numpy as np
import pytest

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.instrument import injection
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop.simulator import ClosedLoop, simulate
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


def with_inject(cfg, **kv):
    return dataclasses.replace(
        cfg, inject=injection.values_of({**cfg.inject, **{f"inject.{k}": v for k, v in kv.items()}})
    )


def drive(n, seed=0, amp=5.0):
    return np.random.default_rng(seed).standard_normal((n, 2)) * amp


def outputs(cfg, u, injectable=False):
    ins = Instrument(cfg, injectable=injectable)
    return np.array([ins.step(float(x), float(y)) for x, y in u]), ins


def test_every_injection_off_steps_bit_for_bit_as_none(voltage):
    """The plant node's instrument (injectable, every injection off) gives the same samples as the
    plain one: today's recordings stay as they are."""
    u = drive(3000)
    plain, _ = outputs(voltage, u)
    inj, ins = outputs(voltage, u, injectable=True)
    assert ins.injection is not None and not ins.injection.active
    assert np.array_equal(plain, inj)
    spec = ScanSpec(duration_s=0.05, y_amplitude=5.0)
    a, _ = simulate(voltage, spec, "stepped")
    b, _ = simulate(with_inject(voltage), spec, "stepped")
    assert np.array_equal(a.d, b.d) and np.array_equal(a.u, b.u)


def test_noise_of_a_density_gives_that_psd_in_d_x(voltage):
    """White noise of density 5e-11 m/sqrt(Hz) on a tube at rest: the Welch one-sided PSD of d_x is
    density^2 over the band, within 10 %; V_x- of its own density too."""
    from scipy.signal import welch

    density, v_density = 5e-11, 2e-5
    cfg = with_inject(voltage, noise_m_per_rtHz=density, noise_V_per_rtHz=v_density, seed=7)
    y, _ = outputs(cfg, np.zeros((1 << 16, 2)))
    for col, want in ((2, density), (3, density), (0, v_density)):
        f, p = welch(y[:, col], fs=cfg.rate_hz, nperseg=4096)
        band = (f > 100) & (f < 0.9 * cfg.rate_hz / 2)
        assert abs(np.mean(p[band]) / want**2 - 1) < 0.10, col
    # the x and y streams are independent
    assert abs(np.corrcoef(y[:, 2], y[:, 3])[0, 1]) < 0.02


def test_a_delay_of_k_samples_shifts_the_measurement_by_exactly_k(voltage):
    """Open loop (the drive does not depend on the measurement): every channel of the delayed run
    is the undelayed one k samples later, bit for bit, and 0 before."""
    spec = ScanSpec(duration_s=0.02, controller="off", y_amplitude=5.0)
    refs = make_references(voltage, spec)
    base = ClosedLoop(voltage, "off").run(refs.r)
    for k in (1, 2, 7):
        late = ClosedLoop(with_inject(voltage, delay_samples=k), "off").run(refs.r)
        assert np.array_equal(late[k:, 2:], base[:-k, 2:]), k
        assert np.all(late[:k, 2:] == 0.0)
        assert np.array_equal(late[:, :2], base[:, :2])


def test_quantization_gives_steps_of_the_stated_lsb(voltage):
    bits, span = 12, 2e-5
    lsb = span / 2**bits
    cfg = with_inject(voltage, quantization_bits=bits, sensor_range_m=span)
    u = np.column_stack([np.linspace(-150, 150, 4000), np.zeros(4000)])
    q, _ = outputs(cfg, u)
    exact, _ = outputs(voltage, u)
    d = q[:, 2]
    codes = d / lsb
    assert np.allclose(codes, np.round(codes), rtol=0, atol=1e-6)
    steps = np.unique(np.round(np.abs(np.diff(codes))))
    assert 1.0 in steps and len(np.unique(np.round(codes))) > 100
    inside = np.abs(exact[:, 2]) < span / 2
    assert np.max(np.abs(d[inside] - exact[inside, 2])) <= lsb / 2 * (1 + 1e-9)
    assert np.max(np.abs(d)) <= span / 2  # clipped to the range
    assert np.array_equal(q[:, :2], exact[:, :2])  # V is not quantized


def test_drift_gives_the_stated_alpha_in_the_identified_resonance_of_short_windows(voltage):
    """alpha(t) as a ramp from 1 to 0.95 over 1.6 s, held for each window of two multisine periods
    (alpha_update_samples one window): the resonance fitted (ident.fit, one mode) to the second
    period of each window is alpha(t) times the first window's, within 0.2 %."""
    from piezo_scanner.ident.fit import fit_axis
    from piezo_scanner.ident.frf import h1_periodic
    from piezo_scanner.instrument.sensors import UM

    P, windows = 4096, 4
    n = 2 * P * windows
    cfg = dataclasses.replace(voltage, coupling=type(voltage.coupling)())  # one mode an axis
    cfg = with_inject(
        cfg, alpha_drift=-0.05, alpha_drift_s=1.6, alpha_update_samples=2 * P, amp_gain_error=0.0
    )
    spec = ScanSpec(
        waveform="multisine",
        amplitude=1.0,
        band_low_hz=300,
        band_high_hz=2000,
        period_samples=P,
        duration_s=n / cfg.rate_hz,
        controller="off",
    )
    refs = make_references(cfg, spec)
    out = ClosedLoop(cfg, "off").run(refs.r)
    lines = spec.excitation(cfg.rate_hz).lines()
    inj = injection.Injection(cfg.inject, cfg.dt)
    omegas, alphas = [], []
    for j in range(windows):
        seg = slice(2 * P * j + P, 2 * P * (j + 1))
        frf = h1_periodic(
            refs.r[seg, :1], out[seg][:, [2, 4]] / [1.0, UM], cfg.rate_hz, P, 0, lines
        )
        fit = fit_axis(frf.w, frf.H[:, 0, 0], frf.H[:, 1, 0], cfg.dt)
        omegas.append(math.sqrt(fit.model.omega_sq))
        alphas.append(inj.alpha(2 * P * j))
    ratio = np.array(omegas) / omegas[0]
    want = np.array(alphas) / alphas[0]
    assert want[-1] < 0.97  # the drift is there to be seen
    assert np.max(np.abs(ratio / want - 1)) < 2e-3, (ratio, want)
    # alpha(t) itself: a ramp to 0.95 that stays; a sine of the same amplitude
    assert inj.alpha(int(1.6 * cfg.rate_hz)) == pytest.approx(0.95)
    assert inj.alpha(int(3.0 * cfg.rate_hz)) == pytest.approx(0.95)
    s = injection.Injection(
        {
            "inject.alpha_drift": 0.1,
            "inject.alpha_drift_shape": "sine",
            "inject.alpha_drift_s": 1.0,
        },
        cfg.dt,
        perturb=0.9,
    )
    assert s.alpha(int(0.25 * cfg.rate_hz)) == pytest.approx(0.9 * 1.1)


def test_lost_measurements_are_lost_messages_resent_without_changing_a_sample(voltage):
    """1 % lost: the plant sends each again (its retransmission), the samples are those of a run
    without losses, bit for bit; bursts lose runs of dropout_burst samples."""
    spec = ScanSpec(duration_s=0.25, y_amplitude=5.0)
    refs = make_references(voltage, spec)
    base = ClosedLoop(voltage).run(refs.r)
    loop = ClosedLoop(with_inject(voltage, dropout_rate=0.01, seed=3))
    assert np.array_equal(loop.run(refs.r), base)
    n, lost = len(refs.r), loop.plant.lost
    assert abs(len(lost) - 0.01 * n) < 4 * math.sqrt(0.01 * n)
    assert loop.plant.counters.retransmissions == len(lost)
    burst = ClosedLoop(with_inject(voltage, dropout_rate=0.02, dropout_burst=5, seed=3))
    assert np.array_equal(burst.run(refs.r), base)
    runs = np.split(np.array(burst.plant.lost), np.where(np.diff(burst.plant.lost) != 1)[0] + 1)
    assert runs and all(len(r) % 5 == 0 for r in runs)


def test_gain_error_offset_and_drift_act_as_stated(voltage):
    u = drive(2000)
    e, off, drift = 0.03, 2e-9, 4e-7
    plain, _ = outputs(voltage, u * (1 + e))
    got, _ = outputs(with_inject(voltage, amp_gain_error=e, offset_m=off, drift_m_per_s=drift), u)
    t = np.arange(len(u)) * voltage.dt
    assert np.array_equal(got[:, :2], plain[:, :2])
    assert np.allclose(got[:, 2] - plain[:, 2], off + drift * t, rtol=0, atol=1e-20)
    assert np.allclose(got[:, 3] - plain[:, 3], off + drift * t, rtol=0, atol=1e-20)


def test_coupling_scale_zero_is_the_uncoupled_tube_and_two_doubles_the_cross_term(voltage):
    u = np.column_stack([drive(4000)[:, 0], np.zeros(4000)])
    uncoupled, _ = outputs(dataclasses.replace(voltage, coupling=type(voltage.coupling)()), u)
    zero, _ = outputs(with_inject(voltage, coupling_scale=0.0), u)
    assert np.allclose(zero, uncoupled, rtol=0, atol=1e-9 * np.abs(uncoupled).max())
    # off resonance (a 50 Hz sine on x, after the start's ring-down) the cross terms are linear
    # in the coupling's terms: d_y doubles
    t = np.arange(8000) * voltage.dt
    s = np.column_stack([10 * np.sin(2 * np.pi * 50 * t), np.zeros_like(t)])
    one, _ = outputs(voltage, s)
    two, _ = outputs(with_inject(voltage, coupling_scale=2.0), s)
    ratio = np.std(two[4000:, 3]) / np.std(one[4000:, 3])  # d_y, driven through the coupling
    assert abs(ratio - 2.0) < 0.1, ratio


def test_a_value_set_while_the_loop_runs_acts_from_the_next_sample(voltage):
    ins = Instrument(voltage, injectable=True)
    a = [ins.step(1.0, 0.0) for _ in range(10)]
    ins.injection.set("inject.offset_m", 1e-9)
    b = ins.step(1.0, 0.0)
    ref = Instrument(voltage)
    r = [ref.step(1.0, 0.0) for _ in range(11)]
    assert a == r[:10] and b[2] == pytest.approx(r[10][2] + 1e-9, abs=1e-21)
    with pytest.raises(ConfigError, match="inject.seed"):
        ins.injection.set("inject.seed", 5)


@pytest.mark.parametrize(
    "text, name, accepted",
    [
        ("delay_samples=1000", "inject.delay_samples", "an integer in [0, 100]"),
        ("dropout_rate=0.9", "inject.dropout_rate", "a number in [0, 0.5]"),
        ("alpha_drift_shape=square", "inject.alpha_drift_shape", "ramp | sine"),
        ("noise_m_per_rtHz=abc", "inject.noise_m_per_rtHz", "a number in"),
        ("delay_samples=1.5", "inject.delay_samples", "an integer"),
        ("bogus=1", "inject.bogus", "one of seed,"),
        ("delay_samples", "inject", "KEY=VALUE"),
    ],
)
def test_bad_injection_values_are_one_line_naming_the_key_and_range(text, name, accepted):
    with pytest.raises(ConfigError) as exc:
        injection.parse_assignments(text)
    msg = str(exc.value)
    assert "\n" not in msg and f"parameter '{name}'" in msg and accepted in msg


def test_parse_assignments_reads_keys_with_or_without_prefix():
    got = injection.parse_assignments("delay_samples=2, inject.noise_m_per_rtHz=2e-11,")
    assert got == {"inject.delay_samples": 2, "inject.noise_m_per_rtHz": 2e-11}
    assert isinstance(got["inject.delay_samples"], int)


@pytest.mark.parametrize("drive", ["voltage", "charge"])
def test_the_retuned_tube_is_the_exact_zoh_model(drive):
    """The drifting tube's per-mode eigenvalue ZOH is tube_zoh's expm model to round-off."""
    from piezo_scanner.instrument.instrument import modal_zoh, tube_zoh
    from piezo_scanner.instrument.tube import TwoAxisTube

    cfg = InstrumentConfig.load(drive)
    for alpha in (0.8, 0.95, 1.0, 1.2):
        tube = TwoAxisTube(cfg.axis.with_added_mass(alpha), cfg.coupling)
        a, b = tube_zoh(cfg, tube), modal_zoh(cfg, tube)
        for x, y in ((a.A, b.A), (a.B, b.B)):
            assert np.max(np.abs(x - y)) < 1e-12 * np.max(np.abs(x)), alpha
