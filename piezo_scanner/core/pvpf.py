"""PVPF (and PPF) controller design by pole placement, eqs. (12)-(50).

The controller, eq. (11), driven by the plant output ``v = y`` (13) and fed back
positively, ``u = z + r`` (12):

    zddot + 2 xi omega_c zdot + omega_c^2 z = Gamma1 vdot + Gamma2 v
    K(s) = (Gamma1 s + Gamma2) / (s^2 + 2 xi omega_c s + omega_c^2)

The closed-loop characteristic polynomial (26) is matched to the desired one
(28), ``s^4 + K1 s^3 + K2 s^2 + K3 s + K4``, by eqs. (29)-(36); eqs. (37)-(38)
give the controller's own damping and frequency, which must stay positive,
(39)-(40), or equivalently the linear inequalities (41)-(42) in K1..K4.

PPF is the special case ``Gamma1 = 0``. It has three free parameters for four
poles, so it reaches only the pole sets whose coefficients satisfy
``K3 = 2 zeta omega * w1^2 + (K1 - 2 zeta omega) * omega^2`` with
``w1^2 = K2 - omega^2 - 2 zeta omega (K1 - 2 zeta omega)``: a three-dimensional
family. The paper's double pair (52) is not in it. :func:`design_ppf` matches
K1, K2 and K4 and lets K3 fall where it must; its real poles come from the
interconnection (see :mod:`piezo_scanner.core.closed_loop`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from piezo_scanner.core.errors import InfeasibleDesign, PiezoScannerError
from piezo_scanner.core.plant import AxisModel, StateSpace


@dataclass(frozen=True)
class PVPFDesign:
    """The result of the pole placement: eqs. (29)-(38)."""

    kind: str  # "pvpf" or "ppf"
    requested_poles: tuple[complex, ...]
    K: tuple[float, float, float, float]  # K1..K4 of eq. (28)
    two_xi1_omega1: float  # eq. (33), rad/s
    omega1_sq: float  # eq. (34), rad^2/s^2
    gamma1: float  # eq. (35)
    gamma2: float  # eq. (36)
    two_xi_omega_c: float  # eq. (37), rad/s
    omega_c_sq: float  # eq. (38), rad^2/s^2

    @property
    def omega_c(self) -> float:
        """Controller natural frequency, rad/s."""
        return math.sqrt(self.omega_c_sq)

    @property
    def xi(self) -> float:
        """Controller damping ratio."""
        return self.two_xi_omega_c / (2.0 * self.omega_c)

    @property
    def num(self) -> np.ndarray:
        """K(s) numerator, descending powers of s."""
        return np.array([self.gamma1, self.gamma2])

    @property
    def den(self) -> np.ndarray:
        return np.array([1.0, self.two_xi_omega_c, self.omega_c_sq])

    def K_of_s(self, s: np.ndarray | complex) -> np.ndarray:
        s = np.asarray(s, complex)
        return (self.gamma1 * s + self.gamma2) / (s * s + self.two_xi_omega_c * s + self.omega_c_sq)

    def state_space(self):
        """Controller in controllable form: states [z, zdot]-like; input v = y; output z."""

        A = np.array([[0.0, 1.0], [-self.omega_c_sq, -self.two_xi_omega_c]])
        B = np.array([[0.0], [1.0]])
        C = np.array([[self.gamma2, self.gamma1]])
        D = np.zeros((1, 1))
        return StateSpace(A, B, C, D)


def poly_from_poles(poles: Sequence[complex]) -> tuple[float, float, float, float]:
    """K1..K4 of eq. (28) from four poles closed under conjugation."""
    poles = np.asarray(poles, complex)
    coeffs = np.poly(poles)
    return tuple(float(c) for c in coeffs[1:].real)  # type: ignore[return-value]


def check_pole_request(poles: Sequence[complex]) -> tuple[complex, ...]:
    """Four finite poles, closed under complex conjugation; a PiezoScannerError otherwise."""
    poles = tuple(complex(p) for p in poles)
    if len(poles) != 4:
        raise PiezoScannerError(
            f"parameter 'poles': {len(poles)} given (accepted: exactly 4 closed-loop poles, rad/s)"
        )
    for p in poles:
        if not (math.isfinite(p.real) and math.isfinite(p.imag)):
            raise PiezoScannerError(
                f"parameter 'poles': {p} is not finite (accepted: finite complex numbers, rad/s)"
            )
    remaining = list(poles)
    while remaining:
        p = remaining.pop(0)
        if abs(p.imag) <= 1e-9 * max(1.0, abs(p)):
            continue
        match = min(
            range(len(remaining)), key=lambda i: abs(remaining[i] - p.conjugate()), default=None
        )
        if match is None or abs(remaining[match] - p.conjugate()) > 1e-6 * max(1.0, abs(p)):
            raise PiezoScannerError(
                f"parameter 'poles': {p} has no conjugate partner (accepted: a set closed under "
                "conjugation)"
            )
        remaining.pop(match)
    return poles


def shifted_poles(plant: AxisModel, shift_rad_s: float) -> tuple[complex, ...]:
    """The open-loop pole pair moved left by ``shift_rad_s``, as a double pair: eq. (52) / (66)."""
    if not (math.isfinite(shift_rad_s) and shift_rad_s > 0):
        raise PiezoScannerError(
            f"parameter 'shift': {shift_rad_s} (accepted: a finite number > 0 rad/s)"
        )
    p = plant.poles()
    p_up = p[np.argmax(p.imag)] - shift_rad_s
    return (p_up, p_up.conjugate(), p_up, p_up.conjugate())


def describe_request(poles: Sequence[complex]) -> str:
    return "[" + ", ".join(f"{p.real:.6g}{p.imag:+.6g}j" for p in poles) + "]"


def design_pvpf(plant: AxisModel, poles: Sequence[complex]) -> PVPFDesign:
    """PVPF pole placement, eqs. (29)-(38), checked against (39)-(40) and (41)-(42)."""
    poles = check_pole_request(poles)
    K1, K2, K3, K4 = poly_from_poles(poles)
    a, w2, psi, d = plant.two_zeta_omega, plant.omega_sq, plant.Psi, plant.d
    two_xi1_omega1 = K1 - a  # (33)
    omega1_sq = K2 - w2 - a * (K1 - a)  # (34)
    gamma1 = (omega1_sq * a + w2 * two_xi1_omega1 - K3) / psi  # (35)
    gamma2 = (omega1_sq * w2 - K4) / psi  # (36)
    two_xi_omega_c = two_xi1_omega1 + gamma1 * d  # (37)
    omega_c_sq = omega1_sq + gamma2 * d  # (38)
    design = PVPFDesign(
        "pvpf",
        poles,
        (K1, K2, K3, K4),
        two_xi1_omega1,
        omega1_sq,
        gamma1,
        gamma2,
        two_xi_omega_c,
        omega_c_sq,
    )
    _check_constraints(plant, design)
    return design


def linear_constraint_coefficients(plant: AxisModel) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(a1..a4) of (43)-(46) and (b1..b4) of (47)-(50).

    (41): a1 K1 + a2 K2 + a3 K3 > a4  <=>  2 xi omega_c > 0   (39)
    (42): b1 K1 + b2 K2 + b3 K4 > b4  <=>  omega_c^2 > 0      (40)
    """
    a, w2, psi, d = plant.two_zeta_omega, plant.omega_sq, plant.Psi, plant.d
    r = d / psi
    a1 = 1.0 + r * (w2 - a * a)  # (43)
    a2 = r * a  # (44)
    a3 = -r  # (45)
    a4 = a + r * a * (2.0 * w2 - a * a)  # (46)
    g = 1.0 + r * w2
    b1 = -a * g  # (47)
    b2 = g  # (48)
    b3 = -r  # (49)
    b4 = (w2 - a * a) * g  # (50): w^2 - (2 zeta w)^2 + (d/Psi)(w^4 - (2 zeta w)^2 w^2)
    return (a1, a2, a3, a4), (b1, b2, b3, b4)


def _check_constraints(plant: AxisModel, design: PVPFDesign) -> None:
    req = describe_request(design.requested_poles)
    K1, K2, K3, K4 = design.K
    (a1, a2, a3, a4), (b1, b2, b3, b4) = linear_constraint_coefficients(plant)
    if not design.two_xi_omega_c > 0:
        raise InfeasibleDesign(
            "(39)/(41)",
            req,
            f"the controller damping 2*xi*omega_c = {design.two_xi_omega_c:.6g} rad/s must be > 0 "
            f"(a1*K1 + a2*K2 + a3*K3 = {a1 * K1 + a2 * K2 + a3 * K3:.6g} must exceed a4 = "
            f"{a4:.6g}); the controller itself would be unstable; move the requested poles (their "
            "sum sets K1, eq. 29).",
        )
    if not design.omega_c_sq > 0:
        raise InfeasibleDesign(
            "(40)/(42)",
            req,
            f"the controller frequency squared omega_c^2 = {design.omega_c_sq:.6g} rad^2/s^2 must "
            f"be > 0 (b1*K1 + b2*K2 + b3*K4 = {b1 * K1 + b2 * K2 + b3 * K4:.6g} must exceed b4 = "
            f"{b4:.6g}). Ask for poles nearer the open-loop ones.",
        )


def design_ppf(plant: AxisModel, poles: Sequence[complex]) -> PVPFDesign:
    """PPF (Gamma1 = 0): match K1, K2 and K4 of the request; K3 is then fixed by the structure.

    The achieved poles differ from the request unless it lies in the PPF family (module docstring).
    The controller must still satisfy (39)-(40).
    """
    poles = check_pole_request(poles)
    K1, K2, _K3, K4 = poly_from_poles(poles)
    a, w2, psi, d = plant.two_zeta_omega, plant.omega_sq, plant.Psi, plant.d
    two_xi1_omega1 = K1 - a
    omega1_sq = K2 - w2 - a * (K1 - a)
    gamma2 = (omega1_sq * w2 - K4) / psi
    K3_ach = a * omega1_sq + two_xi1_omega1 * w2
    design = PVPFDesign(
        "ppf",
        poles,
        (K1, K2, K3_ach, K4),
        two_xi1_omega1,
        omega1_sq,
        0.0,
        gamma2,
        two_xi1_omega1,
        omega1_sq + gamma2 * d,
    )
    _check_constraints(plant, design)
    return design


def design(plant: AxisModel, kind: str, poles: Sequence[complex]) -> PVPFDesign:
    if kind == "pvpf":
        return design_pvpf(plant, poles)
    if kind == "ppf":
        return design_ppf(plant, poles)
    raise PiezoScannerError(
        f"parameter 'controller': unknown value {kind!r} (accepted: pvpf | ppf)"
    )
