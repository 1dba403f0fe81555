"""The Prandtl-Ishlinskii hysteresis: the fast step against the plain play-operator definition, the smooth
density of the package's configs (Fig. 18 without corners), linearity below the smallest threshold, parameters."""
import math
from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.errors import ConfigError
from piezo_scanner.hysteresis import PlayHysteresis, bump_operators, hysteresis_from_params
from piezo_scanner.instrument import Instrument, InstrumentConfig
from piezo_scanner.simulator import ScanSpec, simulate

RATE = 20000.0
# the model of config/voltage.yaml before the smooth density: 8 operators, equal weights
OLD_THRESHOLDS_V = (37.0, 37.5, 38.0, 38.5, 41.0, 41.5, 42.0, 42.5)
OLD_WEIGHTS = (0.6, 0.6, 0.6, 0.6, -0.6, -0.6, -0.6, -0.6)


def reference_play(thresholds, weights, v):
    """The definition, written out: p_j <- min(max(p_j, v - r_j), v + r_j), H = sum_j w_j p_j, from rest."""
    p = [0.0] * len(thresholds)
    out = []
    for x in v:
        for j, r in enumerate(thresholds):
            p[j] = min(max(p[j], x - r), x + r)
        out.append(sum(w * pj for w, pj in zip(weights, p)))
    return np.array(out), p


def inputs(rng, kind, n):
    if kind == "noise":
        return rng.standard_normal(n) * 20.0
    if kind == "walk":
        return np.cumsum(rng.standard_normal(n)) * 2.0
    if kind == "decaying sine with noise":  # nested loops: the memory of the turning points is wiped out in turn
        t = np.arange(n)
        return 40.0 * np.sin(t / 50.0) * np.exp(-t / 2000.0) + 0.3 * rng.standard_normal(n)
    if kind == "quantized walk":  # repeated values and inputs that land on a threshold exactly
        return np.round(np.cumsum(rng.standard_normal(n)), 1)
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["noise", "walk", "decaying sine with noise", "quantized walk"])
def test_step_equals_the_play_operator_definition_to_round_off(kind):
    rng = np.random.default_rng(7)
    for trial in range(25):
        n = int(rng.integers(1, 45))
        r = rng.uniform(0.1, 30.0, n)
        if trial % 3 == 0:
            r = np.round(r) + 1.0  # equal thresholds
        w = rng.standard_normal(n)  # unsorted thresholds, weights of both signs
        v = inputs(rng, kind, 1500)
        h = PlayHysteresis(tuple(r), tuple(w))
        got = np.array([h.step(x) for x in v.tolist()])
        want, p = reference_play(r.tolist(), w.tolist(), v.tolist())
        scale = 1.0 + np.max(np.abs(want))
        assert np.max(np.abs(got - want)) <= 1e-12 * scale
        assert np.max(np.abs(np.array(h.state()) - p)) <= 1e-12 * (1.0 + np.max(np.abs(v)))


def test_run_is_repeated_step_and_reset_returns_to_rest():
    r, w = bump_operators(50, 37.0, 42.0, 2.5)
    v = inputs(np.random.default_rng(3), "decaying sine with noise", 4000) * 1.5
    a, b = PlayHysteresis(r, w), PlayHysteresis(r, w)
    ran = a.run(v)
    assert np.array_equal(ran, np.array([b.step(x) for x in v.tolist()]))
    a.reset()
    assert a.state() == [0.0] * 50
    assert np.array_equal(a.run(v), ran)


def test_bump_density_thresholds_weights_and_incremental_gain():
    n, r0, r1, g = 50, 37.0, 42.0, 2.5
    r, w = bump_operators(n, r0, r1, g)
    assert len(r) == len(w) == n
    assert r[0] == r0 and max(r) < r1
    assert np.allclose(np.diff(r), (r1 - r0) / n)
    assert math.fsum(w) == 0.0  # the incremental gain is back to exactly 1 above r1
    assert all(x > 0 for x in w[:n // 2]) and all(x < 0 for x in w[n // 2:])
    # first loading from rest: dv_eff/dv = 1 + W(v), W the half sine of peak g
    h = PlayHysteresis(r, w)
    v = np.linspace(0.0, 60.0, 60001)
    gain = 1.0 + np.diff(h.run(v)) / np.diff(v)
    mid = 0.5 * (v[1:] + v[:-1])
    W = np.where((mid > r0) & (mid < r1), g * np.sin(np.pi * (mid - r0) / (r1 - r0)), 0.0)
    assert np.max(np.abs(gain - 1.0 - W)) < 1.05 * max(abs(x) for x in w)  # a staircase of the operators' steps
    assert np.max(gain) == pytest.approx(1.0 + g, abs=0.01)
    assert np.all(np.abs(gain[mid > r1 + 0.01] - 1.0) < 1e-9)


@pytest.mark.parametrize("amplitude_V", [30.0, 36.9, 37.0])
def test_linear_up_to_the_smallest_threshold_exactly(amplitude_V):
    h = hysteresis_from_params(InstrumentConfig.load("voltage").params)
    v = amplitude_V * np.sin(np.linspace(0, 40 * math.pi, 20000)) * np.linspace(0.2, 1.0, 20000)
    assert min(h.thresholds_V) >= 37.0
    assert np.all(h.run(v) == 0.0)


@pytest.mark.parametrize("kw", [dict(waveform="sine"), dict(feedforward="closed-loop"),
                                dict(feedforward="closed-loop", perturb=0.95)])
def test_a_30_v_reference_under_pvpf_sees_no_hysteresis_at_all(kw):
    """Figs. 14-17: the electrode stays below the smallest threshold (37 V), so H is identically 0: the stepped
    run with hysteresis is the linear one, sample for sample."""
    cfg = InstrumentConfig.load("voltage", perturb=kw.pop("perturb", 1.0))
    spec = ScanSpec(amplitude=30.0, controller="pvpf", duration_s=0.3, **kw)
    with_h, _ = simulate(cfg, spec, "stepped")
    without, _ = simulate(replace(cfg, hysteresis=None), spec, "stepped")
    assert np.abs(with_h.u).max() < 37.0
    assert np.array_equal(with_h.d, without.d)


def max_slope_jump(u, d, grid_points=400):
    """The largest change of the slope of the rising branch of d(u) between neighbouring points of a grid over
    the central 98 % of the input range, in units of the loop's mean slope (ptp d / ptp u)."""
    rise = np.gradient(u) > 0
    lo, hi = u.min(), u.max()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    grid = np.linspace(mid - 0.98 * half, mid + 0.98 * half, grid_points)
    order = np.argsort(u[rise])
    branch = np.interp(grid, u[rise][order], d[rise][order])
    slope = np.diff(branch) / np.diff(grid) / (np.ptp(d) / np.ptp(u))
    return float(np.max(np.abs(np.diff(slope))))


# the electrode's amplitude under PVPF at a 32 V sine reference (Fig. 18): 39.1 V
LOOP_AMPLITUDE_V = 39.1


def package_model():
    return InstrumentConfig.load("voltage").hysteresis


def old_model():
    return PlayHysteresis(OLD_THRESHOLDS_V, OLD_WEIGHTS)


@pytest.mark.parametrize("model,smooth", [(package_model, True), (old_model, False)])
def test_the_loop_has_no_corner(model, smooth):
    """Fig. 18 shows a rounded loop. The slope of the rising branch of v + H[v] against v (a sine of the electrode
    amplitude at a 32 V reference) changes by little between neighbouring grid points (0.2 V apart): each of the
    50 operators adds at most 0.16 to it. The 8 equal operators of the old model made corners: jumps of 0.6."""
    h = model()
    v = LOOP_AMPLITUDE_V * np.sin(np.linspace(0, 4 * math.pi, 40001))
    y = v + h.run(v)
    jump = max_slope_jump(v[20000:], y[20000:])
    assert (jump < 0.25) == smooth, jump


@pytest.mark.parametrize("model,smooth", [(package_model, True), (old_model, False)])
def test_the_loop_of_d_x_against_the_drive_has_no_corner(model, smooth):
    """The same on the instrument: d_x against the drive, open loop, a quasi-static 5 Hz sine of 39.1 V on x.
    (At 40 Hz under PVPF the loop's phase lag and the ringing a corner excites mask the shape of the loop.)"""
    cfg = replace(InstrumentConfig.load("voltage"), hysteresis=model())
    ins = Instrument(cfg)
    P = int(RATE / 5.0)
    u = LOOP_AMPLITUDE_V * np.sin(2 * math.pi * 5.0 * np.arange(2 * P) / RATE)
    d = np.array([ins.step(x, 0.0)[2] for x in u.tolist()])
    jump = max_slope_jump(u[P:], d[P:])
    assert (jump < 0.4) == smooth, jump


def params(**kw):
    base = {"hysteresis.enabled": True, "hysteresis.form": "bump", "hysteresis.operators": 50,
            "hysteresis.threshold_min_V": 37.0, "hysteresis.threshold_max_V": 42.0, "hysteresis.peak_gain": 2.5}
    base.update({"hysteresis." + k: v for k, v in kw.items()})
    return base


def test_params_forms_and_defaults():
    assert hysteresis_from_params({"hysteresis.enabled": False}) is None
    h = hysteresis_from_params(params())
    assert (h.thresholds_V, h.weights) == bump_operators(50, 37.0, 42.0, 2.5)
    listed = hysteresis_from_params(params(form="list", thresholds_V=[37.0, 40.0], weights=[0.5, -0.5]))
    assert listed.thresholds_V == (37.0, 40.0) and listed.weights == (0.5, -0.5)
    # without form: the lists when given (files of the old form), the bump otherwise
    old = {"hysteresis.enabled": True, "hysteresis.thresholds_V": list(OLD_THRESHOLDS_V),
           "hysteresis.weights": list(OLD_WEIGHTS)}
    assert hysteresis_from_params(old).thresholds_V == OLD_THRESHOLDS_V
    no_form = params()
    del no_form["hysteresis.form"]
    assert hysteresis_from_params(no_form).thresholds_V == h.thresholds_V


@pytest.mark.parametrize("kw,name,accepted", [
    (dict(form="table"), "hysteresis.form", "bump | list"),
    (dict(operators=1), "hysteresis.operators", "[2, 500]"),
    (dict(operators=40.5), "hysteresis.operators", "an integer"),
    (dict(operators="40"), "hysteresis.operators", "an integer"),
    (dict(operators=None), "hysteresis.operators", "[2, 500]"),
    (dict(threshold_min_V=0.0), "hysteresis.threshold_min_V", "(0, 10000] V"),
    (dict(threshold_min_V=float("nan")), "hysteresis.threshold_min_V", "[0, 10000] V"),
    (dict(threshold_max_V=37.0), "hysteresis.threshold_max_V", "(37, 10000] V"),
    (dict(threshold_max_V=30.0), "hysteresis.threshold_max_V", "[37, 10000] V"),
    (dict(peak_gain=-1.0), "hysteresis.peak_gain", "[0, 100]"),
    (dict(peak_gain=True), "hysteresis.peak_gain", "[0, 100]"),
    (dict(form="list", thresholds_V=[37.0], weights=[1.0, 2.0]), "hysteresis.weights", "one weight per threshold"),
    (dict(form="list", thresholds_V=[37.0, -1.0], weights=[1.0, 2.0]), "hysteresis.thresholds_V", "> 0 V"),
    (dict(form="list", thresholds_V=[], weights=[]), "hysteresis.thresholds_V", "non-empty list"),
    (dict(form="list", weights=[1.0]), "hysteresis.thresholds_V", "non-empty list"),
])
def test_bad_params_name_the_parameter_and_the_accepted_range(kw, name, accepted):
    with pytest.raises(ConfigError) as e:
        hysteresis_from_params(params(**kw))
    assert e.value.name == name
    assert accepted in e.value.accepted


def test_node_parameters_declare_both_forms():
    """The nodes declare every hysteresis key: the bump's from config/voltage.yaml, and thresholds_V and weights
    (for form list), by default the bump's own operators."""
    from piezo_scanner.parameters import SPECS, node_defaults

    for node in ("plant_emulator", "pvpf_controller", "raster_generator"):
        d = node_defaults(node)
        for key in ("enabled", "form", "operators", "threshold_min_V", "threshold_max_V", "peak_gain",
                    "thresholds_V", "weights"):
            assert "hysteresis." + key in d and "hysteresis." + key in SPECS
        bump = hysteresis_from_params(d)
        listed = hysteresis_from_params({**d, "hysteresis.form": "list"})
        assert (bump.thresholds_V, bump.weights) == (listed.thresholds_V, listed.weights)
        assert bump.thresholds_V == InstrumentConfig.load("voltage").hysteresis.thresholds_V
    assert SPECS["hysteresis.operators"][1:3] == (2, 500)
