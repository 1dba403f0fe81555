"""The control-law plug-in (core/law.py, core/controller.py), offline: PVPF and
PPF through the plug-in give the samples of the loop as it was before it (main's controller
arithmetic and path models, reproduced below from commit 9b5bf98), a law of the interface is
stepped as the loop says, and bad laws and parameters end in one line naming them."""

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.core.closed_loop import block_diag_ss, interconnect, series
from piezo_scanner.core.controller import LAWS, LoopController, design_for, law_class
from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import ConfigError, PiezoScannerError
from piezo_scanner.core.law import ControlLaw, LinearLaw, Parameter, law_values
from piezo_scanner.core.plant import StateSpace
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig, tube_zoh
from piezo_scanner.instrument.linear import linear_loop
from piezo_scanner.loop.simulator import ClosedLoop, simulate
from piezo_scanner.scan.paths import path_models, stepped_path
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

EXAMPLE = "examples/velocity_feedback.py:VelocityFeedback"


# --- the loop before the plug-in, as main computed it (commit 9b5bf98) -----------------------
class MainAxisController:
    """main's core.controller.AxisController: z[k] = C xc[k]; xc[k+1] = A xc[k] + B v[k]."""

    def __init__(self, sys):
        a, b, c = sys.A, sys.B, sys.C
        self._a = (float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1]))
        self._b = (float(b[0, 0]), float(b[1, 0]))
        self._c = (float(c[0, 0]), float(c[0, 1]))
        self.x0 = self.x1 = 0.0

    def output(self):
        return self._c[0] * self.x0 + self._c[1] * self.x1

    def update(self, v):
        a, b = self._a, self._b
        x0, x1 = self.x0, self.x1
        self.x0 = a[0] * x0 + a[1] * x1 + b[0] * v
        self.x1 = a[2] * x0 + a[3] * x1 + b[1] * v


def main_loop(cfg, controller, shift, r, switch=None):
    """main's ClosedLoop.step over the references r (N, 2): drive u = z + r of the controller's
    state, the instrument's measurement, the controller's update with it (only while on). ``switch``
    {sample: on}: the controller switched at those drives (on: from rest)."""
    des = design_for(cfg.axis, controller, shift)
    axes = [MainAxisController(zoh(des.state_space(), cfg.dt)) for _ in range(2)]
    ins, on, rows = Instrument(cfg), True, []
    for k, (rx, ry) in enumerate(np.asarray(r).tolist()):
        if switch and k in switch:
            if switch[k] and not on:
                for a in axes:
                    a.x0 = a.x1 = 0.0
            on = switch[k]
        zx, zy = (axes[0].output(), axes[1].output()) if on else (0.0, 0.0)
        ux, uy = zx + rx, zy + ry
        vx, vy, dx, dy = ins.step(ux, uy)
        if on:
            axes[0].update(vx)
            axes[1].update(vy)
        rows.append((ux, uy, vx, vy, dx, dy))
    return np.array(rows)


def main_path_models(cfg, controller, shift):
    """main's paths.path_models: (continuous, sampled) r_x -> d_x systems and the DC gain."""
    gain = cfg.amp_gain if cfg.drive == "voltage" else 1.0
    ss_c = cfg.axis.state_space()
    ss_c = StateSpace(ss_c.A, ss_c.B * gain, ss_c.C, ss_c.D * gain)
    des = design_for(cfg.axis, controller, shift)
    if des is None:
        cont, samp = ss_c, zoh(ss_c, cfg.dt)
    else:
        cont = interconnect(ss_c, des.state_space())
        samp = interconnect(zoh(ss_c, cfg.dt), zoh(des.state_space(), cfg.dt))
    return cont, samp, float(np.real(cont.freqresp(np.array([0.0]))[0, 1, 0]))


def main_linear_loop(cfg, controller, shift):
    """main's linear.linear_loop (voltage drive, no amplifier lag: the configs below)."""
    from piezo_scanner.instrument.amplifiers import VoltageAmplifier

    tube = tube_zoh(cfg)
    tube = StateSpace(
        tube.A,
        tube.B,
        np.vstack([tube.C, np.zeros((2, 4))]),
        np.vstack([tube.D, np.eye(2)]),
        cfg.dt,
    )
    amp = VoltageAmplifier(cfg.amp_gain, cfg.amp_rail_V, cfg.amp_bandwidth_hz, cfg.dt)
    plant = series(amp.linear_model(2), tube) if cfg.drive == "voltage" else tube
    kd = zoh(design_for(cfg.axis, controller, shift).state_space(), cfg.dt)
    return interconnect(plant, block_diag_ss(kd, kd), feedback=(0, 1))


SCANS = [
    ("voltage", 1.0, ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop")),
    ("voltage", 0.95, ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop")),
    ("voltage", 1.0, ScanSpec(duration_s=0.05, controller="pvpf", waveform="sine", amplitude=32.0)),
    ("voltage", 1.0, ScanSpec(duration_s=0.05, controller="ppf", feedforward="closed-loop")),
    ("voltage", 1.0, ScanSpec(duration_s=0.05, controller="ppf", shift_rad_s=1500.0)),
    ("charge", 1.0, ScanSpec(duration_s=0.05, controller="pvpf", feedforward="closed-loop")),
    ("realistic", 1.0, ScanSpec(duration_s=0.05, controller="pvpf", y_amplitude=10.0)),
]


@pytest.mark.parametrize(
    "config, perturb, spec",
    SCANS,
    ids=[f"{c}-{p}-{s.controller}-{s.waveform}-{s.feedforward}" for c, p, s in SCANS],
)
def test_pvpf_and_ppf_through_the_plug_in_give_mains_samples_bit_for_bit(config, perturb, spec):
    cfg = InstrumentConfig.load(config, perturb=perturb)
    # the shaping inverts main's path model: its response, bit for bit, at the scan's harmonics
    w = 2 * np.pi * spec.frequency_hz * np.arange(1, 500, 2)
    cont, samp, dc = main_path_models(cfg, spec.controller, spec.shift_rad_s)
    got_c, got_s, got_dc = path_models(cfg, spec.controller, spec.shift_rad_s)
    assert got_dc == dc
    assert np.array_equal(got_s(w), samp.freqresp(w)[:, 1, 0])
    assert np.array_equal(got_c(w), cont.freqresp(w)[:, 1, 0])
    refs = make_references(cfg, spec)
    want = main_loop(cfg, spec.controller, spec.shift_rad_s, refs.r)
    res, _ = simulate(cfg, spec, "stepped")
    assert np.array_equal(res.u, want[:, 0:2])
    assert np.array_equal(res.V, want[:, 2:4]) and np.array_equal(res.d, want[:, 4:6])


def test_the_block_path_is_mains_linear_loop():
    cfg = replace(InstrumentConfig.load("voltage"), hysteresis=None)
    for kind in ("pvpf", "ppf"):
        new, old = linear_loop(cfg, kind, 2000.0), main_linear_loop(cfg, kind, 2000.0)
        for m in "ABCD":
            assert np.array_equal(getattr(new, m), getattr(old, m)), (kind, m)


def test_switching_on_and_off_gives_mains_samples():
    """Off, on at sample 300 (from rest), off at 700 and on again at 701."""
    cfg = InstrumentConfig.load("voltage")
    spec = ScanSpec(duration_s=0.05, controller="pvpf")
    refs = make_references(cfg, spec)
    switch = {0: False, 300: True, 700: False, 701: True}
    want = main_loop(cfg, "pvpf", 2000.0, refs.r, switch)
    loop = ClosedLoop(cfg, "pvpf")
    rows = []
    for k, (rx, ry) in enumerate(refs.r.tolist()):
        if k in switch:
            loop.controller.set_enabled(switch[k])
        rows.append(loop.step(rx, ry))
    assert np.array_equal(np.array(rows), want)
    # and through the side's request, which takes effect at the next drive
    side = ClosedLoop(cfg, "pvpf")
    rows = []
    for k, (rx, ry) in enumerate(refs.r.tolist()):
        if k in switch:
            side.ctrl.request_enabled(switch[k])
        rows.append(side.step(rx, ry))
    assert np.array_equal(np.array(rows), want)


def test_the_built_in_laws_are_linear_laws_of_the_design():
    cfg = InstrumentConfig.load("voltage")
    for kind, cls in LAWS.items():
        assert law_class(kind) is cls
        law = cls(cfg)
        kd = law.linear_form()
        assert np.array_equal(kd.A, zoh(law.continuous_form(), cfg.dt).A)
        assert np.array_equal(law.continuous_form().A, law.design.state_space().A)
        assert not np.any(kd.D)


class TwoStates(ControlLaw):
    """A law of the interface: u[k+1] = r[k+1] + a v[k] + b v[k-1]."""

    PARAMETERS = {
        "a": Parameter(0.01, "gain on v[k]", -1.0, 1.0),
        "b": Parameter(-0.005, "gain on v[k-1]", -1.0, 1.0),
    }

    def __init__(self, cfg, a, b):
        self.a, self.b = a, b
        self.reset()

    def reset(self):
        self.v1 = 0.0

    def step(self, v, r):
        u = r + self.a * v + self.b * self.v1
        self.v1 = v
        return u


def test_a_law_is_stepped_with_measurement_k_and_reference_k_plus_1():
    """The offline loop through the interface against the same law written out by hand, and the
    law's linear form (z = a z^-1 v + b z^-2 v) as a LinearLaw, both ways and by blocks."""
    cfg = InstrumentConfig.load("voltage")
    spec = ScanSpec(duration_s=0.025, controller=f"{__name__}:TwoStates", amplitude=10.0)
    res, m = simulate(cfg, spec)
    assert m["method"] == "stepped"
    ins, rows, v1, u = Instrument(cfg), [], (0.0, 0.0), None
    r = make_references(cfg, spec).r
    u = (r[0, 0], r[0, 1])
    for k in range(len(r)):
        vx, vy, dx, dy = ins.step(*u)
        rows.append((*u, vx, vy, dx, dy))
        if k + 1 < len(r):
            u = tuple(r[k + 1, i] + 0.01 * v + -0.005 * v1[i] for i, v in enumerate((vx, vy)))
            v1 = (vx, vy)
    want = np.array(rows)
    assert np.array_equal(res.u, want[:, :2]) and np.array_equal(res.d, want[:, 4:6])
    # the same law as a LinearLaw: x = [v[k-1], v[k-2]]-like delay line
    kd = StateSpace(
        np.array([[0.0, 0.0], [1.0, 0.0]]),
        np.array([[1.0], [0.0]]),
        np.array([[0.01, -0.005]]),
        np.zeros((1, 1)),
        cfg.dt,
    )
    lin = LoopController((LinearLaw(kd), LinearLaw(kd)))
    ins, rows = Instrument(cfg), []
    ux, uy = lin.start(*r[0])
    for k in range(len(r)):
        vx, vy, dx, dy = ins.step(ux, uy)
        rows.append((ux, uy, dx, dy))
        if k + 1 < len(r):
            ux, uy = lin.step(vx, vy, *r[k + 1])
    lin_rows = np.array(rows)
    assert np.allclose(lin_rows[:, :2], want[:, :2], rtol=0, atol=1e-12)


def test_a_linear_law_of_any_order_steps_its_state_space():
    """The unrolled steps of order 1 and 2 and the general one against the matrices."""
    rng = np.random.default_rng(1)
    for n in (1, 2, 3):
        A = rng.uniform(-0.4, 0.4, (n, n))
        kd = StateSpace(
            A, rng.standard_normal((n, 1)), rng.standard_normal((1, n)), np.zeros((1, 1))
        )
        law, x = LinearLaw(kd), np.zeros(n)
        for v, r in rng.standard_normal((50, 2)):
            x = A @ x + kd.B[:, 0] * v
            assert math.isclose(
                law.step(v, r), float(kd.C[0] @ x) + r, rel_tol=1e-12, abs_tol=1e-12
            )


def test_the_example_law_leaves_the_dc_gain_and_damps_the_resonance():
    """Velocity feedback: the desired path's DC gain is the open loop's (the fed-back difference
    vanishes at DC), the triangle's 21st harmonic, 840 Hz, next to the 849.5 Hz resonance, falls by
    more than 20 dB (the 23rd, 920 Hz, by less), and the run is stepped (the law gives no linear
    form)."""
    cfg = InstrumentConfig.load("voltage")
    dc, settle = stepped_path(cfg, EXAMPLE, 2000.0)
    assert math.isclose(dc, cfg.axis.dc_gain_d() * cfg.amp_gain, rel_tol=1e-9)
    assert 0 < settle < 0.166  # faster than the open loop's five time constants
    ol = simulate(cfg, ScanSpec(duration_s=0.25, controller="off", amplitude=10.0))[1]
    vf = simulate(cfg, ScanSpec(duration_s=0.25, controller=EXAMPLE, amplitude=10.0))[1]
    assert vf["method"] == "stepped"
    cut = {h: ol["harmonics_db"][h] - vf["harmonics_db"][h] for h in ("h21", "h23")}
    assert cut["h21"] > 20.0 and 0.0 < cut["h23"] < cut["h21"], cut


# --- refusals ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "path, needle",
    [
        ("nopkg.nomodule:Law", "no module 'nopkg'"),
        ("collections:OrderedDict", "is not a control law: it has no reset()"),
        ("examples/velocity_feedback.py:Nope", "has no Nope"),
        ("examples/nofile.py:Law", "no file"),
        ("velocity", "unknown value 'velocity'"),
        ("math:pi", "is not a class"),
    ],
)
def test_a_bad_law_is_refused_in_one_line_naming_law(path, needle):
    with pytest.raises(ConfigError) as e:
        law_class(path)
    text = str(e.value)
    assert text.startswith("parameter 'law'") and needle in text and "\n" not in text
    assert "accepted:" in text


def test_bad_law_parameters_are_refused_naming_them():
    cls = law_class(EXAMPLE)
    assert law_values(cls, {}) == {"gain": 1.5e-4}
    for given, name, needle in (
        ({"law.gain": 1.0}, "law.gain", "out of range"),
        ({"law.gain": "x"}, "law.gain", "not a number"),
        ({"law.gian": 1e-4}, "law.gian", "law.gain"),
    ):
        with pytest.raises(ConfigError) as e:
            law_values(cls, given)
        assert str(e.value).startswith(f"parameter '{name}'") and needle in str(e.value)
    with pytest.raises(PiezoScannerError, match="law.gain"):
        ScanSpec(controller="pvpf", law_params={"gain": 1.0}).check(20000.0, 200.0)


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--law", "nopkg.mod:Law"], "'law'"),
        (["--law", "collections:OrderedDict"], "'law'"),
        (["--law", EXAMPLE, "--law-param", "gain=1"], "'law.gain'"),
        (["--law", EXAMPLE, "--law-param", "gian=1e-4"], "'law.gian'"),
        (["--controller", "irc", "--law-param", "feedthrough_factor=0.5"], "'law.feedthrough"),
        (["--law", EXAMPLE, "--feedforward", "closed-loop"], "'feedforward'"),
        (["--law-param", "gain"], "'--law-param'"),
    ],
)
def test_simulate_refuses_bad_laws_in_one_line(args, needle):
    r = _cli("simulate", "--duration", "0.05", *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr and needle in lines[0], r.stderr
    assert "accepted" in lines[0]
