"""The closed loop of plant and controller, built as a state-space interconnection.

Nothing here uses the design formulas of :mod:`piezo_scanner.core.pvpf`: the poles
come from the eigenvalues of the interconnected system, eqs. (12)-(13)
(``u = z + r``, ``v = y``), so they check the design independently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from piezo_scanner.core.plant import AxisModel, StateSpace


def interconnect(
    plant: StateSpace, ctrl: StateSpace, delay: bool = False, feedback: tuple[int, ...] = (0,)
) -> StateSpace:
    """Positive feedback u = z + r, eqs. (12)-(13): the controller sees the plant outputs
    ``feedback``.

    ``plant``: inputs u (m), outputs [y, d, ...] (p); ``ctrl``: inputs v = plant outputs
    ``feedback``, outputs z (m). Returns the system from r (m) to [plant outputs..., u]. With
    ``delay`` (discrete only) the controller's output reaches the plant one sample late, ``u[k] =
    z[k-1] + r[k]``: a one-sample computation delay.
    """
    A, B, C, D = plant.A, plant.B, plant.C, plant.D
    Ac, Bc, Cc, Dc = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    n, nc, p = A.shape[0], Ac.shape[0], C.shape[0]
    m = B.shape[1]
    fb = list(feedback)
    Cy, Dy = C[fb], D[fb]
    I = np.eye(m)
    if delay:
        if plant.dt is None:
            raise ValueError("a one-sample delay needs a discrete plant and controller")
        # states [x, xc, w], w[k] = z[k-1]; u = w + r.
        N = n + nc + m
        Acl = np.zeros((N, N))
        Acl[:n, :n] = A
        Acl[:n, n + nc :] = B
        Acl[n : n + nc, :n] = Bc @ Cy
        Acl[n : n + nc, n : n + nc] = Ac
        Acl[n : n + nc, n + nc :] = Bc @ Dy
        Acl[n + nc :, :n] = Dc @ Cy
        Acl[n + nc :, n : n + nc] = Cc
        Acl[n + nc :, n + nc :] = Dc @ Dy
        Bcl = np.vstack([B, Bc @ Dy, Dc @ Dy])
        Ccl = np.vstack(
            [np.hstack([C, np.zeros((p, nc)), D]), np.hstack([np.zeros((m, n + nc)), I])]
        )
        Dcl = np.vstack([D, I])
        return StateSpace(Acl, Bcl, Ccl, Dcl, plant.dt)
    E = np.linalg.inv(I - Dc @ Dy)  # u = E (Dc Cy x + Cc xc + r)
    Ku_x, Ku_c, Ku_r = E @ Dc @ Cy, E @ Cc, E
    Acl = np.block([[A + B @ Ku_x, B @ Ku_c], [Bc @ (Cy + Dy @ Ku_x), Ac + Bc @ Dy @ Ku_c]])
    Bcl = np.vstack([B @ Ku_r, Bc @ Dy @ Ku_r])
    Ccl = np.vstack([np.hstack([C + D @ Ku_x, D @ Ku_c]), np.hstack([Ku_x, Ku_c])])
    Dcl = np.vstack([D @ Ku_r, Ku_r])
    return StateSpace(Acl, Bcl, Ccl, Dcl, plant.dt)


def series(first: StateSpace, second: StateSpace) -> StateSpace:
    """``second`` driven by the outputs of ``first``: the outputs of ``second``."""
    n1, n2 = first.A.shape[0], second.A.shape[0]
    A = np.block([[first.A, np.zeros((n1, n2))], [second.B @ first.C, second.A]])
    B = np.vstack([first.B, second.B @ first.D])
    C = np.hstack([second.D @ first.C, second.C])
    D = second.D @ first.D
    return StateSpace(A, B, C, D, first.dt)


def block_diag_ss(*systems: StateSpace) -> StateSpace:
    """Systems side by side: stacked inputs, stacked outputs."""
    from scipy.linalg import block_diag

    return StateSpace(
        block_diag(*[s.A for s in systems]),
        block_diag(*[s.B for s in systems]),
        block_diag(*[s.C for s in systems]),
        block_diag(*[s.D for s in systems]),
        systems[0].dt,
    )


@dataclass(frozen=True)
class Damping:
    """Resonance damping of one channel, dB: the open-loop peak against the closed loop."""

    at_resonance_db: float  # |G_ol| / |G_cl| at the open-loop peak frequency
    peak_to_peak_db: float  # max |G_ol| / max |G_cl| over the band
    peak_frequency_rad_s: float


def _peak(mag_fn, lo: float, hi: float) -> tuple[float, float]:
    """(omega, |H|) of the largest |H| in [lo, hi], rad/s: a log grid refined by a bounded
    search."""
    grid = np.geomspace(lo, hi, 4000)
    mags = mag_fn(grid)
    k = int(np.argmax(mags))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(
        lambda w: -float(mag_fn(np.array([w]))[0]),
        bounds=(a, b),
        method="bounded",
        options={"xatol": 1e-6 * grid[k]},
    )
    if -res.fun >= mags[k]:
        return float(res.x), float(-res.fun)
    return float(grid[k]), float(mags[k])


def damping(
    open_loop: StateSpace, closed_loop: StateSpace, output: int, band: tuple[float, float]
) -> Damping:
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


def analyse(
    plant: AxisModel, plant_ss: StateSpace, ctrl_ss: StateSpace, delay: bool = False
) -> LoopAnalysis:
    cl = interconnect(plant_ss, ctrl_ss, delay=delay)
    poles = cl.poles()
    if plant_ss.dt:
        stable = bool(np.all(np.abs(poles) < 1.0))
    else:
        stable = bool(np.all(poles.real < 0.0))
    band = default_band(plant, plant_ss.dt)
    return LoopAnalysis(
        cl, poles, damping(plant_ss, cl, 0, band), damping(plant_ss, cl, 1, band), stable
    )
