"""The nominal path r_x -> d_x that the feed-forward inverts and the desired d_x scales with
(eqs. 7, 54): its response functions and DC gain per law, and the time the loop takes to settle.
"""

from __future__ import annotations

import copy
import json
import math
import os
from typing import Callable, NamedTuple

import numpy as np

from piezo_scanner.core.closed_loop import interconnect
from piezo_scanner.core.discretize import zoh
from piezo_scanner.core.errors import PiezoScannerError, not_a_file_text
from piezo_scanner.core.plant import StateSpace
from piezo_scanner.core.rational import RationalZ
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import closed_loop_of, loop_law
from piezo_scanner.scan.spec import ScanSpec


def axis_drive_model(cfg: InstrumentConfig) -> StateSpace:
    """The nominal single-axis model from the drive command: [y, d] (V, um), the voltage amplifier's
    gain included."""
    gain = cfg.amp_gain if cfg.drive == "voltage" else 1.0
    ss_c = cfg.axis.state_space()
    return StateSpace(ss_c.A, ss_c.B * gain, ss_c.C, ss_c.D * gain)


class PathModel(NamedTuple):
    """The nominal path r_x -> d_x: its continuous and sampled response functions (w in rad/s ->
    complex; None where the law has no such form) and its DC gain in um per drive unit."""

    continuous: Callable | None
    sampled: Callable | None
    dc_gain: float


def path_models(
    cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None
) -> PathModel:
    """:func:`path_model_of` the law of ``controller``, designed here."""
    law = loop_law(cfg, controller, shift_rad_s, law_params)
    stepped = None
    if law is not None and law.linear_form() is None:
        stepped = stepped_path_of(cfg, law, controller)
    return path_model_of(cfg, law, stepped)


def path_model_of(cfg: InstrumentConfig, law, stepped: tuple[float, float] | None = None):
    """The nominal single-axis path r_x -> d_x closed by the designed ``law`` (None: the open
    loop), a :class:`PathModel`.

    The generator knows the model, not the emulated tube: no coupling, no perturbation. A law
    without a linear form has no response functions (None, None); its DC gain is that of the law
    stepped on the sampled model, ``stepped`` (:func:`stepped_path_of`). A law with a discrete form
    only has no continuous response (None).
    """
    ss_c = axis_drive_model(cfg)
    if law is None:
        cont, samp = ss_c, zoh(ss_c, cfg.dt)
    elif law.linear_form() is None:
        return PathModel(None, None, stepped[0])
    else:
        k_c = law.continuous_form()
        cont = interconnect(ss_c, k_c) if k_c is not None else None
        samp = interconnect(zoh(ss_c, cfg.dt), law.linear_form())

    def resp(sys):
        return None if sys is None else (lambda w: sys.freqresp(w)[:, 1, 0])

    ref = cont if cont is not None else samp
    dc = float(np.real(ref.freqresp(np.array([0.0]))[0, 1, 0]))
    return PathModel(resp(cont), resp(samp), dc)


SETTLE_MAX_S = 20.0  # the longest a stepped law's nominal loop may take to settle (stepped_path), s


def stepped_path(
    cfg: InstrumentConfig, controller: str, shift_rad_s: float, law_params=None
) -> tuple[float, float]:
    """:func:`stepped_path_of` the law of ``controller``, designed here."""
    return stepped_path_of(cfg, loop_law(cfg, controller, shift_rad_s, law_params), controller)


def stepped_path_of(cfg: InstrumentConfig, law, name: str) -> tuple[float, float]:
    """(DC gain of r_x -> d_x in um per drive unit, settling time in s) of a law stepped on the
    nominal single-axis sampled model (no coupling, no rails, no hysteresis) for a unit step of the
    reference: the path the desired d_x scales with, for a law without a linear form. A copy of
    the designed ``law`` (named ``name``) is stepped; ``law`` stays at rest.

    The response counts as settled once a block of 4096 samples stays within 1e-9 of its largest
    swing; the settling time is where it last leaves e^-5 of its largest deviation from its final
    value (five time constants of a decaying exponential)."""
    sys = zoh(axis_drive_model(cfg), cfg.dt)
    A = tuple(map(float, sys.A.ravel()))
    B = tuple(map(float, sys.B.ravel()))
    Cy, Cd = tuple(map(float, sys.C[0])), tuple(map(float, sys.C[1]))
    Dy, Dd = float(sys.D[0, 0]), float(sys.D[1, 0])
    law = copy.deepcopy(law)
    block, cap = 4096, int(SETTLE_MAX_S * cfg.rate_hz)
    out: list[float] = []
    x0 = x1 = 0.0
    u = law.start(1.0)
    while len(out) < cap:
        for _ in range(block):
            y = Cy[0] * x0 + Cy[1] * x1 + Dy * u
            out.append(Cd[0] * x0 + Cd[1] * x1 + Dd * u)
            x0, x1 = A[0] * x0 + A[1] * x1 + B[0] * u, A[2] * x0 + A[3] * x1 + B[1] * u
            u = law.step(y, 1.0)
        d = np.asarray(out)
        if not np.all(np.isfinite(d)):
            break
        last = d[-block:]
        swing = float(np.max(np.abs(d))) or 1.0
        if len(out) >= 2 * block and float(np.ptp(last)) <= 1e-9 * swing:
            final = float(last[-1])
            dev = np.abs(d - final)
            above = np.flatnonzero(dev > math.exp(-5.0) * dev.max()) if dev.max() > 0 else []
            settle = (int(above[-1]) + 1 if len(above) else 0) / cfg.rate_hz
            return final, settle
    raise PiezoScannerError(
        f"parameter 'law': {name} on the nominal model (no rails, no hysteresis) does not "
        f"settle to a DC gain within {SETTLE_MAX_S:g} s of a step of the reference (accepted: a "
        "law under which the nominal loop is stable: the desired d_x scales with its DC gain)"
    )


def load_fitted_model(path: str, dt: float):
    """The closed-loop G_dx fitted by `piezo-scanner identify` (a JSON file), for the shaping of
    eq. (54)."""

    if not path or not os.path.isfile(path):
        raise PiezoScannerError(
            not_a_file_text(
                path or "''",
                "ff_fit_file",
                "the JSON written by `piezo-scanner identify --json` of a closed-loop recording",
                ".json",
            )
        )
    with open(path, encoding="utf-8") as fh:
        try:
            doc = json.load(fh)
        except ValueError as exc:
            raise PiezoScannerError(
                f"parameter 'ff_fit_file': {path} is not JSON ({exc})"
            ) from None
    model = RationalZ.from_dict(doc.get("closed_loop_G_dx", doc) if isinstance(doc, dict) else {})
    if abs(model.dt - dt) > 1e-12 * dt:
        raise PiezoScannerError(
            f"parameter 'ff_fit_file': fitted at {1 / model.dt:g} Hz (accepted: a model "
            f"fitted at the loop rate {1 / dt:g} Hz)"
        )
    return model


def settle_time_s(cfg: InstrumentConfig, spec: ScanSpec) -> float:
    """:func:`settle_time_of` the law of ``spec``'s controller, designed here."""
    law = loop_law(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
    loop = closed_loop_of(cfg, law)
    stepped = stepped_path_of(cfg, law, spec.controller) if loop is None else None
    return settle_time_of(cfg, loop, stepped)


def settle_time_of(cfg: InstrumentConfig, loop, stepped: tuple[float, float] | None) -> float:
    """Five time constants of the slowest pole of the sampled ``loop`` (:func:`closed_loop_of`;
    open loop: 5 / 30.1 s = 166 ms; a law without a linear form, ``loop`` None: the settling of
    ``stepped``, :func:`stepped_path_of`); under charge drive with hysteresis, also five of the
    charge amplifier's leak, tau = 1 / (2 pi f_c) (400 ms at 2 Hz)."""
    if loop is None:
        settle = stepped[1]
    else:
        poles = loop.poles()
        poles = poles[np.abs(poles) > 0]
        rate = -np.log(np.abs(poles)) * cfg.rate_hz  # decay rates, 1/s
        settle = float(5.0 / rate.min())
    extra = 0.0
    if cfg.drive == "charge":
        extra = 5.0 / (2 * math.pi * cfg.charge_f_c_hz) if cfg.hysteresis is not None else 0.0
    return max(settle, extra)
