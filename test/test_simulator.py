"""Offline scans: corrugations, feed-forward, PVPF, hysteresis, and stepped = block to round-off."""

import math
from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.app.hysteresis_comparison import hysteresis_comparison
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import run_block, run_stepped, simulate
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

F0 = 40.0


@pytest.fixture(scope="module")
def voltage():
    return InstrumentConfig.load("voltage")


def scan(cfg, **kw):
    return simulate(cfg, ScanSpec(**kw))[1]


def test_open_loop_corrugations_come_from_harmonics_21_and_23(voltage):
    """Fig. 6: a 30 V / 40 Hz triangle in open loop. Its 21st (840 Hz) and 23rd (920 Hz) harmonics
    sit by the 849 Hz resonance; the gain of each relative to DC is |G_dv(j w_k)| / G_dv(0), here
    from the transfer function."""
    m = scan(voltage, amplitude=30.0, controller="off")
    a = voltage.axis
    for k in (21, 23):
        want = 20 * math.log10(abs(a.G_d(1j * 2 * math.pi * F0 * k)) / a.dc_gain_d())
        assert m["harmonics_db"][f"h{k}"] == pytest.approx(want, abs=1.5)
        assert m["harmonics_db"][f"h{k}"] > 10.0
    # the error is dominated by those harmonics: most of its energy lies at 21 and 23
    res, _ = simulate(voltage, ScanSpec(amplitude=30.0, controller="off"))
    P = int(voltage.rate_hz / F0)
    e = (res.d[:, 0] - res.desired_dx_m)[-3 * P :]
    E = np.abs(np.fft.rfft(e)) ** 2
    near = sum(E[3 * k] for k in (21, 23))
    assert near / E[1:].sum() > 0.6
    assert m["tracking"]["rms_central80_pct"] > 1.0


def test_open_loop_feedforward_removes_them_on_the_nominal_plant_only(voltage):
    """Figs. 8-9: the model-inverse input (7) gives a clean triangle; a 5 % lower resonance brings
    the corrugations back."""
    nominal = scan(voltage, controller="off", feedforward="open-loop")
    assert abs(nominal["harmonics_db"]["h21"]) < 1.5 and abs(nominal["harmonics_db"]["h23"]) < 1.5
    raw = scan(voltage, controller="off")
    assert nominal["tracking"]["rms_central80_pct"] < 0.1 * raw["tracking"]["rms_central80_pct"]
    perturbed = scan(replace(voltage, perturb=0.95), controller="off", feedforward="open-loop")
    assert (
        perturbed["tracking"]["rms_central80_pct"] > 10 * nominal["tracking"]["rms_central80_pct"]
    )
    assert max(abs(perturbed["harmonics_db"]["h21"]), abs(perturbed["harmonics_db"]["h23"])) > 6.0


@pytest.mark.parametrize("perturb", [1.0, 0.97, 0.95])
def test_pvpf_cuts_the_21st_harmonic(voltage, perturb):
    """Figs. 14, 15, 17. PVPF cuts the 21st harmonic's gain by at least 15 dB against the open loop
    of Fig. 6, and neither harmonic stays more than 10 dB above DC, with or without the added mass.
    The paper calls them 'not amplified'; the real figure is about +7 dB (README). Against the
    perturbed open loop the cut is 21 dB at -3 %, and 14.5 dB at -5 %, where the resonance has moved
    off the 21st harmonic (807 Hz against 840 Hz)."""
    cfg = replace(voltage, perturb=perturb)
    ol_nominal = scan(voltage, controller="off")
    ol = scan(cfg, controller="off")
    cl = scan(cfg, controller="pvpf")
    assert ol_nominal["harmonics_db"]["h21"] - cl["harmonics_db"]["h21"] >= 15.0
    assert ol["harmonics_db"]["h21"] - cl["harmonics_db"]["h21"] >= (
        15.0 if perturb >= 0.97 else 14.0
    )
    assert cl["harmonics_db"]["h21"] < 10.0 and cl["harmonics_db"]["h23"] < 10.0


@pytest.mark.parametrize("perturb", [1.0, 0.95])
def test_closed_loop_feedforward_tracks_and_is_robust(voltage, perturb):
    """Figs. 16-17: PVPF plus the closed-loop inverse (54) tracks the triangle within 0.1 % RMS, and
    with the mass added it still does, its 21st and 23rd harmonics within 1.5 dB of the desired ones
    (open-loop feed-forward is off by more than 6 dB there: test above)."""
    cfg = replace(voltage, perturb=perturb)
    cl = scan(cfg, controller="pvpf", feedforward="closed-loop")
    assert cl["tracking"]["rms_central80_pct"] < 0.1
    assert max(abs(cl["harmonics_db"]["h21"]), abs(cl["harmonics_db"]["h23"])) < 1.5


def test_hysteresis_voltage_against_charge_drive():
    """Figs. 18-19 and Section VI-A: at 32 V / 40 Hz (closed loop, sine) the voltage-driven loop is
    at least 5 times wider than the charge-driven one of the same displacement; below f_c the charge
    drive is voltage-dominant and the loop comes back."""
    out = hysteresis_comparison(
        InstrumentConfig.load("voltage"), InstrumentConfig.load("charge"), 32.0, 40.0, 0.5
    )
    assert out["charge"]["span_m"] == pytest.approx(out["voltage"]["span_m"], rel=0.01)
    wv, wq, wl = (
        out["voltage"]["width_pct"],
        out["charge"]["width_pct"],
        out["charge_below_fc"]["width_pct"],
    )
    assert wv >= 5 * wq
    assert 5.0 <= wv <= 20.0  # "of the order of 10 %"
    assert wl >= 3 * wq


def test_hysteresis_barely_shows_at_30_v_and_is_evident_at_32_v(voltage):
    """The hysteresis width compares d_x with the linear instrument's d_x for the same drive:
    exactly nothing at 30 V (below every play threshold) and for a linear tube at 32 V; a loop at 32
    V. The loop against the drive (Fig. 18's plot) also holds the linear phase lag, the same with
    and without hysteresis at 30 V."""
    lin = replace(voltage, hysteresis=None)
    m30, m30_lin = (
        scan(voltage, amplitude=30.0, waveform="sine"),
        scan(lin, amplitude=30.0, waveform="sine"),
    )
    m32, m32_lin = (
        scan(voltage, amplitude=32.0, waveform="sine"),
        scan(lin, amplitude=32.0, waveform="sine"),
    )
    assert m30["hysteresis_width_pct"] < 1e-9 and m30_lin["hysteresis_width_pct"] < 1e-9
    assert m32_lin["hysteresis_width_pct"] < 1e-9
    assert m32["hysteresis_width_pct"] > 5.0
    assert abs(m30["io_loop_width_pct"] - m30_lin["io_loop_width_pct"]) < 1e-9
    assert m30_lin["io_loop_width_pct"] > 1.0  # the phase lag of G_dv at 40 Hz under PVPF
    assert m32["io_loop_width_pct"] - m32_lin["io_loop_width_pct"] > 5.0


def test_feedforward_floor_is_the_truncated_fourier_series():
    """The shaped input (7) with the sampled model makes the linear loop give exactly the finite sum
    of the triangle's odd harmonics: the residual tracking error is the series' truncation, computed
    here from (8) alone, for the full sum below Nyquist and for a short one (``harmonics``)."""
    from piezo_scanner.core.config import load_params, resolve_config
    from piezo_scanner.scan.metrics import tracking

    params = load_params(resolve_config("voltage"))
    params["coupling.enabled"] = False
    cfg = InstrumentConfig.from_params(params)
    for harmonics in (0, 5, 40):
        res, m = simulate(
            cfg,
            ScanSpec(
                amplitude=30.0, controller="pvpf", feedforward="closed-loop", harmonics=harmonics
            ),
        )
        kmax = 2 * harmonics - 1 if harmonics else int(cfg.rate_hz / 2 / F0 - 1e-9)
        k = np.arange(1, kmax + 1, 2)
        a = 8 * np.where(((k - 1) // 2) % 2 == 0, 1.0, -1.0) / (np.pi**2 * k**2)
        partial = np.sin(2 * np.pi * F0 * np.outer(res.t, k)) @ a  # the finite sum, unit amplitude
        tri = (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * F0 * res.t))
        # whole periods after the settling time
        start = int(np.ceil(m["window"]["start_s"] * cfg.rate_hz))
        want = tracking(partial, tri, start)["rms_central80_pct"]
        got = tracking(res.d[:, 0], res.desired_dx_m, start)["rms_central80_pct"]
        assert got == pytest.approx(want, rel=1e-6), harmonics
        # the run's own figure starts at the settling time, with the last of the start transient in
        # it: within 1e-5 % of the range (0.2 pm here) of the truncation
        assert m["tracking"]["rms_central80_pct"] == pytest.approx(want, rel=1e-3, abs=1e-5), (
            harmonics
        )
    assert want > 0.0


@pytest.mark.parametrize(
    "config,kw",
    [
        ("voltage", dict(controller="pvpf", feedforward="closed-loop", y_amplitude=10.0)),
        ("voltage", dict(controller="off")),
        ("charge", dict(amplitude=60.0, controller="pvpf")),
        ("realistic", dict(controller="pvpf")),
    ],
)
def test_block_lti_equals_stepping_to_round_off(config, kw):
    cfg = replace(InstrumentConfig.load(config), hysteresis=None)
    spec = ScanSpec(duration_s=0.1, **kw)
    refs = make_references(cfg, spec)
    a, b = run_block(cfg, spec, refs), run_stepped(cfg, spec, refs)
    assert a is not None and a.method == "block"
    for name in ("u", "V", "d"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.max(np.abs(x - y)) <= 1e-9 * np.max(np.abs(y)), name


def test_auto_falls_back_to_stepping_when_nonlinear(voltage):
    res, m = simulate(voltage, ScanSpec(amplitude=32.0, waveform="sine"))
    assert m["method"] == "stepped"
    res, m = simulate(
        replace(voltage, hysteresis=None), ScanSpec(amplitude=250.0, controller="off")
    )
    assert m["method"] == "stepped" and m["saturated_samples"] > 0


@pytest.mark.parametrize(
    "kw,name",
    [
        (dict(amplitude=float("nan")), "amplitude"),
        (dict(frequency_hz=33.0), "frequency"),
        (dict(duration_s=0.001), "duration"),
        (dict(controller="off", feedforward="closed-loop"), "feedforward"),
        (dict(waveform="square"), "waveform"),
    ],
)
def test_bad_scan_parameters_are_named(voltage, kw, name):
    with pytest.raises(PiezoScannerError, match=f"'{name}'"):
        simulate(voltage, ScanSpec(**kw))


@pytest.mark.parametrize("frequency_hz", [40.0, 37.0])  # a period of 500 samples; of 540.54
def test_reference_blocks_are_the_whole_run_and_the_sum_of_sines(voltage, frequency_hz):
    """Any block of the reference is the same samples as the whole run, bit for bit (the graph's
    generator and the offline run agree), and both are the shaped triangle (7) computed directly
    at the samples' own times, to round-off: the phases reduced by whole periods change nothing
    but the rounding."""
    from piezo_scanner.scan.raster import shaped_triangle
    from piezo_scanner.scan.reference import ReferenceGenerator
    from piezo_scanner.scan.spec import ScanSpec

    spec = ScanSpec(
        duration_s=0.3, frequency_hz=frequency_hz, controller="pvpf", feedforward="closed-loop"
    )
    n = int(spec.duration_s * voltage.rate_hz)
    whole = ReferenceGenerator(voltage, spec).block(0, n)[0]
    gen = ReferenceGenerator(voltage, spec)
    for start, length in ((0, 1000), (4321, 777), (5999 - 5, 5)):
        assert np.array_equal(gen.block(start, length)[0], whole[start : start + length])
    g = ReferenceGenerator(voltage, spec)
    direct = shaped_triangle(
        np.arange(n) / voltage.rate_hz,
        spec.amplitude,
        frequency_hz,
        g.model,
        g.dc,
        voltage.rate_hz / 2.0,
        spec.harmonics,
    )
    assert np.max(np.abs(whole - direct)) < 1e-9 * np.max(np.abs(direct))
