"""System identification: excitation, H1 FRFs, fits (Tables I and II), closed-loop G_dx for the
shaping (eq. 54).

The references are computed independently of the estimator: the exact ZOH frequency response of
the emulator's tube state space, and the closed-loop poles of the sampled interconnection.
"""

import json
import os

import numpy as np
import pytest

from piezo_scanner.core.closed_loop import interconnect
from piezo_scanner.core.config import load_params
from piezo_scanner.core.controller import design_for
from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.ident.fit import fit_rational_z
from piezo_scanner.ident.frf import h1_periodic
from piezo_scanner.ident.identify import estimate, experiment_from_arrays, identify, load_experiment
from piezo_scanner.instrument.instrument import InstrumentConfig, tube_zoh
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.excitation import Excitation
from piezo_scanner.scan.spec import ScanSpec

SWEEP_BAG = "bags/open_loop_sweep.mcap"
KEYS = ("k1", "two_zeta_omega", "omega_sq", "d1", "c1", "c2", "c3")


def _errors_pct(model, truth):
    return {k: 100 * (getattr(model, k) / getattr(truth, k) - 1) for k in KEYS}


def _cfg(name, **extra):
    p = load_params(f"config/{name}.yaml")
    p.update(extra)
    return InstrumentConfig.from_params(p)


def _sweep_run(
    cfg, periods, P=8192, controller="off", waveform="sweep", excite="x", amplitude=10.0
):
    spec = ScanSpec(
        waveform=waveform,
        amplitude=amplitude,
        controller=controller,
        excite=excite,
        duration_s=P * periods / cfg.rate_hz,
        period_samples=P,
    )
    res, _ = simulate(cfg, spec)
    return experiment_from_arrays(res.r, res.V, res.d, cfg, spec)


def test_excitations_are_periodic_and_cover_the_band():
    for kind in ("sweep", "multisine"):
        ex = Excitation(kind, 2.0, 100.0, 5000.0, 4096, "x", 20000.0)
        ex.check()
        x, y = ex.block(0, 3 * 4096)
        assert np.array_equal(x[:4096], x[4096:8192]) and not y.any()
        assert 0.999 * 2.0 < np.max(np.abs(x)) <= 2.0 * (1 + 1e-12)  # the peak drive asked for
        X = np.abs(np.fft.rfft(x[:4096]))
        k = ex.lines()
        assert ex.line_spacing_hz * k[0] >= 100.0 and ex.line_spacing_hz * k[-1] <= 5000.0
        assert X[k].min() > 0.01 * X[k].max()  # every line of the band carries power
    zipped = Excitation("multisine", 1.0, 100.0, 5000.0, 4096, "xy", 20000.0).period()
    Z = np.fft.rfft(zipped, axis=0)
    lx = Excitation("multisine", 1.0, 100.0, 5000.0, 4096, "xy", 20000.0).lines_of(0)
    assert np.abs(Z[lx, 1]).max() < 1e-9 * np.abs(Z[lx, 0]).min()  # x lines carry no y


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(band_high_hz=12000.0), "band_high_hz"),
        (dict(kind="sweep", excite="xy"), "excite"),
        (dict(period_samples=10), "period_samples"),
        (dict(band_low_hz=0.5), "band_low_hz"),
    ],
)
def test_bad_excitation_names_the_parameter(kw, name):
    base = dict(
        kind="multisine",
        amplitude=1.0,
        band_low_hz=100.0,
        band_high_hz=5000.0,
        period_samples=4096,
        excite="x",
        rate_hz=20000.0,
    )
    base.update(kw)
    with pytest.raises(PiezoScannerError, match=f"parameter '{name}'"):
        Excitation(**base).check()


def test_sweep_spec_refuses_a_ramp_and_shaping():
    with pytest.raises(PiezoScannerError, match="y_amplitude"):
        ScanSpec(waveform="sweep", y_amplitude=5.0, amplitude=1.0).check(20000.0, 200.0)
    with pytest.raises(PiezoScannerError, match="feedforward"):
        ScanSpec(waveform="sweep", feedforward="closed-loop", amplitude=1.0).check(20000.0, 200.0)


def test_h1_of_zippered_multisine_is_the_exact_sampled_tube():
    """All four terms (x/y in, x/y out) from one run, against the ZOH tube's own frequency
    response."""
    cfg = _cfg("voltage")
    exp = _sweep_run(cfg, 5, P=4096, waveform="multisine", excite="xy", amplitude=2.0)
    frf = estimate(
        exp, settle_s=0.4
    )  # 12 time constants of the open-loop resonance: 3 records left
    ref = tube_zoh(cfg).freqresp(frf.w)  # outputs V_x-, V_y-, d_x (um), d_y (um); inputs x+, y+
    for i in (0, 1):
        for o in range(4):
            f, h, coh = frf.term(o, i)
            on = np.isin(frf.f_hz, f)
            exact = ref[on, o, i]
            direct = ref[on, 2 * (o // 2) + i, i]  # the direct term of the same subsystem (V or d)
            # what is left of the start transient, against the direct response of the line
            assert np.max(np.abs(h - exact) / np.abs(direct)) < 1e-4, (o, i)
            assert coh.min() > 0.9999, (o, i)
    # each input is measured on its own lines only
    assert np.isfinite(frf.H[:, 0, 0]).sum() == pytest.approx(len(frf.f_hz) / 2, abs=1)


def test_identify_from_the_sweep_bag_recovers_table_I_within_2pct():
    exp = load_experiment(SWEEP_BAG)
    assert not exp.closed_loop and exp.scan["scan.waveform"] == "sweep"
    truth = InstrumentConfig.load("config/voltage.yaml").axis  # what the bag was recorded with
    ident = identify(exp)
    assert ident.frf.warnings == []
    fit = ident.fits["x"]
    for k, e in _errors_pct(fit.model, truth).items():
        assert abs(e) < 2.0, (k, e)
    assert fit.split == pytest.approx(
        load_params("config/voltage.yaml")["coupling.mode_split"], rel=0.02
    )
    # one second-order mode (the paper's fit) reads the x/y mode split as extra damping
    paper = ident.paper_fits["x"]
    assert paper.model.two_zeta_omega > truth.two_zeta_omega
    for k in ("k1", "omega_sq", "d1", "c1", "c3"):
        assert abs(_errors_pct(paper.model, truth)[k]) < 2.0, k
    # cross-coupling: negligible off resonance (>= 30 dB below), significant near it
    c = ident.cross["x"]
    assert c["d"]["max_below_500Hz_db"] < -30 and c["V"]["max_below_500Hz_db"] < -30
    assert c["d"]["at_resonance_db"] > -20


def test_the_sweep_bag_holds_what_the_offline_simulator_gives():
    """The stored bag against the offline simulator on this machine. The bag was made on another
    machine: numpy's vectorised sin (the sweep) rounds differently on another CPU's SIMD units
    (AVX-512 against AVX2), by ~1e-12 of the signal, so the two agree to 1e-9 of each signal's
    peak, not bit for bit (bit for bit is checked where the graph and the simulator run on one
    machine: test_graph.py, test_processes.py)."""
    exp = load_experiment(SWEEP_BAG, whole=True)
    spec = ScanSpec(
        waveform="sweep",
        amplitude=float(exp.scan["scan.amplitude"]),
        controller="off",
        duration_s=len(exp.r) / exp.cfg.rate_hz,
        period_samples=int(exp.scan["scan.period_samples"]),
    )
    off, _ = simulate(InstrumentConfig.load("config/voltage.yaml"), spec, "stepped")
    for got, want in ((exp.r, off.r), (exp.V, off.V), (exp.d_m, off.d)):
        assert got.shape == want.shape
        peak = np.max(np.abs(want))
        assert peak > 0 and np.max(np.abs(got - want)) <= 1e-9 * peak


@pytest.mark.parametrize("config", ["realistic", "charge_realistic"])
def test_identification_with_sensor_noise_stays_within_5pct(config):
    cfg = _cfg(config)
    assert cfg.sensor_noise_m_per_rtHz > 0 and cfg.sensor_bandwidth_hz > 0
    ident = identify(_sweep_run(cfg, 4))
    fit = ident.fits["x"]
    assert fit.quality["G_d"]["mean_coherence"] < 0.9999  # the noise is there
    for k, e in _errors_pct(fit.model, cfg.axis).items():
        assert abs(e) < 5.0, (k, e)


def test_charge_drive_identifies_table_II_on_both_axes_and_the_asymmetric_coupling():
    cfg = _cfg("charge")
    ident = identify(_sweep_run(cfg, 3, P=8192, waveform="multisine", excite="xy"))
    for axis in ("x", "y"):
        for k, e in _errors_pct(ident.fits[axis].model, cfg.axis).items():
            assert abs(e) < 2.0, (axis, k, e)
    # G_yx != G_xy near the resonance (Figs. 22-23), both small below 500 Hz
    assert (
        abs(ident.cross["x"]["d"]["at_resonance_db"] - ident.cross["y"]["d"]["at_resonance_db"])
        > 1.0
    )
    assert max(ident.cross[a]["d"]["max_below_500Hz_db"] for a in ("x", "y")) < -30


def test_closed_loop_fit_has_the_poles_of_the_sampled_interconnection():
    """Uncoupled tube: r -> d_x is exactly fourth order; its poles come from plant (ZOH) and PVPF
    (ZOH)."""
    cfg = _cfg("voltage", **{"coupling.enabled": False})
    exp = _sweep_run(cfg, 3, P=4096, controller="pvpf")
    frf = estimate(exp)
    f, h, coh = frf.term(2, 0)
    model = fit_rational_z(2 * np.pi * f, h, cfg.dt, 4, coh)
    des = design_for(cfg.axis, "pvpf", 2000.0)
    loop = interconnect(zoh(cfg.axis.state_space(), cfg.dt), zoh(des.state_space(), cfg.dt))
    expected = np.sort_complex(loop.poles())
    got = np.sort_complex(model.poles())
    assert np.max(np.abs(got - expected)) < 1e-6
    assert model.quality["stable"]


def _fitted_scan(tmp_path, cfg, periods, P, duration_s):
    """A closed-loop sweep identified, its G_dx saved as JSON, and a scan shaped with it (eq.
    54)."""
    ident = identify(_sweep_run(cfg, periods, P=P, controller="pvpf"))
    path = tmp_path / "cl.json"
    path.write_text(json.dumps(ident.as_dict()))
    return ScanSpec(
        duration_s=duration_s,
        controller="pvpf",
        feedforward="closed-loop",
        ff_model="fitted",
        ff_fit_file=str(path),
    )


def test_feedforward_with_the_fitted_closed_loop_model_tracks(tmp_path):
    """Eq. (54) with G_dx fitted to closed-loop data (coupled tube): RMS error below 0.1 % of the
    range."""
    cfg = _cfg("voltage")
    spec = _fitted_scan(tmp_path, cfg, 3, 8192, 0.25)
    _, m = simulate(cfg, spec)
    assert m["tracking"]["rms_central80_pct"] < 0.1
    spec_bad = ScanSpec(
        duration_s=0.25,
        controller="pvpf",
        feedforward="closed-loop",
        ff_model="fitted",
        ff_fit_file=str(tmp_path / "missing.json"),
    )
    with pytest.raises(PiezoScannerError, match="ff_fit_file"):
        simulate(cfg, spec_bad)


def test_a_record_shorter_than_the_settling_time_is_flagged():
    """Open loop settles in 5 x 33 ms: three periods of 1024 samples (154 ms) cannot hold it and
    a record."""
    ident = identify(_sweep_run(_cfg("voltage"), 3, P=1024))
    assert ident.frf.warnings and "transient" in ident.frf.warnings[0]
    assert ident.as_dict()["warnings"] == ident.frf.warnings


def test_h1_needs_a_whole_period_after_settling():
    with pytest.raises(PiezoScannerError, match="settle"):
        h1_periodic(np.zeros((100, 1)), np.zeros((100, 1)), 20000.0, 64, 90)


def test_identify_cli_json(tmp_path, capsys):
    from piezo_scanner.app.cli import main

    out = tmp_path / "fit.json"
    assert (
        main(
            [
                "identify",
                SWEEP_BAG,
                "--json",
                "--save",
                str(out),
                "--plot",
                str(tmp_path / "frf.png"),
                "--frf",
                str(tmp_path / "frf.npz"),
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(doc["G_vv"]) == {"k1", "two_zeta_omega", "omega_sq", "d1"} and set(doc["G_dv"]) == {
        "c1",
        "c2",
        "c3",
    }
    assert doc["fit_quality"]["G_v"]["nrmse_pct"] < 1.0
    assert json.loads(out.read_text())["G_vv"] == doc["G_vv"]
    assert os.path.getsize(tmp_path / "frf.png") > 10000
    data = np.load(tmp_path / "frf.npz")
    assert (
        data["H"].shape == (len(data["f_hz"]), 4, 2) and np.isnan(data["H"][:, :, 1]).all()
    )  # only x excited


def test_graph_shapes_with_the_fitted_model_as_offline(tmp_path):
    """The raster generator node takes scan.ff_model 'fitted': the graph gives the offline
    samples."""
    from piezo_scanner.ros.composed import run_composed

    cfg = _cfg("voltage")
    spec = _fitted_scan(tmp_path, cfg, 2, 4096, 0.05)
    run = run_composed("config/voltage.yaml", spec, progress=False, log_level="warn")
    off, _ = simulate(cfg, spec, "stepped")
    assert np.array_equal(run.result.u, off.u) and np.array_equal(run.result.d, off.d)


def _simulated_recording(path, duration_s: float) -> str:
    """An open-loop zippered multisine on both axes recorded by `simulate --out` (the voltage
    config, periods of 4096 samples)."""
    from common import simulate_out

    args = ["--config", "config/voltage.yaml", "--controller", "off", "--waveform", "multisine"]
    args += ["--excite", "xy", "--amplitude", "2", "--period-samples", "4096"]
    return simulate_out(path, *args, "--duration", str(duration_s))


@pytest.fixture(scope="module")
def multisine_recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("ms")
    return {s: _simulated_recording(d / f"ms{s}.mcap", s) for s in (4, 12)}


def test_identify_reads_a_recording_chunk_by_chunk_with_the_figures_of_the_whole_read(
    multisine_recordings,
):
    """load_experiment hands the samples on as the chunked reader joins them (several chunks of a
    recording longer than the reader's window), and the H1 is summed period by period: the FRF of
    the recording read whole into arrays, to rounding (the sums' order), and the same fits."""
    path = multisine_recordings[12]
    streamed, whole = load_experiment(path), load_experiment(path, whole=True)
    assert streamed.r is None and streamed.n == whole.n == 240_000
    got = []
    streamed.feed(lambda u, y: got.append((u.copy(), y.copy())))
    assert len(got) > 3  # handed on a chunk at a time
    u = np.concatenate([g[0] for g in got])
    y = np.concatenate([g[1] for g in got])
    assert np.array_equal(u, whole.r)
    assert np.array_equal(y, np.column_stack([whole.V, whole.d_m / 1e-6]))
    a, b = estimate(streamed), estimate(whole)
    assert a.records == b.records and a.records >= 240_000 // 4096 - 3  # (after the settling)
    ok = np.isfinite(b.H)
    assert np.array_equal(ok, np.isfinite(a.H))
    assert np.max(np.abs(a.H[ok] - b.H[ok]) / np.abs(b.H[ok])) < 1e-12
    assert np.nanmax(np.abs(a.coherence - b.coherence)) < 1e-12
    fa, fb = identify(streamed).as_dict(), identify(whole).as_dict()
    for key in ("G_vv", "G_dv"):
        for k, v in fb[key].items():
            assert fa[key][k] == pytest.approx(v, rel=1e-9), (key, k)


def test_identify_of_a_recording_holds_nothing_per_sample(multisine_recordings):
    """The peak memory of the H1 of a recording read chunk by chunk does not grow with it: under a
    byte a sample between a 4 s and a 12 s recording (160,000 more samples), where the read into
    arrays takes more than 100."""
    from common import traced

    def h1(path, whole=False):
        return estimate(load_experiment(path, whole=whole))

    h1(multisine_recordings[4])  # (imports and caches)
    _, p1, _ = traced(lambda: h1(multisine_recordings[4]))
    _, p2, _ = traced(lambda: h1(multisine_recordings[12]))
    _, w1, _ = traced(lambda: h1(multisine_recordings[4], True))
    _, w2, _ = traced(lambda: h1(multisine_recordings[12], True))
    extra = 160_000
    assert (p2 - p1) / extra < 1.0, (p1, p2)
    assert (w2 - w1) / extra > 100.0, (w1, w2)  # (the measure sees what the whole read holds)


def test_identify_of_a_cut_recording_says_it_is_cut(multisine_recordings, tmp_path):
    """`simulate --out` writes the instrument parameters at the end: a copy cut in half is refused
    in one line that says why they are missing, by both reads."""
    path = multisine_recordings[4]
    cut = tmp_path / "cut.mcap"
    with open(path, "rb") as fh:
        cut.write_bytes(fh.read(os.path.getsize(path) // 2))
    for whole in (False, True):
        with pytest.raises(PiezoScannerError) as e:
            load_experiment(str(cut), whole=whole)
        text = str(e.value)
        assert "holds no instrument parameters: it is cut short" in text and "\n" not in text


def test_identify_of_a_tampered_recording_names_the_damaged_chunk(multisine_recordings, tmp_path):
    """One byte flipped in the middle of a recording: refused in one line that says which samples
    it misses and which chunk was skipped, by both reads."""
    data = bytearray(open(multisine_recordings[4], "rb").read())
    data[len(data) // 3] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    for whole in (False, True):
        with pytest.raises(PiezoScannerError) as e:
            load_experiment(str(bad), whole=whole)
        text = str(e.value)
        assert "samples (gaps): an FRF needs every sample; the chunk at byte " in text, text
        assert "is skipped" in text and "\n" not in text
