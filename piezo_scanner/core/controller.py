"""The control laws of the sampled loop, one sample at a time, on both axes.

The loop's laws follow the interface of :mod:`piezo_scanner.core.law`. Three are built in, each a
:class:`~piezo_scanner.core.law.LinearLaw` designed from the nominal axis model and ZOH-discretized
at the loop rate:

* ``pvpf``: the PVPF controller of :mod:`piezo_scanner.core.pvpf` (eqs. 11, 29-38), the open-loop
  poles shifted by ``controller.shift_rad_s`` (eq. 52);
* ``ppf``: the same with Gamma1 = 0;
* ``irc``: integral resonant control (:mod:`piezo_scanner.core.irc`), parameters ``law.*``.

The ZOH form of a strictly proper K(s) is strictly proper, ``z[k] = C xc[k]``: the drive for sample
k needs only measurements up to k-1, so the lock-step loop has no algebraic loop. Each axis has its
own law; both have the same design (the tube is symmetric, Section II). The loop is
``u[k] = z[k] + r[k]`` (12) with ``v = V_-`` (13). Any other law is named by its class,
``MODULE:CLASS`` or ``FILE.py:CLASS`` (docs/laws.md).
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.core.irc import design_irc
from piezo_scanner.core.law import (
    LAW_PATH_FORM,
    LinearLaw,
    Parameter,
    check_interface,
    law_values,
    load_class,
    make_law,
)
from piezo_scanner.core.plant import AxisModel, StateSpace
from piezo_scanner.core.pvpf import PVPFDesign, design, shifted_poles

BUILTIN = ("pvpf", "ppf", "irc")
MODES = ("off",) + BUILTIN

SHIFT = Parameter(
    2000.0,
    "open-loop poles shifted left by this much, as a double pair, rad/s (eq. 52)",
    1.0,
    1.0e5,
    name="controller.shift_rad_s",
)


class PVPFLaw(LinearLaw):
    """PVPF, eqs. (11)-(13) and (29)-(38): K(s) = (Gamma1 s + Gamma2) / (s^2 + 2 xi omega_c s +
    omega_c^2), for the open-loop pole pair shifted by ``shift_rad_s`` as a double pair (eq. 52)."""

    KIND = "pvpf"
    PARAMETERS = {"shift_rad_s": SHIFT}

    def __init__(self, cfg, shift_rad_s: float = 2000.0):
        self.design = design(cfg.axis, self.KIND, shifted_poles(cfg.axis, shift_rad_s))
        cont = self.design.state_space()
        super().__init__(zoh(cont, cfg.dt), cont)

    def summary(self) -> str:
        """K(s) and the loop rate."""
        d = self.design
        return (
            f"{d.kind.upper()} K(s) = ({d.gamma1:.5g} s + {d.gamma2:.5g}) / (s^2 + "
            f"{d.two_xi_omega_c:.5g} s + {d.omega_c_sq:.5g})"
        )


class PPFLaw(PVPFLaw):
    """PPF: PVPF with Gamma1 = 0 (:func:`piezo_scanner.core.pvpf.design_ppf`)."""

    KIND = "ppf"


class IRCLaw(LinearLaw):
    """Integral resonant control, K(s) = Gamma / (s - Gamma D) (:mod:`piezo_scanner.core.irc`)."""

    PARAMETERS = {
        "feedthrough_factor": Parameter(
            2.0,
            "IRC: the feed-through added to the collocated channel is D = -f G(0), f this factor "
            "(> 1: the zeros of G + D below its poles; the loop's DC gain from r to u is "
            "f / (f - 1))",
            1.1,
            100.0,
        ),
        "gain_rad_s": Parameter(
            0.0,
            "IRC: the integral gain Gamma of Gamma / s on G + D, rad/s; 0: the gain of the "
            "largest damping ratio of the root locus",
            0.0,
            1.0e7,
        ),
    }

    def __init__(self, cfg, feedthrough_factor: float = 2.0, gain_rad_s: float = 0.0):
        self.design = design_irc(cfg.axis, feedthrough_factor, gain_rad_s)
        cont = self.design.state_space()
        super().__init__(zoh(cont, cfg.dt), cont)

    def summary(self) -> str:
        """K(s), D and the damping ratio of the design."""
        d = self.design
        return (
            f"IRC K(s) = {d.gamma:.5g} / (s + {-d.gamma * d.D:.5g}) (D = {d.D:.5g}, Gamma = "
            f"{d.gamma:.5g} rad/s, damping ratio {d.damping_ratio:.3f})"
        )


LAWS = {"pvpf": PVPFLaw, "ppf": PPFLaw, "irc": IRCLaw}


def law_class(kind: str, name: str = "law"):
    """The law class ``kind`` names: pvpf | ppf | irc, or MODULE:CLASS / FILE.py:CLASS (checked
    against the interface); a ConfigError naming ``name`` otherwise."""
    if kind in LAWS:
        return LAWS[kind]
    if ":" not in str(kind):
        from piezo_scanner.core.errors import ConfigError

        raise ConfigError(
            name, f"unknown value {kind!r}", f"{' | '.join(MODES)}, or {LAW_PATH_FORM}"
        )
    cls = load_class(kind, name)
    check_interface(cls, kind, name)
    return cls


def values_of(cls, shift_rad_s: float = 2000.0, law_params: Mapping[str, Any] | None = None):
    """The law's parameter values by ROS 2 name, from a scan's ``shift_rad_s`` and its ``law.*``
    values (``law_params``: names without the ``law.`` prefix)."""
    given: dict[str, Any] = {f"law.{k}": v for k, v in (law_params or {}).items()}
    if any(p.name == SHIFT.name for p in getattr(cls, "PARAMETERS", {}).values()):
        given[SHIFT.name] = shift_rad_s
    return given


def law_factory(
    cfg,
    kind: str,
    shift_rad_s: float = 2000.0,
    law_params: Mapping[str, Any] | None = None,
    given: Mapping[str, Any] | None = None,
    name: str = "law",
):
    """A function that makes one axis's law (None for 'off'), its parameters checked once:
    ``given`` by ROS 2 name, else from ``shift_rad_s`` and ``law_params``."""
    if kind == "off":
        return None
    cls = law_class(kind, name)
    values = law_values(
        cls, values_of(cls, shift_rad_s, law_params) if given is None else given, kind
    )
    return lambda: make_law(cls, cfg, values, kind, name)


class LoopController:
    """Both axes' laws; switchable at a sample boundary between off (``u = r``) and on (the laws
    reset on switching on)."""

    def __init__(self, laws=None, dt: float | None = None, enabled: bool = True):
        """``laws``: a pair of laws (x, y), a function that makes one (called once, the y axis
        stepping a copy of its law), a PVPFDesign (ZOH at ``dt``), or None (no controller)."""
        self.design = laws if isinstance(laws, PVPFDesign) else None
        if isinstance(laws, PVPFDesign):
            ss = zoh(laws.state_space(), dt)
            laws = (LinearLaw(ss, laws.state_space()), LinearLaw(ss, laws.state_space()))
        elif callable(laws):
            law = laws()
            laws = None if law is None else (law, copy.deepcopy(law))
        self.axes = list(laws) if laws else []
        if self.axes and self.design is None:
            self.design = getattr(self.axes[0], "design", None)
        self.enabled = bool(self.axes) and enabled
        if self.axes:
            self._start = (self.axes[0].start, self.axes[1].start)
            self._step = (self.axes[0].step, self.axes[1].step)
            self.reset()

    def set_enabled(self, on: bool) -> None:
        """Switch on (from rest) or off."""
        if on and not self.axes:
            raise PiezoScannerError(
                "parameter 'controller': no controller was designed (controller type 'off')"
            )
        if on and not self.enabled:
            self.reset()
        self.enabled = on

    def start(self, r_x: float, r_y: float) -> tuple[float, float]:
        """The drives of the first sample after a reset (or with the laws off: the references)."""
        if not self.enabled:
            return 0.0 + r_x, 0.0 + r_y
        return self._start[0](r_x), self._start[1](r_y)

    def step(self, v_x: float, v_y: float, r_x: float, r_y: float) -> tuple[float, float]:
        """The drives u[k + 1] from the measurements V_x-[k], V_y-[k] and the references
        r[k + 1]."""
        if not self.enabled:
            return 0.0 + r_x, 0.0 + r_y
        sx, sy = self._step
        return sx(v_x, r_x), sy(v_y, r_y)

    def reset(self) -> None:
        """Both laws at rest."""
        for a in self.axes:
            a.reset()

    def discrete(self) -> StateSpace | None:
        """The laws' discrete linear form, or None (no controller, or a law without one)."""
        return self.axes[0].linear_form() if self.axes else None

    def summary(self) -> str:
        """The law's line for the log."""
        return self.axes[0].summary() if self.axes else "no controller"


def design_for(axis: AxisModel, mode: str, shift_rad_s: float = 2000.0) -> PVPFDesign | None:
    """The PVPF or PPF controller of ``mode`` for the nominal axis model, poles shifted by
    ``shift_rad_s`` (eq. 52); None for 'off'."""
    if mode not in ("off", "pvpf", "ppf"):
        raise PiezoScannerError(
            f"parameter 'controller': unknown value {mode!r} (accepted: off | pvpf | ppf)"
        )
    if mode == "off":
        return None
    return design(axis, mode, shifted_poles(axis, shift_rad_s))
