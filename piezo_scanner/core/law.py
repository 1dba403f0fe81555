"""The control-law interface of the sampled loop (pure, no rclpy): docs/laws.md.

A control law is a class. A run makes one instance, ``Law(cfg, **values)``, which designs itself
from the instrument config ``cfg`` (an
:class:`~piezo_scanner.instrument.instrument.InstrumentConfig`: the nominal axis model ``cfg.axis``
of Table I or II, the loop rate ``cfg.rate_hz``, ``cfg.dt``, the drive, the raw parameters
``cfg.params``) and the values of its own parameters (``PARAMETERS``); each axis steps a copy of
it (``copy.deepcopy``). Then, one sample at a time:

* ``reset()``: the state at rest (the loop calls it when it switches the law on);
* ``start(r)``: the drive of the first sample after a reset, from that sample's reference (default:
  ``r`` itself, ``u = z + r`` with ``z = 0``, eq. 12);
* ``step(v, r)``: the measurement ``v = V_-[k]`` (V, the opposite electrode's voltage, eq. 13) and
  the reference ``r[k + 1]`` in, the drive ``u[k + 1]`` out (V, or the charge unit of Table II).

A law whose drive is ``u = z + r`` with ``z`` the output of a strictly proper discrete linear system
of ``v`` has a linear state-space form (:class:`LinearLaw`): the offline simulator then computes a
linear run by blocks, and the closed-loop feed-forward inverts the loop's model. Any other law is
stepped sample by sample.

A law's parameters are ROS 2 parameters of the controller node and of the raster generator:
``law.<name>`` (or the name given in its :class:`Parameter`), fixed while the node runs, declared
with the description and the range given here.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from piezo_scanner.core.errors import ConfigError, PiezoScannerError
from piezo_scanner.core.plant import StateSpace

LAW_PATH_FORM = "MODULE:CLASS or FILE.py:CLASS of a control law (docs/laws.md)"


@dataclass(frozen=True)
class Parameter:
    """One parameter of a law: its default (a float, int, bool or str: the type it takes), what it
    is with its unit, and for a number the closed range [low, high] it accepts (None: unbounded).
    ``name``: the ROS 2 parameter, when it is not ``law.<key>``."""

    default: float | int | bool | str
    description: str
    low: float | None = None
    high: float | None = None
    name: str = ""


class ControlLaw:
    """The interface (module docstring); a law may subclass it or only have its methods."""

    PARAMETERS: Mapping[str, Parameter] = {}

    def __init__(self, cfg, **values) -> None:
        pass

    def reset(self) -> None:
        """The state at rest."""
        raise NotImplementedError

    def start(self, r: float) -> float:
        """The drive of the first sample after a reset: ``r``."""
        return r

    def step(self, v: float, r: float) -> float:
        """The drive u[k + 1] from the measurement V_-[k] and the reference r[k + 1]."""
        raise NotImplementedError

    def linear_form(self) -> StateSpace | None:
        """The discrete, strictly proper K(z) from v to z with ``u = z + r``, or None (stepped)."""
        return None

    def continuous_form(self) -> StateSpace | None:
        """K(s) of which :meth:`linear_form` is the ZOH, or None."""
        return None

    def summary(self) -> str:
        """One line for the controller node's log."""
        return type(self).__name__


class LinearLaw(ControlLaw):
    """``z[k] = C xc[k]; xc[k + 1] = A xc[k] + B v[k]; u[k] = z[k] + r[k]`` (eqs. 12-13) for the
    discrete controller ``discrete`` (D = 0: the drive of sample k + 1 needs measurements up to k
    only). Plain floats: a state of one or two is unrolled."""

    def __init__(self, discrete: StateSpace, continuous: StateSpace | None = None):
        if np.any(discrete.D):
            raise PiezoScannerError(
                "the loop needs a strictly proper discrete controller (D = 0): use ZOH"
            )
        if discrete.B.shape[1] != 1 or discrete.C.shape[0] != 1:
            raise PiezoScannerError("a linear law has one input (V_-) and one output (z)")
        self.discrete, self.continuous = discrete, continuous
        a, b, c = discrete.A, discrete.B, discrete.C
        self.n = n = a.shape[0]
        if n == 2:
            self._a = (float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1]))
            self._b = (float(b[0, 0]), float(b[1, 0]))
            self._c = (float(c[0, 0]), float(c[0, 1]))
            self.step, self.output = self._step2, self._output2
        elif n == 1:
            self._a1, self._b1, self._c1 = float(a[0, 0]), float(b[0, 0]), float(c[0, 0])
            self.step, self.output = self._step1, self._output1
        else:
            self._rows = [
                ([float(x) for x in a[i]], float(b[i, 0])) for i in range(n)
            ]  # (A row, B) of each state
            self._cn = [float(x) for x in c[0]]
            self.step, self.output = self._stepn, self._outputn
        self.reset()

    def reset(self) -> None:
        """xc = 0."""
        self.x0 = 0.0
        self.x1 = 0.0
        self.x = [0.0] * self.n

    def start(self, r: float) -> float:
        """``z + r`` of the present state (after a reset, ``0.0 + r``)."""
        return self.output() + r

    def linear_form(self) -> StateSpace:
        """The discrete controller it steps."""
        return self.discrete

    def continuous_form(self) -> StateSpace | None:
        """The continuous controller, when the law was given one."""
        return self.continuous

    # --- the unrolled steps ------------------------------------------------------------------
    def _output2(self) -> float:
        return self._c[0] * self.x0 + self._c[1] * self.x1

    def _step2(self, v: float, r: float) -> float:
        a, b, c = self._a, self._b, self._c
        x0, x1 = self.x0, self.x1
        n0 = a[0] * x0 + a[1] * x1 + b[0] * v
        n1 = a[2] * x0 + a[3] * x1 + b[1] * v
        self.x0, self.x1 = n0, n1
        return c[0] * n0 + c[1] * n1 + r

    def _output1(self) -> float:
        return self._c1 * self.x0

    def _step1(self, v: float, r: float) -> float:
        x = self.x0 = self._a1 * self.x0 + self._b1 * v
        return self._c1 * x + r

    def _outputn(self) -> float:
        out = 0.0
        for ci, xi in zip(self._cn, self.x):
            out += ci * xi
        return out

    def _stepn(self, v: float, r: float) -> float:
        x = self.x
        new = []
        for row, bi in self._rows:
            acc = 0.0
            for aij, xj in zip(row, x):
                acc += aij * xj
            new.append(acc + bi * v)
        self.x = new
        return self._outputn() + r


# --- finding a law and its parameters ---------------------------------------------------------


def load_class(path: str, name: str = "law"):
    """The class ``path`` names: ``package.module:Class`` (importable) or ``dir/file.py:Class`` (a
    file, loaded once per process); a ConfigError naming ``name`` otherwise."""
    module, sep, cls_name = str(path).rpartition(":")
    if not sep or not module or not cls_name.isidentifier():
        raise ConfigError(name, f"{path!r} names no class", LAW_PATH_FORM)
    if module.endswith(".py"):
        file = os.path.abspath(module)
        if not os.path.isfile(file):
            raise ConfigError(name, f"{path!r}: no file {file}", LAW_PATH_FORM)
        key = "piezo_scanner_law_" + "".join(ch if ch.isalnum() else "_" for ch in file)
        mod = sys.modules.get(key)
        if mod is None:
            spec = importlib.util.spec_from_file_location(key, file)
            mod = importlib.util.module_from_spec(spec)
            sys.modules[key] = mod
            try:
                spec.loader.exec_module(mod)
            except Exception as exc:  # the user's file: one line, no traceback
                del sys.modules[key]
                raise ConfigError(
                    name, f"{path!r}: loading {file} failed: {_one_line(exc)}", LAW_PATH_FORM
                ) from None
    else:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            raise ConfigError(
                name,
                f"{path!r}: no module {exc.name or module!r} (on sys.path: install it, or give "
                "FILE.py:CLASS)",
                LAW_PATH_FORM,
            ) from None
        except Exception as exc:
            raise ConfigError(
                name, f"{path!r}: importing {module} failed: {_one_line(exc)}", LAW_PATH_FORM
            ) from None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ConfigError(name, f"{path!r}: {module} has no {cls_name}", LAW_PATH_FORM)
    return cls


def check_interface(cls, path: str, name: str = "law") -> None:
    """A ConfigError naming ``name`` when ``cls`` is not a control law: a class with ``reset()``
    and ``step(v, r)``, and PARAMETERS (if any) a map of :class:`Parameter`."""
    accepted = "a class with reset() and step(v, r), PARAMETERS a dict of Parameter (docs/laws.md)"
    if not isinstance(cls, type):
        raise ConfigError(name, f"{path!r} is not a class", accepted)
    for method in ("reset", "step"):
        if not callable(getattr(cls, method, None)) or getattr(cls, method) in (
            ControlLaw.reset,
            ControlLaw.step,
        ):
            raise ConfigError(
                name, f"{path!r} is not a control law: it has no {method}() method", accepted
            )
    params = getattr(cls, "PARAMETERS", {})
    if not isinstance(params, Mapping) or not all(
        isinstance(k, str) and k.isidentifier() and isinstance(p, Parameter)
        for k, p in params.items()
    ):
        raise ConfigError(name, f"{path!r}: PARAMETERS is not a dict of Parameter", accepted)
    for key, p in params.items():
        if not isinstance(p.default, (bool, int, float, str)):
            raise ConfigError(
                name, f"{path!r}: parameter {key!r} has a default of no ROS 2 type", accepted
            )


def ros_name(key: str, p: Parameter) -> str:
    """The ROS 2 parameter of the law parameter ``key``."""
    return p.name or f"law.{key}"


def law_values(cls, given: Mapping[str, Any], path: str = "") -> dict[str, Any]:
    """The values of the law's parameters by key: ``given`` (by ROS 2 name: ``law.gain``), else the
    default; checked for type and range. A ``law.*`` name in ``given`` that the law does not have is
    refused: a ConfigError names the parameter and what is accepted."""
    params: Mapping[str, Parameter] = getattr(cls, "PARAMETERS", {})
    names = {ros_name(k, p): k for k, p in params.items()}
    for full in given:
        if full.startswith("law.") and full not in names:
            known = ", ".join(sorted(n for n in names if n.startswith("law."))) or "none"
            raise ConfigError(
                full,
                f"unknown parameter of the law {path or cls.__name__}",
                f"its parameters: {known}",
            )
    out = {}
    for full, key in names.items():
        p = params[key]
        out[key] = check_value(full, given.get(full, p.default), p)
    return out


def check_value(name: str, value: Any, p: Parameter) -> Any:
    """``value`` of the parameter ``name`` as its default's type, in its range; a ConfigError."""
    d = p.default
    accepted = accepted_text(p)
    if isinstance(d, bool):
        if not isinstance(value, bool):
            raise ConfigError(name, f"{value!r} is not a bool", accepted)
        return value
    if isinstance(d, str):
        if not isinstance(value, str):
            raise ConfigError(name, f"{value!r} is not a string", accepted)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, f"{value!r} is not a number", accepted)
    if isinstance(d, int) and not float(value).is_integer():
        raise ConfigError(name, f"{value!r} is not a whole number", accepted)
    value = int(value) if isinstance(d, int) else float(value)
    if not math.isfinite(value):
        raise ConfigError(name, f"{value!r} is not finite", accepted)
    if (p.low is not None and value < p.low) or (p.high is not None and value > p.high):
        raise ConfigError(name, f"out of range: {value:g}", accepted)
    return value


def accepted_text(p: Parameter) -> str:
    """What the parameter accepts, as the refusals say it."""
    d = p.default
    kind = (
        "a bool"
        if isinstance(d, bool)
        else "a string"
        if isinstance(d, str)
        else "a whole number"
        if isinstance(d, int)
        else "a number"
    )
    if p.low is not None or p.high is not None:
        lo = "-inf" if p.low is None else f"{p.low:g}"
        hi = "inf" if p.high is None else f"{p.high:g}"
        kind = f"{kind} in [{lo}, {hi}]"
    return f"{kind}: {p.description}"


def make_law(cls, cfg, values: Mapping[str, Any], path: str = "", name: str = "law"):
    """``cls(cfg, **values)``: one axis's law, designed; an error of its design as one line naming
    ``name`` (a PiezoScannerError of the law passes as it is)."""
    try:
        return cls(cfg, **values)
    except PiezoScannerError:
        raise
    except Exception as exc:  # the user's law: one line, no traceback
        raise ConfigError(
            name,
            f"{path or cls.__name__}: designing it failed: {_one_line(exc)}",
            "a law that designs itself from the config and its parameters (docs/laws.md)",
        ) from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
