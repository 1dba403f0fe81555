"""The scan's node parameters, declared once (pure, no rclpy).

Each :class:`~piezo_scanner.core.node_param.NodeParam` names a ROS 2 parameter of the nodes, the
:class:`~piezo_scanner.instrument.spec.ScanSpec` field it carries, its description (with unit),
its range or choices, and whether it may be set while the loop runs. The nodes' defaults and
descriptors (:mod:`piezo_scanner.ros.parameters`), the overrides that make the graph run a spec
(:func:`overrides`), and the spec of a node's parameters (:func:`spec_from_params`) are computed
from :data:`PARAMS`.

The special cases of the mapping:

* ``scan.duration_s`` 0: scan until stopped (the node default; ScanSpec's 0.25 s is the offline
  run's);
* ``scan.frame_s`` 0: ``frame_s`` None (the y ramp's period is the scan's duration);
* ``controller.type``, ``law`` and ``controller.enabled`` carry ``controller``: 'off' is a
  disabled PVPF design; ``law``, when set, names the law in place of ``controller.type`` (a built-in
  name or a law's class, MODULE:CLASS / FILE.py:CLASS);
* ``law.NAME`` carry ``law_params[NAME]``: the parameters of the law in force, declared by the nodes
  once they know the law (:mod:`piezo_scanner.core.law`);
* ``scan.block_size`` and ``scan.lead_blocks`` are the generator's alone (no ScanSpec field);
* ``inject.*`` carry ``inject[name]``: the plant's injected imperfections over the config's
  (:mod:`piezo_scanner.instrument.injection`).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Mapping

from piezo_scanner.core.controller import MODES
from piezo_scanner.core.node_param import NodeParam
from piezo_scanner.scan.excitation import AXES
from piezo_scanner.scan.spec import FEEDFORWARDS, FF_MODELS, WAVEFORMS, ScanSpec

ENDLESS_DURATION_S = 1.0e6  # the ScanSpec duration of an endless scan (scan.duration_s 0), s

_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(ScanSpec)}


def _encode(p: NodeParam, value: Any) -> Any:
    """A ScanSpec field's value as the node parameter ``p`` (frame_s None: 0.0)."""
    if p.field == "frame_s":
        return float(value or 0.0)
    if isinstance(value, bool) or isinstance(value, str):
        return value
    if isinstance(value, int) and isinstance(_FIELD_DEFAULTS.get(p.field), int):
        return int(value)
    return float(value)


def _spec_default(p: NodeParam) -> NodeParam:
    """``p`` with ScanSpec's own default of its field, encoded as the node parameter, where it has
    no default of its own (one of its own: ``differs`` says why, when it carries a field)."""
    if p.default is not None or p.field is None:
        return p
    return dataclasses.replace(p, default=_encode(p, _FIELD_DEFAULTS[p.field]))


PARAMS: tuple[NodeParam, ...] = tuple(
    _spec_default(p)
    for p in (
        NodeParam(
            name="perturb",
            field="perturb",
            text="added mass: resonance frequency times this factor (Figs. 9, 17)",
            low=0.5,
            high=1.5,
        ),
        NodeParam(
            name="controller.type",
            field="controller",
            text="the controller designed at start ('off' with "
            "controller.enabled: false is ScanSpec's controller 'off')",
            choices=MODES,
        ),
        NodeParam(
            name="law",
            text="the control law, in place of controller.type: pvpf | ppf | irc, or a law's class "
            "MODULE:CLASS (importable) or FILE.py:CLASS; its parameters are law.* (docs/laws.md); "
            "'': controller.type's",
            default="",
        ),
        NodeParam(
            name="controller.enabled",
            text="controller in the loop (switchable at run time, at a sample boundary)",
            settable=True,
            default=True,
        ),
        NodeParam(
            name="controller.shift_rad_s",
            field="shift_rad_s",
            text="PVPF and PPF: open-loop poles shifted left by this much, as a double pair, rad/s "
            "(eq. 52)",
            low=1.0,
            high=1.0e5,
        ),
        NodeParam(
            name="scan.amplitude",
            field="amplitude",
            text="x triangle amplitude, V (uC under charge drive); a run-time change "
            "is refused when the drive it needs would reach the rails (docs/parameters.md)",
            low=0.0,
            high=2000.0,
            settable=True,
        ),
        NodeParam(
            name="scan.frequency_hz",
            field="frequency_hz",
            text="x scan frequency, Hz; must divide the loop rate",
            low=0.01,
            high=5000.0,
        ),
        NodeParam(
            name="scan.y_amplitude",
            field="y_amplitude",
            text="slow y axis: ramps between -A and +A, up then down, from 0, V "
            "(uC); a run-time change is refused when the drive would reach the rails",
            low=0.0,
            high=2000.0,
            settable=True,
        ),
        NodeParam(
            name="scan.frame_s",
            field="frame_s",
            text="period of the slow y axis (a frame up and a frame down), s (0: the duration)",
            low=0.0,
            high=1.0e6,
        ),
        NodeParam(
            name="scan.duration_s",
            field="duration_s",
            text="scan length, s (0: scan until stopped)",
            low=0.0,
            high=1.0e6,
            default=0.0,
            differs="a node scans until stopped; an offline run is 0.25 s",
        ),
        NodeParam(
            name="scan.waveform",
            field="waveform",
            text="the reference's shape (sweep and multisine: FRF experiments, no ramp)",
            choices=WAVEFORMS,
        ),
        NodeParam(
            name="scan.band_low_hz",
            field="band_low_hz",
            text="sweep/multisine: lowest frequency, Hz",
            low=0.0,
            high=1.0e6,
        ),
        NodeParam(
            name="scan.band_high_hz",
            field="band_high_hz",
            text="sweep/multisine: highest frequency, Hz (at most half the loop rate)",
            low=0.0,
            high=1.0e6,
        ),
        NodeParam(
            name="scan.excite",
            field="excite",
            text="sweep/multisine: the electrodes driven (xy: multisine, alternate lines)",
            choices=AXES,
        ),
        NodeParam(
            name="scan.period_samples",
            field="period_samples",
            text="sweep/multisine: period in samples; FRF lines every loop rate / period Hz",
            low=64,
            high=4194304,
        ),
        NodeParam(
            name="scan.ff_fit_file",
            field="ff_fit_file",
            text="ff_model fitted: JSON of `piezo-scanner identify` with the closed-loop G_dx (eq. "
            "54)",
        ),
        NodeParam(
            name="scan.feedforward",
            field="feedforward",
            text="input shaping (eqs. 7, 54); switchable at run time (refused "
            "when the drive would reach the rails)",
            choices=FEEDFORWARDS,
            settable=True,
        ),
        NodeParam(
            name="scan.ff_model",
            field="ff_model",
            text="the model the shaping inverts (fitted: scan.ff_fit_file)",
            choices=FF_MODELS,
        ),
        NodeParam(
            name="scan.harmonics",
            field="harmonics",
            text="feed-forward: odd harmonics in the finite sum of eq. (7) (0: all below Nyquist)",
            low=0,
            high=100000,
        ),
        NodeParam(
            name="scan.block_size",
            text="samples per reference block",
            low=16,
            high=100000,
            default=1000,
        ),
        NodeParam(
            name="scan.lead_blocks",
            text="blocks published ahead of the loop",
            low=2,
            high=1000,
            default=4,
        ),
    )
)
BY_NAME = {p.name: p for p in PARAMS}
SETTABLE = tuple(p.name for p in PARAMS if p.settable)


def defaults() -> dict[str, Any]:
    """Every parameter of :data:`PARAMS` with the node's default."""
    return {p.name: p.default for p in PARAMS}


def overrides(spec: ScanSpec, duration_s: float | None = None) -> dict[str, Any]:
    """The node parameters that carry ``spec`` (every :data:`PARAMS` entry with a ScanSpec field,
    and ``controller.enabled``); ``duration_s``: the scan's length instead of ``spec.duration_s``,
    s."""
    out: dict[str, Any] = {}
    for p in PARAMS:
        if p.field is not None:
            out[p.name] = _encode(p, getattr(spec, p.field))
    builtin = spec.controller in MODES
    out["controller.type"] = spec.controller if builtin and spec.controller != "off" else "pvpf"
    out["law"] = "" if builtin else spec.controller
    out["controller.enabled"] = spec.controller != "off"
    for name, value in spec.law_params.items():
        out[f"law.{name}"] = value
    out.update(spec.inject)
    if duration_s is not None:
        out["scan.duration_s"] = float(duration_s)
    return out


def spec_from_params(params: Mapping[str, Any], endless_s: float = ENDLESS_DURATION_S) -> ScanSpec:
    """The ScanSpec that node parameters carry; a parameter not in ``params`` keeps ScanSpec's
    default. ``scan.duration_s`` 0 (endless) becomes ``endless_s``, ``scan.frame_s`` 0 None, a
    disabled controller 'off'."""
    kw: dict[str, Any] = {}
    for p in PARAMS:
        if p.field is None or p.name not in params:
            continue
        value = params[p.name]
        default = _FIELD_DEFAULTS[p.field]
        if p.field == "frame_s":
            value = float(value) or None
        elif p.field == "duration_s":
            value = float(value) or endless_s
        elif isinstance(default, int) and not isinstance(default, bool):
            value = int(value)
        elif isinstance(default, float):
            value = float(value)
        kw[p.field] = value
    if params.get("law"):
        kw["controller"] = params["law"]
    kw["law_params"] = {k[4:]: v for k, v in params.items() if k.startswith("law.")}
    kw["inject"] = {k: v for k, v in params.items() if k.startswith("inject.")}
    if not params.get("controller.enabled", True):
        kw["controller"], kw["law_params"] = "off", {}
    return ScanSpec(**kw)


def with_full_names(text: str) -> str:
    """An error text of :meth:`ScanSpec.check` with each parameter named as the generator's node
    declares it ('amplitude' -> 'scan.amplitude', 'frequency' -> 'scan.frequency_hz'), for the
    refusal of `ros2 param set`."""

    names = {p.name for p in PARAMS}

    def full(m):
        short = m.group(1)
        for cand in (f"scan.{short}", f"scan.{short}_hz", f"scan.{short}_s"):
            if cand in names:
                return f"parameter '{cand}'"
        return m.group(0)

    return re.sub(r"parameter '([A-Za-z_]\w*)'", full, text)
