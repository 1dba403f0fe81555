"""The nodes' ROS 2 parameters: declared with their descriptions and ranges from
:mod:`piezo_scanner.ros.parameters` (:func:`declare_all`), a law's own ``law.*`` parameters
(:func:`declare_law`), and the refusal of a change to a read-only one.
"""

from __future__ import annotations

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from piezo_scanner.core.controller import law_class, law_factory
from piezo_scanner.core.errors import ConfigError
from piezo_scanner.core.law import accepted_text, ros_name
from piezo_scanner.core.node_param import NodeParam
from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, SPECS, package_defaults, read_only

NO_ROW = NodeParam(name="", text="")  # a parameter without a row of SPECS: no text, no range


def descriptor(name: str, value) -> ParameterDescriptor:
    spec = SPECS.get(name, NO_ROW)
    lo, hi = spec.low, spec.high
    d = ParameterDescriptor(
        description=spec.description or f"see config/voltage.yaml: {name}",
        read_only=read_only(name),
    )
    if lo is not None and isinstance(value, float) and not isinstance(value, bool):
        d.floating_point_range = [
            FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
        ]
    elif lo is not None and isinstance(value, int) and not isinstance(value, bool):
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def declare_all(node: Node, defaults: dict) -> dict:
    """Declare every parameter (params-file values override the defaults); their values as a dict.

    A value of the wrong type or out of its range becomes a ConfigError naming it.
    """
    out = {}
    overrides = getattr(node, "_parameter_overrides", {})
    for name, value in defaults.items():
        ov = overrides.get(name)
        if (
            ov is not None
            and isinstance(value, float)
            and isinstance(ov.value, int)
            and not isinstance(ov.value, bool)
        ):
            overrides[name] = Parameter(name, value=float(ov.value))  # '30' where 30.0 is meant
        try:
            p = node.declare_parameter(name, value, descriptor(name, value))
        except (InvalidParameterValueException, ParameterException, TypeError) as exc:
            spec = SPECS.get(name, NO_ROW)
            accepted = (
                (
                    f"[{spec.low:g}, {spec.high:g}]"
                    if isinstance(spec.low, float)
                    else f"[{spec.low}, {spec.high}]"
                )
                if spec.low is not None
                else f"a {type(value).__name__}"
            )
            got = overrides.get(name)
            problem = f"{got.value!r} refused" if got is not None else "refused"
            if not isinstance(exc, InvalidParameterValueException):
                problem += f" ({type(exc).__name__})"
            raise ConfigError(name, problem, accepted) from None
        out[name] = p.value
        if isinstance(value, float) and isinstance(out[name], int):
            out[name] = float(out[name])
    doubles = {n for n, v in defaults.items() if isinstance(v, float)}

    def ints_to_doubles(params):
        """`ros2 param set /node scan.amplitude 40`: 40 where 40.0 is meant, so that the node's
        own check (naming the parameter and its range) answers instead of rclpy's type error."""
        return [
            Parameter(q.name, value=float(q.value))
            if q.name in doubles and q.type_ == Parameter.Type.INTEGER
            else q
            for q in params
        ]

    node.add_pre_set_parameters_callback(ints_to_doubles)

    # a params file with '/**' gives every node every key: warn only of names no node of the package
    # has
    known = set(package_defaults()) | set(defaults) | set(OTHER_NODE_PARAMS)
    # law.*: the law's own, declared and checked by the nodes that take the law (declare_law)
    unknown = sorted(k for k in overrides if k not in known and not k.startswith("law."))
    if unknown:
        node.get_logger().warning(
            f"ignoring parameters this node does not have: {', '.join(unknown)} "
            "(a typo? `ros2 param list` shows the known ones)"
        )
    return out


def declare_law(node: Node, params: dict, cfg):
    """Declare the parameters of the law that ``params`` names (``law``, else ``controller.type``),
    read-only, with the descriptions and ranges of its ``PARAMETERS``, and add their values to
    ``params``. A law.* parameter given to the node that the law does not have, a value out of range
    or a class that is not a law: a ConfigError naming it, in one line.

    Returns (the law's name, the function that makes one axis's law for ``cfg``; None for 'off')."""

    kind = params.get("law") or params["controller.type"]
    if kind == "off":
        return kind, None
    name = "law" if params.get("law") else "controller.type"
    cls = law_class(kind, name)
    overrides = getattr(node, "_parameter_overrides", {})
    given = {k: ov.value for k, ov in overrides.items() if k.startswith("law.")}
    for key, p in getattr(cls, "PARAMETERS", {}).items():
        full = ros_name(key, p)
        if full not in params:  # (controller.shift_rad_s is declared already)
            params[full] = _declare_one(node, full, p, accepted_text(p))
        given[full] = params[full]
    return kind, law_factory(cfg, kind, given=given, name=name)


def _declare_one(node: Node, full: str, p, accepted: str):
    """Declare the law parameter ``full`` of the :class:`~piezo_scanner.core.law.Parameter` ``p``;
    its value (a ConfigError when ROS 2 refuses the one given)."""
    d = ParameterDescriptor(description=p.description, read_only=True)
    number = isinstance(p.default, (int, float)) and not isinstance(p.default, bool)
    if number and (p.low is not None or p.high is not None):
        lo = -1e300 if p.low is None else p.low
        hi = 1e300 if p.high is None else p.high
        if isinstance(p.default, float):
            d.floating_point_range = [
                FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
            ]
        else:
            d.integer_range = [
                IntegerRange(
                    from_value=int(max(lo, -(2**62))), to_value=int(min(hi, 2**62)), step=1
                )
            ]
    overrides = getattr(node, "_parameter_overrides", {})
    ov = overrides.get(full)
    if (
        ov is not None
        and isinstance(p.default, float)
        and isinstance(ov.value, int)
        and not isinstance(ov.value, bool)
    ):
        overrides[full] = Parameter(full, value=float(ov.value))  # '2' where 2.0 is meant
    try:
        value = node.declare_parameter(full, p.default, d).value
    except (InvalidParameterValueException, ParameterException, TypeError):
        got = overrides.get(full)
        raise ConfigError(
            full, f"{got.value!r} refused" if got is not None else "refused", accepted
        ) from None
    return float(value) if isinstance(p.default, float) else value


def refuse_read_only(params, read_only: set[str]) -> SetParametersResult | None:
    for p in params:
        if p.name in read_only:
            return SetParametersResult(
                successful=False, reason=f"{p.name} is fixed while the node runs"
            )
    return None
