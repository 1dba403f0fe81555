"""The hysteresis models. The Preisach model of the package's configs: its step against a
brute-force grid of relays, linearity below the smallest switch-up voltage, a loop with bent flanks
(a lens, Fig. 18) and without corner, no branch crossing up to the rails, the widths of Figs. 18-19.
The Prandtl-Ishlinskii model (forms bump and list): the fast step against the plain play-operator
definition, the smooth density. Parameters of both."""

import math
import pickle
from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.app.hysteresis_comparison import hysteresis_comparison
from piezo_scanner.core.errors import ConfigError
from piezo_scanner.instrument.hysteresis import (
    LENS_RANGE,
    PlayHysteresis,
    PreisachHysteresis,
    bump_operators,
    hysteresis_from_params,
)
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.spec import ScanSpec

RATE = 20000.0
# the model of config/voltage.yaml before the smooth density: 8 operators, equal weights
OLD_THRESHOLDS_V = (37.0, 37.5, 38.0, 38.5, 41.0, 41.5, 42.0, 42.5)
OLD_WEIGHTS = (0.6, 0.6, 0.6, 0.6, -0.6, -0.6, -0.6, -0.6)


def reference_play(thresholds, weights, v):
    """The definition, written out: p_j <- min(max(p_j, v - r_j), v + r_j), H = sum_j w_j p_j,
    from rest."""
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
    if (
        kind == "decaying sine with noise"
    ):  # nested loops: the memory of the turning points is wiped out in turn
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
    assert all(x > 0 for x in w[: n // 2]) and all(x < 0 for x in w[n // 2 :])
    # first loading from rest: dv_eff/dv = 1 + W(v), W the half sine of peak g
    h = PlayHysteresis(r, w)
    v = np.linspace(0.0, 60.0, 60001)
    gain = 1.0 + np.diff(h.run(v)) / np.diff(v)
    mid = 0.5 * (v[1:] + v[:-1])
    W = np.where((mid > r0) & (mid < r1), g * np.sin(np.pi * (mid - r0) / (r1 - r0)), 0.0)
    # a staircase of the operators' steps
    assert np.max(np.abs(gain - 1.0 - W)) < 1.05 * max(abs(x) for x in w)
    assert np.max(gain) == pytest.approx(1.0 + g, abs=0.01)
    assert np.all(np.abs(gain[mid > r1 + 0.01] - 1.0) < 1e-9)


@pytest.mark.parametrize("amplitude_V", [30.0, 36.9, 37.0])
def test_linear_up_to_the_smallest_threshold_exactly(amplitude_V):
    h = hysteresis_from_params(InstrumentConfig.load("voltage").params)
    v = amplitude_V * np.sin(np.linspace(0, 40 * math.pi, 20000)) * np.linspace(0.2, 1.0, 20000)
    assert isinstance(h, PreisachHysteresis)
    assert h.linear_below_V == 37.0  # what the offline simulator's block path checks
    assert np.all(h.run(v) == 0.0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(waveform="sine"),
        dict(feedforward="closed-loop"),
        dict(feedforward="closed-loop", perturb=0.95),
    ],
)
def test_a_30_v_reference_under_pvpf_sees_no_hysteresis_at_all(kw):
    """Figs. 14-17: the electrode stays below the smallest threshold (37 V), so H is identically 0:
    the stepped run with hysteresis is the linear one, sample for sample."""
    cfg = InstrumentConfig.load("voltage", perturb=kw.pop("perturb", 1.0))
    spec = ScanSpec(amplitude=30.0, controller="pvpf", duration_s=0.3, **kw)
    with_h, _ = simulate(cfg, spec, "stepped")
    without, _ = simulate(replace(cfg, hysteresis=None), spec, "stepped")
    assert np.abs(with_h.u).max() < 37.0
    assert np.array_equal(with_h.d, without.d)


def max_slope_jump(u, d, grid_points=400):
    """The largest change of the slope of the rising branch of d(u) between neighbouring points of a
    grid over the central 98 % of the input range, in units of the loop's mean slope (ptp d / ptp
    u)."""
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


def bump_model():
    return PlayHysteresis(*bump_operators(50, 37.0, 42.0, 2.5))


def quasi_static_loop(h, amplitude_V, points=40001):
    """v + H[v] over the second of two periods of a sine of amplitude_V (the first leaves the
    rest state)."""
    v = amplitude_V * np.sin(np.linspace(0, 4 * math.pi, 2 * points - 1))
    y = v + h.run(v)
    return v[points - 1 :], y[points - 1 :]


@pytest.mark.parametrize(
    "model,smooth", [(package_model, True), (bump_model, True), (old_model, False)]
)
def test_the_loop_has_no_corner(model, smooth):
    """Fig. 18 shows a rounded loop. The slope of the rising branch of v + H[v] against v (a sine of
    the electrode amplitude at a 32 V reference) changes by little between neighbouring grid points
    0.05 V apart. The 8 equal operators of the old model made corners: jumps of 0.4 to 0.6, whatever
    the spacing. The Preisach model bends steeply above 37 V, where the relays switch up (0.32 on a
    grid 0.2 V apart), but without a corner: its jumps shrink with the spacing (by 4 from 0.2 V to
    0.05 V), a corner's do not."""
    h = model()
    v, y = quasi_static_loop(h, LOOP_AMPLITUDE_V, 100001)
    jump, coarse = max_slope_jump(v, y, 1600), max_slope_jump(v, y, 400)
    assert (jump < 0.25) == smooth, jump
    if model is not bump_model:  # the 50 operators' own steps (0.14) are small corners
        assert (jump < 0.5 * coarse) == smooth, (jump, coarse)


@pytest.mark.parametrize(
    "model,smooth", [(package_model, True), (bump_model, True), (old_model, False)]
)
def test_the_loop_of_d_x_against_the_drive_has_no_corner(model, smooth):
    """The same on the instrument: d_x against the drive, open loop, a quasi-static 5 Hz sine of
    39.1 V on x, on a grid 0.1 V apart. (At 40 Hz under PVPF the loop's phase lag and the ringing a
    corner excites mask the shape of the loop.)"""
    cfg = replace(InstrumentConfig.load("voltage"), hysteresis=model())
    ins = Instrument(cfg)
    P = int(RATE / 5.0)
    u = LOOP_AMPLITUDE_V * np.sin(2 * math.pi * 5.0 * np.arange(2 * P) / RATE)
    d = np.array([ins.step(x, 0.0)[2] for x in u.tolist()])
    jump = max_slope_jump(u[P:], d[P:], 800)
    assert (jump < 0.4) == smooth, jump


def falling_slope_spread_pct(v, y):
    """How much the slope of the falling branch of y(v) varies over the middle 50 % of the input
    range: (largest - smallest) / mean, %, on a grid 0.4 V apart."""
    fall = np.gradient(v) < 0
    order = np.argsort(v[fall])
    half = 0.5 * np.max(np.abs(v))
    grid = np.linspace(-half, half, 101)
    branch = np.interp(grid, v[fall][order], y[fall][order])
    slope = np.diff(branch) / np.diff(grid)
    return float(100.0 * (slope.max() - slope.min()) / slope.mean())


@pytest.mark.parametrize("model,lens", [(package_model, True), (bump_model, False)])
def test_the_loop_is_a_lens_its_flanks_bend_all_along(model, lens):
    """Fig. 18: the flanks of a piezo's loop are curved. Under the Preisach model the relays that
    switched up near the top (37 to 39 V) switch down anywhere on the way down, the wide ones (low
    beta) more: the slope of the falling branch changes all along its middle half (7 %). A PI model
    whose thresholds are all above the middle half's range cannot: there its operators are frozen
    and the flank is a straight line."""
    v, y = quasi_static_loop(model(), LOOP_AMPLITUDE_V)
    spread = falling_slope_spread_pct(v, y)
    assert (spread > 3.0) == lens, spread
    if not lens:
        assert spread < 1e-6


@pytest.mark.parametrize("amplitude_V", [37.5, 39.1, 42.0, 45.0, 60.0, 84.0, 100.0, 150.0, 200.0])
def test_no_branch_crossing_up_to_the_rails(amplitude_V):
    """With a nonnegative density the rising branch never runs above the falling one and the
    incremental gain dv_eff/dv never drops below 1, at any amplitude up to the rails (200 V); the
    loop's gap is the density's mass in a rectangle of the Preisach plane. (The PI model's negative
    weights invert its loop above 84 V: next.)"""
    h = package_model()
    v, y = quasi_static_loop(h, amplitude_V, 20001)
    lo, hi = v.min(), v.max()
    grid = np.linspace(0.999 * lo, 0.999 * hi, 2000)
    du = np.gradient(v)
    rise, fall = du > 0, du < 0
    ir, jf = np.argsort(v[rise]), np.argsort(v[fall])
    gap = np.interp(grid, v[fall][jf], y[fall][jf]) - np.interp(grid, v[rise][ir], y[rise][ir])
    assert gap.min() >= -1e-9 * amplitude_V
    assert gap.max() > 0.1  # a loop, V
    H = y - v
    # H moves with the input, never against it
    assert np.all(np.diff(H) * np.sign(np.diff(v)) >= -1e-12)


def test_the_pi_bump_inverts_its_loop_at_large_amplitude():
    """The check above sees the known flaw of the PI bump: above 2 threshold_max_V = 84 V its rising
    branch runs above the falling one."""
    v, y = quasi_static_loop(bump_model(), 100.0, 20001)
    rise = np.gradient(v) > 0
    order = np.argsort(v[rise])
    fall = ~rise
    jf = np.argsort(v[fall])
    grid = np.linspace(-90.0, 90.0, 500)
    gap = np.interp(grid, v[fall][jf], y[fall][jf]) - np.interp(
        grid, v[rise][order], y[rise][order]
    )
    assert gap.min() < -1.0


def test_h_is_bounded_by_the_density_mass():
    h = package_model()
    rng = np.random.default_rng(5)
    v = np.clip(np.cumsum(rng.standard_normal(20000)) * 6.0, -200.0, 200.0)
    H = h.run(v)
    assert np.max(np.abs(H)) <= h.max_abs_H_V * (1 + 1e-12)
    assert h.run(np.array([200.0, -200.0])).tolist() == pytest.approx(
        [h.max_abs_H_V, -h.max_abs_H_V], rel=1e-12
    )
    # the bound the instrument's limits take (piezo_scanner.loop.limits.limits_for)
    assert h.h_bound_V(200.0) >= h.max_abs_H_V * (1 - 1e-12)
    pi = bump_model()
    H = pi.run(v)
    assert np.max(np.abs(H)) <= pi.h_bound_V(200.0)


def mu_first_strip(alpha, beta, v0, v1, g, k):
    """The density of the first strip, as the PreisachHysteresis docstring gives it (alpha in (v0,
    v1], beta in [-alpha, alpha]); the second strip is its mirror image."""
    x = (alpha - v0) / (v1 - v0)
    return 4.0 * g * x * (1.0 - x) * (k + 1) / (v1 * 2.0 ** (k + 1)) * (1.0 - beta / v1) ** k


def reference_relays(v0, v1, g, k, v):
    """The Preisach model by brute force: the plane is cut along every input value (and +-v0, +-v1)
    into pieces of relays that, for these inputs, always switch together; each piece's weight is the
    integral of the density over it by Gauss-Legendre quadrature (exact: the density is a polynomial
    on each piece); every sample switches up the pieces whose alpha are all <= v and down those
    whose beta are all >= v, from the demagnetized start (the first strip down, its mirror image
    up). H = the weight of the pieces up minus that at the start."""
    v = np.asarray(v, float)
    A = sorted({v0, v1} | {abs(x) for x in v.tolist() if v0 < abs(x) < v1})
    B = sorted(
        {y for a in A for y in (a, -a)} | {y for x in v.tolist() if abs(x) < v1 for y in (x, -x)}
    )
    nodes, wts = np.polynomial.legendre.leggauss(12)
    # alpha interval, beta limits lo(alpha) = c_lo + d_lo alpha, hi(alpha) = c_hi + d_hi alpha
    pieces = []
    for a0, a1 in zip(A[:-1], A[1:]):
        for b0, b1 in zip(B[:-1], B[1:]):
            if b0 >= -a0 and b1 <= a0:
                pieces.append((a0, a1, b0, 0.0, b1, 0.0, b0, b1))  # a rectangle
            elif (b0, b1) == (a0, a1):
                pieces.append(
                    (a0, a1, b0, 0.0, 0.0, 1.0, b0, b1)
                )  # below the diagonal: beta <= alpha
            elif (b0, b1) == (-a1, -a0):
                pieces.append(
                    (a0, a1, 0.0, -1.0, b1, 0.0, b0, b1)
                )  # above the anti-diagonal: beta >= -alpha
    P = np.array(pieces)
    a0, a1, clo, dlo, chi, dhi, blo, bhi = P.T
    al = 0.5 * (a1 - a0)[:, None] * nodes + 0.5 * (a1 + a0)[:, None]  # (pieces, nodes)
    lo, hi = clo[:, None] + dlo[:, None] * al, chi[:, None] + dhi[:, None] * al
    be = 0.5 * (hi - lo)[..., None] * nodes + 0.5 * (hi + lo)[..., None]  # (pieces, nodes, nodes)
    inner = 0.5 * (hi - lo) * np.sum(wts * mu_first_strip(al[..., None], be, v0, v1, g, k), axis=-1)
    w = 0.5 * (a1 - a0) * np.sum(wts * inner, axis=-1)
    assert np.all(w >= 0)
    up1, up2 = (
        np.zeros(len(w), bool),
        np.ones(len(w), bool),
    )  # the first strip's pieces, their mirror images
    out = []
    for x in v.tolist():
        up1 |= a1 <= x
        up1 &= ~(blo >= x)
        up2 |= -blo <= x  # the mirror image (-beta, -alpha) of a piece
        up2 &= ~(-a1 >= x)
        out.append(float(np.sum(w[up1]) - np.sum(w[~up2])))
    return np.array(out)


def preisach_inputs(rng, kind, n):
    if kind == "noise":
        return rng.standard_normal(n) * 30.0
    if kind == "walk around the band":
        return 39.0 * np.sign(rng.standard_normal()) + np.cumsum(rng.standard_normal(n)) * 1.5
    if (
        kind == "decaying sine with noise"
    ):  # nested loops: the memory of the turning points is wiped out in turn
        t = np.arange(n)
        return 48.0 * np.sin(t / 12.0) * np.exp(-t / 250.0) + 0.5 * rng.standard_normal(n)
    if (
        kind == "quantized"
    ):  # repeated values, values on -+v0, -+v1 and on earlier turning points exactly
        return np.round(40.0 * np.sin(np.arange(n) / 9.0) + np.cumsum(rng.standard_normal(n)), 0)
    raise ValueError(kind)


@pytest.mark.parametrize(
    "kind", ["noise", "walk around the band", "decaying sine with noise", "quantized"]
)
def test_preisach_step_equals_a_brute_force_relay_grid_to_round_off(kind):
    rng = np.random.default_rng(11)
    cases = [(37.0, 42.0, 3.1, 3), (37.0, 42.0, 2.0, 0), (37.0, 42.0, 5.0, 8)]
    for _ in range(3):
        v0 = float(rng.uniform(5.0, 40.0))
        cases.append(
            (
                v0,
                v0 + float(rng.uniform(0.5, 15.0)),
                float(rng.uniform(0.1, 6.0)),
                int(rng.integers(0, 9)),
            )
        )
    for v0, v1, g, k in cases:
        v = preisach_inputs(rng, kind, 300)
        if kind == "quantized":
            v = np.round(v * (v1 / 42.0) * 2) / 2  # lands on the band's edges of this case too
            v[rng.integers(0, 300, 20)] = rng.choice([v0, -v0, v1, -v1], 20)
        h = PreisachHysteresis(v0, v1, g, k)
        got = h.run(v)
        want = reference_relays(v0, v1, g, k, v)
        scale = 1.0 + h.max_abs_H_V
        assert np.max(np.abs(got - want)) <= 1e-12 * scale, (v0, v1, g, k)
        assert np.max(np.abs(want)) > 0.01 * h.max_abs_H_V  # the inputs reach the band


def test_preisach_everett_function_and_first_loading():
    """E(a, b) against quadrature of the density; on first loading dv_eff/dv = 1 + s(v) c(v), with
    c(v) = ((1 + v/v1)^(k+1) - (1 - v/v1)^(k+1)) / 2^(k+1) the share of the profile within [-v, v].
    """
    v0, v1, g, k = 37.0, 42.0, 3.1, 3
    h = PreisachHysteresis(v0, v1, g, k)
    for a, b in [
        (42.0, -42.0),
        (39.0, -20.0),
        (41.0, 38.0),
        (-37.5, -41.0),
        (50.0, -38.5),
        (38.0, 36.0),
    ]:
        assert h.everett(a, b) >= 0.0
        # the relays of the triangle by the reference: from -60 V (every relay down) up to a
        # switches up those with alpha <= a; down to b then switches down those of them with beta >=
        # b
        ref = reference_relays(v0, v1, g, k, np.array([-60.0, a, b]))
        rise = reference_relays(v0, v1, g, k, np.array([-60.0, a]))
        assert h.everett(a, b) == pytest.approx(rise[-1] - ref[-1], abs=1e-12)
    v = np.linspace(0.0, 60.0, 60001)
    gain = 1.0 + np.diff(h.run(v)) / np.diff(v)
    m = 0.5 * (v[1:] + v[:-1])
    x = (m - v0) / (v1 - v0)
    c = ((1 + m / v1) ** (k + 1) - (1 - m / v1) ** (k + 1)) / 2 ** (k + 1)
    want = np.where((m > v0) & (m < v1), 1.0 + 4 * g * x * (1 - x) * c, 1.0)
    assert np.max(np.abs(gain - want)) < 2e-3
    assert np.all(gain[m < v0] == 1.0) and np.all(np.abs(gain[m > v1 + 0.01] - 1.0) < 1e-9)


def test_preisach_linear_below_threshold_min_from_the_start():
    rng = np.random.default_rng(2)
    for _ in range(20):
        v0 = float(rng.uniform(1.0, 50.0))
        h = PreisachHysteresis(
            v0,
            v0 + float(rng.uniform(0.1, 10.0)),
            float(rng.uniform(0.0, 10.0)),
            int(rng.integers(0, 9)),
        )
        v = np.clip(rng.standard_normal(3000) * v0, -v0, v0)
        v[::7] = v0 * np.sign(v[::7])
        assert np.all(h.run(v) == 0.0)
        assert h.linear_below_V == v0


def test_preisach_run_reset_fresh_and_one_model_per_axis():
    cfg = InstrumentConfig.load("voltage")
    h = cfg.hysteresis
    v = preisach_inputs(np.random.default_rng(4), "decaying sine with noise", 3000)
    a, b = h.fresh(), h.fresh()
    ran = a.run(v)
    assert np.array_equal(ran, np.array([b.step(x) for x in v.tolist()]))
    assert len(a.memory()) >= 2
    a.reset()
    assert a.memory() == [0.0]
    assert np.array_equal(a.run(v), ran)
    # the instrument makes one model per axis with h.fresh()
    ins = Instrument(cfg)
    assert all(isinstance(x, PreisachHysteresis) and x == h and x is not h for x in ins.hyst)
    assert ins.hyst[0] is not ins.hyst[1]
    ins.hyst[0].step(45.0)
    assert ins.hyst[1].memory() == [0.0]
    assert pickle.loads(pickle.dumps(h)) == h
    bump = bump_model()
    again = pickle.loads(pickle.dumps(bump))
    assert isinstance(again, PlayHysteresis) and np.array_equal(again.run(v), bump_model().run(v))
    assert bump.linear_below_V == 37.0 and bump.fresh().thresholds_V == bump.thresholds_V


def test_the_package_loop_is_figs_18_19_voltage_against_charge():
    """Closed loop, a 32 V sine at 40 Hz: the hysteresis (d_x against the linear instrument's) of
    5-20 % under voltage drive, at least 5 times less under charge drive above f_c, back below f_c.
    """
    v, q = InstrumentConfig.load("voltage"), InstrumentConfig.load("charge")
    assert isinstance(v.hysteresis, PreisachHysteresis) and v.hysteresis == q.hysteresis
    out = hysteresis_comparison(v, q, 32.0, 40.0, 0.5)
    wv, wq, wl = (
        out["voltage"]["width_pct"],
        out["charge"]["width_pct"],
        out["charge_below_fc"]["width_pct"],
    )
    assert 10.0 <= wv <= 14.0 and 5.0 <= wv <= 20.0
    assert 11.0 <= out["voltage"]["io_width_pct"] <= 15.0
    assert wv >= 5 * wq
    assert wl >= 5 * wq


def params(**kw):
    base = {
        "hysteresis.enabled": True,
        "hysteresis.form": "bump",
        "hysteresis.operators": 50,
        "hysteresis.threshold_min_V": 37.0,
        "hysteresis.threshold_max_V": 42.0,
        "hysteresis.peak_gain": 2.5,
        "hysteresis.preisach_gain": 3.1,
        "hysteresis.lens": 3,
    }
    base.update({"hysteresis." + k: v for k, v in kw.items()})
    return base


def test_params_forms_and_defaults():
    assert hysteresis_from_params({"hysteresis.enabled": False}) is None
    h = hysteresis_from_params(params())
    assert (h.thresholds_V, h.weights) == bump_operators(50, 37.0, 42.0, 2.5)
    listed = hysteresis_from_params(
        params(form="list", thresholds_V=[37.0, 40.0], weights=[0.5, -0.5])
    )
    assert listed.thresholds_V == (37.0, 40.0) and listed.weights == (0.5, -0.5)
    # without form: the lists when given (files of the old form), the bump otherwise
    old = {
        "hysteresis.enabled": True,
        "hysteresis.thresholds_V": list(OLD_THRESHOLDS_V),
        "hysteresis.weights": list(OLD_WEIGHTS),
    }
    assert hysteresis_from_params(old).thresholds_V == OLD_THRESHOLDS_V
    no_form = params()
    del no_form["hysteresis.form"]
    assert hysteresis_from_params(no_form).thresholds_V == h.thresholds_V
    pr = hysteresis_from_params(params(form="preisach"))
    assert isinstance(pr, PreisachHysteresis) and pr.params() == (37.0, 42.0, 3.1, 3)
    assert hysteresis_from_params(params(form="preisach", lens=2.0)).lens == 2
    assert (
        pr
        == InstrumentConfig.load("voltage").hysteresis
        == InstrumentConfig.load("charge_realistic").hysteresis
    )


@pytest.mark.parametrize(
    "kw,name,accepted",
    [
        (dict(form="table"), "hysteresis.form", "preisach | bump | list"),
        (dict(form="preisach", preisach_gain=-0.1), "hysteresis.preisach_gain", "[0, 100]"),
        (dict(form="preisach", preisach_gain=None), "hysteresis.preisach_gain", "[0, 100]"),
        (dict(form="preisach", preisach_gain="3"), "hysteresis.preisach_gain", "[0, 100]"),
        (dict(form="preisach", preisach_gain=float("inf")), "hysteresis.preisach_gain", "[0, 100]"),
        (dict(form="preisach", lens=9), "hysteresis.lens", "an integer in [0, 8]"),
        (dict(form="preisach", lens=-1), "hysteresis.lens", "an integer in [0, 8]"),
        (dict(form="preisach", lens=1.5), "hysteresis.lens", "an integer in [0, 8]"),
        (dict(form="preisach", lens=True), "hysteresis.lens", "an integer in [0, 8]"),
        (dict(form="preisach", lens=None), "hysteresis.lens", "an integer in [0, 8]"),
        (dict(form="preisach", threshold_min_V=0.0), "hysteresis.threshold_min_V", "(0, 10000] V"),
        (dict(form="preisach", threshold_min_V=-3.0), "hysteresis.threshold_min_V", "[0, 10000] V"),
        (
            dict(form="preisach", threshold_max_V=37.0),
            "hysteresis.threshold_max_V",
            "(37, 10000] V",
        ),
        (
            dict(form="preisach", threshold_max_V=None),
            "hysteresis.threshold_max_V",
            "[37, 10000] V",
        ),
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
        (
            dict(form="list", thresholds_V=[37.0], weights=[1.0, 2.0]),
            "hysteresis.weights",
            "one weight per threshold",
        ),
        (
            dict(form="list", thresholds_V=[37.0, -1.0], weights=[1.0, 2.0]),
            "hysteresis.thresholds_V",
            "> 0 V",
        ),
        (
            dict(form="list", thresholds_V=[], weights=[]),
            "hysteresis.thresholds_V",
            "non-empty list",
        ),
        (dict(form="list", weights=[1.0]), "hysteresis.thresholds_V", "non-empty list"),
    ],
)
def test_bad_params_name_the_parameter_and_the_accepted_range(kw, name, accepted):
    with pytest.raises(ConfigError) as e:
        hysteresis_from_params(params(**kw))
    assert e.value.name == name
    assert accepted in e.value.accepted


def test_preisach_constructor_checks_its_arguments():
    for args, name in [
        ((0.0, 42.0, 1.0, 3), "hysteresis.threshold_min_V"),
        ((37.0, 37.0, 1.0, 3), "hysteresis.threshold_max_V"),
        ((37.0, 42.0, -1.0, 3), "hysteresis.preisach_gain"),
        ((37.0, 42.0, 1.0, 2.5), "hysteresis.lens"),
        ((37.0, 42.0, 1.0, 9), "hysteresis.lens"),
    ]:
        with pytest.raises(ConfigError) as e:
            PreisachHysteresis(*args)
        assert e.value.name == name


def test_node_parameters_declare_every_form():
    """The nodes declare every hysteresis key: the Preisach model's and the bump's from
    config/voltage.yaml (the default: the Preisach model), and thresholds_V and weights (for form
    list), by default the bump's operators."""
    from piezo_scanner.ros.parameters import SPECS, node_defaults

    for node in ("plant_emulator", "pvpf_controller", "raster_generator"):
        d = node_defaults(node)
        for key in (
            "enabled",
            "form",
            "threshold_min_V",
            "threshold_max_V",
            "preisach_gain",
            "lens",
            "operators",
            "peak_gain",
            "thresholds_V",
            "weights",
        ):
            assert "hysteresis." + key in d and "hysteresis." + key in SPECS
        assert hysteresis_from_params(d) == InstrumentConfig.load("voltage").hysteresis
        bump = hysteresis_from_params({**d, "hysteresis.form": "bump"})
        listed = hysteresis_from_params({**d, "hysteresis.form": "list"})
        assert (bump.thresholds_V, bump.weights) == (listed.thresholds_V, listed.weights)
        assert (bump.thresholds_V, bump.weights) == bump_operators(50, 37.0, 42.0, 2.5)
    ops, lens = SPECS["hysteresis.operators"], SPECS["hysteresis.lens"]
    assert (ops.low, ops.high) == (2, 500)
    assert (lens.low, lens.high) == LENS_RANGE
    assert isinstance(node_defaults("plant_emulator")["hysteresis.lens"], int)
