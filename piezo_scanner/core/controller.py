"""The PVPF (or PPF) controller run in the sampled loop, one sample at a time, on both axes.

The design of :mod:`piezo_scanner.core.pvpf` is ZOH-discretized at the loop rate. The ZOH form of a
strictly proper K(s) is strictly proper, ``z[k] = C xc[k]``: the drive for sample k needs only
measurements up to k-1, so the lock-step loop has no algebraic loop. Each axis has its own
controller; both use the same design (the tube is symmetric, Section II). The loop is
``u[k] = z[k] + r[k]`` (12) with ``v = V_-`` (13).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.plant import AxisModel, StateSpace
from piezo_scanner.core.pvpf import PVPFDesign, design, shifted_poles

MODES = ("off", "pvpf", "ppf")


@dataclass
class AxisController:
    """z[k] = C xc[k]; xc[k+1] = A xc[k] + B v[k]. Plain floats."""

    sys: StateSpace

    def __post_init__(self):
        if np.any(self.sys.D):
            raise PiezoScannerError(
                "the loop needs a strictly proper discrete controller (D = 0): use ZOH"
            )
        a, b, c = self.sys.A, self.sys.B, self.sys.C
        self._a = (float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1]))
        self._b = (float(b[0, 0]), float(b[1, 0]))
        self._c = (float(c[0, 0]), float(c[0, 1]))
        self.reset()

    def reset(self) -> None:
        self.x0 = 0.0
        self.x1 = 0.0

    def output(self) -> float:
        return self._c[0] * self.x0 + self._c[1] * self.x1

    def update(self, v: float) -> None:
        a, b = self._a, self._b
        x0, x1 = self.x0, self.x1
        self.x0 = a[0] * x0 + a[1] * x1 + b[0] * v
        self.x1 = a[2] * x0 + a[3] * x1 + b[1] * v


class LoopController:
    """Both axes; switchable at a sample boundary between off and on (state reset on switching
    on)."""

    def __init__(self, design_: PVPFDesign | None, dt: float, enabled: bool = True):
        self.design = design_
        self.dt = dt
        self.axes = (
            [AxisController(zoh(design_.state_space(), dt)) for _ in range(2)] if design_ else []
        )
        self.enabled = bool(design_) and enabled

    def set_enabled(self, on: bool) -> None:
        if on and not self.axes:
            raise PiezoScannerError(
                "parameter 'controller': no controller was designed (controller type 'off')"
            )
        if on and not self.enabled:
            for a in self.axes:
                a.reset()
        self.enabled = on

    def outputs(self) -> tuple[float, float]:
        """z[k] for both axes."""
        if not self.enabled:
            return 0.0, 0.0
        return self.axes[0].output(), self.axes[1].output()

    def update(self, v_x: float, v_y: float) -> None:
        """Take the measurements V_x-[k], V_y-[k]."""
        if self.enabled:
            self.axes[0].update(v_x)
            self.axes[1].update(v_y)

    def reset(self) -> None:
        for a in self.axes:
            a.reset()

    def discrete(self) -> StateSpace | None:
        return self.axes[0].sys if self.axes else None


def design_for(axis: AxisModel, mode: str, shift_rad_s: float = 2000.0) -> PVPFDesign | None:
    """The controller of ``mode`` for the nominal axis model, poles shifted by ``shift_rad_s``
    (eq. 52)."""
    if mode not in MODES:
        raise PiezoScannerError(
            f"parameter 'controller': unknown value {mode!r} (accepted: {' | '.join(MODES)})"
        )
    if mode == "off":
        return None
    return design(axis, mode, shifted_poles(axis, shift_rad_s))
