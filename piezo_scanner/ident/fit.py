"""Parametric fits to measured FRFs: the second-order models of Tables I and II (eqs. 5-6, 63-64).

The FRFs come from the sampled instrument: the drive is held between samples (ZOH), so the
measured response is that of the ZOH discretization of the tube, not G(jw) itself (at 850 Hz the
hold adds about 8 degrees of lag, which a continuous fit would read as extra damping). Hence:

1. **Linear start.** A discrete-time rational fit ``B_o(z^-1) / A(z^-1)`` of second order with one
   denominator for both channels (V and d share the pole pair), by Sanathanan-Koerner iterations of
   a linear least-squares problem (Levy's method re-weighted by the last denominator). For an
   exactly second-order ZOH system this is exact. The continuous model then follows exactly by
   the matrix logarithm of the ZOH (:func:`d2c`).
2. **Nonlinear refinement.** ``scipy.optimize.least_squares`` on the relative complex error
   ``(G_model - G) / |G|``, weighted by the coherence, where G_model is the exact ZOH of the
   continuous model with Table I's parameters: k1, 2 zeta omega, omega^2, d1 (G_vv) and c1, c2, c3
   (G_dv).
3. **Two modes (optional).** The x and y bending modes of a real tube are split a little (the
   emulator's ``coupling.mode_split``), so the direct FRF holds two close modes. A single
   second-order fit then reads the split as extra damping. The two-mode model keeps Table I's
   parameters for the mean mode and adds the split ``e`` (omega_{1,2}^2 = omega^2 (1 +- e), the
   damping ratio kept) and the weight ``w`` of mode 1 (mode 2 has 1 - w).

:func:`fit_rational_z` is the same linear fit for any order: the closed-loop ``G_dx`` of eq. (54).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import logm
from scipy.optimize import least_squares
from scipy.signal import ss2tf

from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.plant import AxisModel, StateSpace
from piezo_scanner.core.rational import RationalZ

VV_KEYS = ("k1", "two_zeta_omega", "omega_sq", "d1")
DV_KEYS = ("c1", "c2", "c3")


# -------------------------------------------------------------------------------------- linear fits
def snr_weight(coherence: np.ndarray, floor: float = 1e-8) -> np.ndarray:
    """1 / the relative standard error of H1 (up to a constant): sqrt(gamma^2 / (1 - gamma^2)).

    Lines where noise dominates count little; a noise-free record (gamma^2 = 1 everywhere) gets
    equal weights."""
    g = np.clip(np.nan_to_num(coherence), 0.0, 1.0)
    return np.sqrt(g / (1.0 - g + floor))


def _sk(
    w: np.ndarray,
    dt: float,
    Hs: list[np.ndarray],
    weights: list[np.ndarray],
    nb: int,
    na: int,
    iterations: int = 12,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Common-denominator SK fit in q = z^-1: H_o(q) = B_o(q) / A(q), A monic. Returns ([b_o],
    a)."""
    q = np.exp(-1j * w * dt)
    Q = q[:, None] ** np.arange(max(nb, na) + 1)[None, :]
    a = np.r_[1.0, np.zeros(na)]
    n_out = len(Hs)
    for _ in range(iterations):
        Aprev = Q[:, : na + 1] @ a
        rows, rhs = [], []
        for o, (H, wt) in enumerate(zip(Hs, weights)):
            s = wt / np.abs(Aprev)
            blocks = [np.zeros((len(w), nb + 1), complex) for _ in range(n_out)]
            blocks[o] = Q[:, : nb + 1] * s[:, None]
            rows.append(np.hstack([-(H * s)[:, None] * Q[:, 1 : na + 1]] + blocks))
            rhs.append(H * s)
        M = np.vstack(rows)
        r = np.concatenate(rhs)
        x = np.linalg.lstsq(
            np.vstack([M.real, M.imag]), np.concatenate([r.real, r.imag]), rcond=None
        )[0]
        a = np.r_[1.0, x[:na]]
    bs = [x[na + o * (nb + 1) : na + (o + 1) * (nb + 1)] for o in range(n_out)]
    return bs, a


def d2c(sys: StateSpace) -> StateSpace:
    """The continuous system whose ZOH discretization is ``sys`` (the principal matrix
    logarithm)."""
    n, m = sys.B.shape
    E = np.eye(n + m)
    E[:n, :n], E[:n, n:] = sys.A, sys.B
    L = np.real(logm(E)) / sys.dt
    return StateSpace(L[:n, :n], L[:n, n:], sys.C, sys.D)


def _tf_ss_z(bs: list[np.ndarray], a: np.ndarray, dt: float) -> StateSpace:
    """A state space (controllable canonical form) of B_o(z^-1)/A(z^-1), numerators of the order
    of A."""
    na = len(a) - 1
    A = np.zeros((na, na))
    A[0, :] = -a[1:]
    A[1:, :-1] = np.eye(na - 1)
    B = np.zeros((na, 1))
    B[0, 0] = 1.0
    C = np.zeros((len(bs), na))
    D = np.zeros((len(bs), 1))
    for o, b in enumerate(bs):
        b = np.r_[b, np.zeros(na + 1 - len(b))]
        D[o, 0] = b[0]
        C[o, :] = b[1:] - b[0] * a[1:]
    return StateSpace(A, B, C, D, dt)


def axis_from_discrete(bs: list[np.ndarray], a: np.ndarray, dt: float, drive: str) -> AxisModel:
    """Table I/II parameters from a discrete second-order fit of (G_vv, G_dv) with one
    denominator."""
    c = d2c(_tf_ss_z(bs, a, dt))
    num, den = ss2tf(c.A, c.B, c.C, c.D)
    den = np.real(den)
    num = np.real(num)
    if den[1] <= 0 or den[2] <= 0:
        raise PiezoScannerError(
            "fit: the identified pole pair is not stable and oscillatory "
            f"(s^2 + {den[1]:.4g} s + {den[2]:.4g}); check the excitation band and the coherence"
        )
    d1 = num[0, 0]
    k1 = num[0, 2] - d1 * den[2]
    return AxisModel(
        drive,
        float(k1),
        float(den[1]),
        float(den[2]),
        float(d1),
        float(num[1, 0]),
        float(num[1, 1]),
        float(num[1, 2]),
    )


# -------------------------------------------------------------------------------------- models
def _tf_eval(sys_d: StateSpace, w: np.ndarray) -> np.ndarray:
    """Frequency response (F, n_out) of a single-input discrete system, via its transfer
    functions."""
    num, den = ss2tf(sys_d.A, sys_d.B, sys_d.C, sys_d.D)
    z = np.exp(1j * w * sys_d.dt)
    return np.stack([np.polyval(n, z) for n in num], axis=1) / np.polyval(den, z)[:, None]


def axis_response(model: AxisModel, w: np.ndarray, dt: float) -> np.ndarray:
    """(F, 2): G_vv and G_dv of the ZOH-sampled axis at w (rad/s)."""
    return _tf_eval(zoh(model.state_space(), dt), w)


def two_mode_response(
    model: AxisModel, split: float, weight: float, w: np.ndarray, dt: float
) -> np.ndarray:
    """(F, 2): ``weight`` x mode 1 + (1 - weight) x mode 2, omega_{1,2}^2 = omega^2 (1 +- split)."""
    h1 = axis_response(model.with_frequency_scaled(math.sqrt(1.0 + split)), w, dt)
    h2 = axis_response(model.with_frequency_scaled(math.sqrt(1.0 - split)), w, dt)
    return weight * h1 + (1.0 - weight) * h2


# -------------------------------------------------------------------------------------- results
@dataclass
class AxisFit:
    """An identified axis: the Table I/II parameters, and how well they fit."""

    model: AxisModel
    quality: dict  # per channel: nrmse_pct, max_rel_err_pct, mean_coherence
    method: str
    split: float | None = None
    weight: float | None = None
    extra: dict = field(default_factory=dict)
    # modes=2: the one second-order mode fitted on the way (the paper's fit)
    one_mode: AxisFit | None = None

    def response(self, w: np.ndarray, dt: float) -> np.ndarray:
        """(len(w), 2): the fitted G_vv, G_dv (or G_qq, G_dq) of the sampled instrument."""
        if self.split is None:
            return axis_response(self.model, w, dt)
        return two_mode_response(self.model, self.split, self.weight, w, dt)

    def as_dict(self) -> dict:
        m = self.model
        vv_name, dv_name = m.channel_names
        out = {
            vv_name: {k: getattr(m, k) for k in VV_KEYS},
            dv_name: {k: getattr(m, k) for k in DV_KEYS},
            "fit_quality": self.quality,
            "method": self.method,
            "drive": m.drive,
        }
        if self.split is not None:
            out["two_mode"] = {"mode_split": self.split, "weight_mode_1": self.weight}
        out.update(self.extra)
        return out


def _quality(H: np.ndarray, Hm: np.ndarray, coh: np.ndarray) -> dict:
    e = Hm - H
    return {
        "nrmse_pct": float(100 * np.linalg.norm(e) / np.linalg.norm(H)),
        "max_rel_err_pct": float(100 * np.max(np.abs(e) / np.abs(H))),
        "mean_coherence": float(np.mean(coh)),
    }


def _params(m: AxisModel) -> np.ndarray:
    return np.array([m.k1, m.two_zeta_omega, m.omega_sq, m.d1, m.c1, m.c2, m.c3])


def _model(p: np.ndarray, drive: str) -> AxisModel:
    return AxisModel(drive, *map(float, p))


def fit_axis(
    w: np.ndarray,
    G_v: np.ndarray,
    G_d: np.ndarray,
    dt: float,
    drive: str = "voltage",
    coh_v: np.ndarray | None = None,
    coh_d: np.ndarray | None = None,
    modes: int = 1,
) -> AxisFit:
    """Fit (G_vv, G_dv) measured at w (rad/s) on the instrument sampled every dt s; d in um per
    drive unit.

    ``modes=2`` refines with the two-mode model (see the module docstring); the one-mode fit it
    starts from is its ``one_mode``."""
    if modes not in (1, 2):
        raise PiezoScannerError(f"parameter 'modes': {modes!r} (accepted: 1 | 2)")
    ok = np.isfinite(G_v) & np.isfinite(G_d) & (np.abs(G_v) > 0) & (np.abs(G_d) > 0)
    if ok.sum() < 8:
        raise PiezoScannerError(f"fit: only {int(ok.sum())} measured lines (accepted: at least 8)")
    w, G_v, G_d = w[ok], G_v[ok], G_d[ok]
    coh_v = np.ones_like(w) if coh_v is None else np.nan_to_num(coh_v[ok])
    coh_d = np.ones_like(w) if coh_d is None else np.nan_to_num(coh_d[ok])
    wv, wd = (
        snr_weight(coh_v) / np.abs(G_v),
        snr_weight(coh_d) / np.abs(G_d),
    )  # relative error, by SNR
    bs, a = _sk(w, dt, [G_v, G_d], [wv, wd], 2, 2)
    start = axis_from_discrete(bs, a, dt, drive)
    p0 = _params(start)
    scale = np.where(np.abs(p0) > 0, np.abs(p0), 1.0)
    # c2 is small against sqrt(omega^2) c1 and c3 / sqrt(omega^2): give it the scale of those
    scale[5] = max(
        scale[5], 1e-3 * (abs(p0[4]) * math.sqrt(abs(p0[2])) + abs(p0[6]) / math.sqrt(abs(p0[2])))
    )

    def resid(x, extra=None):
        m = _model(p0 + x[:7] * scale, drive)
        if extra is None:
            Hm = axis_response(m, w, dt)
        else:
            Hm = two_mode_response(m, x[7], x[8], w, dt)
        r = np.concatenate([(Hm[:, 0] - G_v) * wv, (Hm[:, 1] - G_d) * wd])
        return np.concatenate([r.real, r.imag])

    def fitted(model, method, split=None, weight=None) -> AxisFit:
        f = AxisFit(model, {}, method, split, weight)
        Hm = f.response(w, dt)
        f.quality = {
            "G_v": _quality(G_v, Hm[:, 0], coh_v),
            "G_d": _quality(G_d, Hm[:, 1], coh_d),
            "lines": int(len(w)),
        }
        return f

    sol = least_squares(resid, np.zeros(7), method="lm", x_scale="jac")
    one = fitted(
        _model(p0 + sol.x * scale, drive),
        "second-order: SK linear start, ZOH-exact nonlinear refinement",
    )
    if modes == 1:
        return one
    best = None
    lo = np.r_[np.full(7, -np.inf), 0.0, 0.0]
    hi = np.r_[np.full(7, np.inf), 0.2, 1.0]
    for e0 in (0.002, 0.005, 0.01):
        for w0 in (0.3, 0.7):
            s2 = least_squares(
                lambda x: resid(x, True), np.r_[sol.x, e0, w0], bounds=(lo, hi), x_scale="jac"
            )
            if best is None or s2.cost < best.cost:
                best = s2
    if best.cost < sol.cost:
        two = fitted(
            _model(p0 + best.x[:7] * scale, drive),
            "two modes: SK linear start, ZOH-exact nonlinear refinement",
            float(best.x[7]),
            float(best.x[8]),
        )
    else:  # one mode fits as well: the same fit (its own copy, so that each carries its own extra)
        two = replace(one, quality=dict(one.quality), extra={})
    two.one_mode = one
    return two


# -------------------------------------------------------------------------------------- any order
def fit_rational_z(
    w: np.ndarray, H: np.ndarray, dt: float, order: int = 4, coherence: np.ndarray | None = None
) -> RationalZ:
    """SK fit of B/A with deg B = deg A = order (e.g. the closed loop of plant and PVPF: 4)."""
    ok = np.isfinite(H) & (np.abs(H) > 0)
    w, H = w[ok], H[ok]
    coh = np.ones_like(w) if coherence is None else np.nan_to_num(coherence[ok])
    (b,), a = _sk(w, dt, [H], [snr_weight(coh) / np.abs(H)], order, order)
    m = RationalZ(b, a, dt)
    m.quality = _quality(H, m.response(w), coh)
    m.quality["order"] = order
    m.quality["stable"] = bool(np.all(np.abs(m.poles()) < 1.0))
    return m
