"""The loop sampled at 20 kHz (ZOH plant; ZOH or Tustin controller; with and without a one-sample
delay)."""

import numpy as np
import pytest
from scipy.signal import cont2discrete, dlsim, lsim

from piezo_scanner.core.closed_loop import analyse, interconnect
from piezo_scanner.core.discretize import discretize, zoh
from piezo_scanner.core.plant import load_axis_model
from piezo_scanner.core.pvpf import design_pvpf, shifted_poles

DT = 1.0 / 20000.0


@pytest.fixture(params=["voltage", "charge"])
def plant(request):
    return load_axis_model(request.param)


def test_zoh_matches_scipy(plant):
    ss = plant.state_space()
    ours = zoh(ss, DT)
    Ad, Bd, _, _, _ = cont2discrete((ss.A, ss.B, ss.C, ss.D), DT, method="zoh")
    assert np.allclose(ours.A, Ad, rtol=1e-12, atol=1e-12)
    assert np.allclose(ours.B, Bd, rtol=1e-12, atol=1e-9)


def test_zoh_plant_step_response_is_exact_at_the_samples(plant):
    """A ZOH-discretized plant fed a piecewise-constant input equals the continuous one at the
    samples."""
    ss = plant.state_space()
    n = 400
    rng = np.random.default_rng(0)
    u = np.repeat(rng.normal(size=n // 20), 20)
    yd_ours = np.zeros((n, 2))
    dz = zoh(ss, DT)
    x = np.zeros(2)
    for k in range(n):
        yd_ours[k] = dz.C @ x + dz.D[:, 0] * u[k]
        x = dz.A @ x + dz.B[:, 0] * u[k]
    t_fine = np.arange(n * 50) * DT / 50
    _, yc, _ = lsim((ss.A, ss.B, ss.C, ss.D), np.repeat(u, 50), t_fine, interp=False)
    assert np.allclose(yd_ours, yc[::50], rtol=1e-6, atol=1e-6 * np.abs(yc).max())


@pytest.mark.parametrize("method", ["zoh", "tustin"])
@pytest.mark.parametrize("delay", [False, True])
def test_sampled_loop_is_stable_and_damps_within_2_db(plant, method, delay):
    d = design_pvpf(plant, shifted_poles(plant, 2000.0))
    cont = analyse(plant, plant.state_space(), d.state_space())
    samp = analyse(
        plant, zoh(plant.state_space(), DT), discretize(d.state_space(), DT, method), delay=delay
    )
    assert samp.stable and np.max(np.abs(samp.poles)) < 1.0
    assert abs(samp.damping_vv.at_resonance_db - cont.damping_vv.at_resonance_db) < 2.0
    assert abs(samp.damping_dv.at_resonance_db - cont.damping_dv.at_resonance_db) < 2.0


def test_sampled_closed_loop_by_simulation(plant):
    """The discrete interconnection equals a hand-written sample loop: u[k] = z[k] + r[k], z from
    y."""
    d = design_pvpf(plant, shifted_poles(plant, 2000.0))
    pd_, cd = zoh(plant.state_space(), DT), discretize(d.state_space(), DT, "zoh")
    assert np.all(cd.D == 0)  # strictly proper controller: no algebraic loop
    cl = interconnect(pd_, cd)
    n = 2000
    r = np.sin(2 * np.pi * 40 * np.arange(n) * DT)
    _, ycl, _ = dlsim((cl.A, cl.B, cl.C, cl.D, DT), r)
    x, xc = np.zeros(2), np.zeros(2)
    out = np.zeros((n, 2))
    for k in range(n):
        z = float((cd.C @ xc)[0])
        u = z + r[k]
        y = pd_.C @ x + pd_.D[:, 0] * u
        out[k] = y
        x = pd_.A @ x + pd_.B[:, 0] * u
        xc = cd.A @ xc + cd.B[:, 0] * y[0]
    assert np.allclose(out, ycl[:, :2], atol=1e-9 * np.abs(out).max())
