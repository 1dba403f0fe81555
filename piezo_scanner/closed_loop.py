"""The closed loop of plant and controller, built as a state-space interconnection.

Nothing here uses the design formulas of :mod:`piezo_scanner.pvpf`: the poles
come from the eigenvalues of the interconnected system, eqs. (12)-(13)
(``u = z + r``, ``v = y``), so they check the design independently.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from .plant import AxisModel, StateSpace


def interconnect(plant: StateSpace, ctrl: StateSpace, delay: bool = False) -> StateSpace:
    """Positive feedback u = z + r around the plant's first output y; the controller sees v = y.

    ``plant``: input u, outputs [y, d, ...]; ``ctrl``: input v, output z.
    Returns the system from r to [y, d, ..., u]. With ``delay`` (discrete only) the
    controller's output reaches the plant one sample late, ``u[k] = z[k-1] + r[k]``:
    a one-sample computation delay.
    """
    A, B, C, D = plant.A, plant.B, plant.C, plant.D
    Ac, Bc, Cc, Dc = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    n, nc, ny = A.shape[0], Ac.shape[0], C.shape[0]
    Cy, Dy = C[:1], D[:1]
    if delay:
        if plant.dt is None:
            raise ValueError("a one-sample delay needs a discrete plant and controller")
        # states [x, xc, w], w[k] = z[k-1]; u = w + r.
        Acl = np.zeros((n + nc + 1, n + nc + 1))
        Acl[:n, :n] = A
        Acl[:n, n + nc:] = B
        Acl[n:n + nc, :n] = Bc @ Cy
        Acl[n:n + nc, n:n + nc] = Ac
        Acl[n:n + nc, n + nc:] = Bc @ Dy
        Acl[n + nc:, :n] = Dc @ Cy
        Acl[n + nc:, n:n + nc] = Cc
        Acl[n + nc:, n + nc:] = Dc @ Dy
        Bcl = np.vstack([B, Bc @ Dy, Dc @ Dy])
        Ccl = np.vstack([np.hstack([C, np.zeros((ny, nc)), D]),
                         np.hstack([np.zeros((1, n + nc)), np.ones((1, 1))])])
        Dcl = np.vstack([D, np.ones((1, 1))])
        return StateSpace(Acl, Bcl, Ccl, Dcl, plant.dt)
    E = np.linalg.inv(np.eye(1) - Dc @ Dy)  # u = E (Dc Cy x + Cc xc + r)
    Ku_x, Ku_c, Ku_r = E @ Dc @ Cy, E @ Cc, E
    Acl = np.block([[A + B @ Ku_x, B @ Ku_c],
                    [Bc @ (Cy + Dy @ Ku_x), Ac + Bc @ Dy @ Ku_c]])
    Bcl = np.vstack([B @ Ku_r, Bc @ Dy @ Ku_r])
    Ccl = np.vstack([np.hstack([C + D @ Ku_x, D @ Ku_c]), np.hstack([Ku_x, Ku_c])])
    Dcl = np.vstack([D @ Ku_r, Ku_r])
    return StateSpace(Acl, Bcl, Ccl, Dcl, plant.dt)


@dataclass(frozen=True)
class Damping:
    """Resonance damping of one channel, dB: the open-loop peak against the closed loop."""

    at_resonance_db: float  # |G_ol| / |G_cl| at the open-loop peak frequency
    peak_to_peak_db: float  # max |G_ol| / max |G_cl| over the band
    peak_frequency_rad_s: float


def _peak(mag_fn, lo: float, hi: float) -> tuple[float, float]:
    """(omega, |H|) of the largest |H| in [lo, hi], rad/s: a log grid refined by a bounded search."""
    grid = np.geomspace(lo, hi, 4000)
    mags = mag_fn(grid)
    k = int(np.argmax(mags))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(lambda w: -float(mag_fn(np.array([w]))[0]), bounds=(a, b), method="bounded",
                          options={"xatol": 1e-6 * grid[k]})
    if -res.fun >= mags[k]:
        return float(res.x), float(-res.fun)
    return float(grid[k]), float(mags[k])


def damping(open_loop: StateSpace, closed_loop: StateSpace, output: int, band: tuple[float, float]) -> Damping:
    """Damping of output ``output`` (0: y, 1: d) for r -> output, over ``band`` (rad/s)."""
    def mag(sys):
        return lambda w: np.abs(sys.freqresp(w)[:, output, 0])

    w_p, m_ol = _peak(mag(open_loop), *band)
    m_cl_at = float(mag(closed_loop)(np.array([w_p]))[0])
    _, m_cl_peak = _peak(mag(closed_loop), *band)
    return Damping(20 * np.log10(m_ol / m_cl_at), 20 * np.log10(m_ol / m_cl_peak), w_p)


def default_band(plant: AxisModel, dt: float | None = None) -> tuple[float, float]:
    """The band where damping is read: a decade either side of the resonance, below Nyquist."""
    hi = 10.0 * plant.omega
    if dt:
        hi = min(hi, 0.999 * np.pi / dt)
    return 0.1 * plant.omega, hi


@dataclass(frozen=True)
class LoopAnalysis:
    closed_loop: StateSpace
    poles: np.ndarray
    damping_vv: Damping  # r -> y (G_vv or G_qq channel)
    damping_dv: Damping  # r -> d (G_dv or G_dq channel)
    stable: bool


def analyse(plant: AxisModel, plant_ss: StateSpace, ctrl_ss: StateSpace, delay: bool = False) -> LoopAnalysis:
    cl = interconnect(plant_ss, ctrl_ss, delay=delay)
    poles = cl.poles()
    if plant_ss.dt:
        stable = bool(np.all(np.abs(poles) < 1.0))
    else:
        stable = bool(np.all(poles.real < 0.0))
    band = default_band(plant, plant_ss.dt)
    return LoopAnalysis(cl, poles, damping(plant_ss, cl, 0, band), damping(plant_ss, cl, 1, band), stable)
