"""Read piezo_scanner's ROS 2 parameter YAML files without ROS.

The files are in the ROS 2 params format (``node: {ros__parameters: {...}}``,
``/**`` for every node); nested maps flatten to dotted parameter names, as
rclpy does (``plant.G_vv.k1``).
"""

from __future__ import annotations

import difflib
import math
import os
import re
from typing import Any, Mapping

import yaml

from piezo_scanner.core.errors import ConfigError, PiezoScannerError


class _Loader(yaml.SafeLoader):
    """YAML as ROS 2 reads a params file: '1e7' and '2.5e-3' are floats (YAML 1.1 needs
    '1.0e+7')."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)

# the piezo_scanner package
PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _package_config_dir() -> str:
    """config/ of the checkout (editable install), else share/piezo_scanner/config of a colcon
    install."""
    here = os.path.join(os.path.dirname(PACKAGE_DIR), "config")
    if os.path.isdir(here):
        return here
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        cand = os.path.join(prefix, "share", "piezo_scanner", "config")
        if prefix and os.path.isdir(cand):
            return cand
    # an install tree next to the package: <prefix>/lib/python3.X/site-packages/piezo_scanner
    prefix = os.path.abspath(os.path.join(PACKAGE_DIR, "..", "..", "..", ".."))
    return os.path.join(prefix, "share", "piezo_scanner", "config")


PACKAGE_CONFIG_DIR = _package_config_dir()


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested maps to dotted keys: {'a': {'b': 1}} -> {'a.b': 1}."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def read_yaml(path: str) -> Any:
    """A YAML file read as ROS 2 reads a params file; a ConfigError when missing or malformed."""
    try:
        with open(path, encoding="utf-8") as fh:
            return yaml.load(fh, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except FileNotFoundError:
        raise ConfigError("config", f"file not found: {path}", "a ROS 2 params YAML file") from None
    except IsADirectoryError:
        raise ConfigError("config", f"{path} is a directory", "a ROS 2 params YAML file") from None
    except OSError as exc:
        raise ConfigError(
            "config", f"cannot read {path}: {exc.strerror}", "a readable ROS 2 params YAML file"
        ) from None
    except UnicodeDecodeError:
        raise ConfigError(
            "config", f"{path} is not UTF-8 text", "a ROS 2 params YAML file"
        ) from None
    except yaml.YAMLError as exc:
        raise _invalid_yaml(path, exc) from None


def parse_value(text: str):
    """One value as a params file and ``ros2 run ... -p NAME:=VALUE`` read it: a number ('1e-4' is a
    float), true/false, or else the text itself."""
    try:
        value = yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, (bool, int, float, str)) else text


def _invalid_yaml(where: str, exc: yaml.YAMLError) -> ConfigError:
    mark = getattr(exc, "problem_mark", None)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    what = getattr(exc, "problem", None) or "malformed"
    return ConfigError("config", f"{where} is not valid YAML{at}: {what}")


def load_params(path: str, node: str = "/**") -> dict[str, Any]:
    """The flattened ``ros__parameters`` of ``node`` in a params file.

    The ``/**`` section applies to every node; a section named after the node
    (with or without a leading slash) overrides it key by key.
    """
    return params_of(read_yaml(path), path, node)


def params_from_text(text: str, where: str, node: str = "/**") -> dict[str, Any]:
    """:func:`load_params` of the text of a params file (a recording keeps its config's text);
    ``where`` names it in errors."""
    try:
        doc = yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError as exc:
        raise _invalid_yaml(where, exc) from None
    return params_of(doc, where, node)


def params_of(doc: Any, path: str, node: str = "/**") -> dict[str, Any]:
    """The flattened ``ros__parameters`` of ``node`` in a parsed params file (``path`` names it
    in errors)."""
    if not isinstance(doc, Mapping):
        raise ConfigError(
            "config", f"{path} holds no parameter sections", "node_name: {ros__parameters: {...}}"
        )
    params: dict[str, Any] = {}
    names = ["/**", node.lstrip("/"), "/" + node.lstrip("/")] if node != "/**" else ["/**"]
    found = False
    for name in names:
        section = doc.get(name)
        if section is None:
            continue
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            raise ConfigError(
                f"{name}.ros__parameters", f"missing in {path}", "a map of parameters"
            )
        body = section["ros__parameters"] or {}
        if not isinstance(body, Mapping):
            raise ConfigError(
                f"{name}.ros__parameters", f"is {body!r} in {path}", "a map of parameters"
            )
        params.update(flatten(body))
        found = True
    if not found:
        sections = "'/**'" if node == "/**" else f"'/**' or '{node}'"
        raise ConfigError(
            "config", f"{path} has no {sections} section", "node_name: {ros__parameters: {...}}"
        )
    return params


def resolve_config(name_or_path: str) -> str:
    """A path as given, or a bare name ('voltage'), or config/<name>.yaml, looked up in the
    package's config/."""
    if os.path.exists(name_or_path):
        return name_or_path
    name = name_or_path if name_or_path.endswith(".yaml") else name_or_path + ".yaml"
    # a bare name, or the package's own relative path (config/voltage.yaml) run from elsewhere
    for candidate in (
        os.path.join(PACKAGE_CONFIG_DIR, name),
        os.path.join(PACKAGE_CONFIG_DIR, os.path.basename(name))
        if os.path.dirname(name) == "config"
        else "",
    ):
        if candidate and os.path.exists(candidate):
            return candidate
    return name_or_path


def cfg_path(config: str, option: str = "--config") -> str:
    """The params file ``config`` names (see :func:`resolve_config`); an error naming ``option``
    if none."""
    path = resolve_config(config)
    if not os.path.exists(path):
        raise PiezoScannerError(
            f"parameter '{option}': file not found: {config} (accepted: a ROS 2 params YAML file)"
        )
    return path


def get_float(
    params: Mapping[str, Any],
    name: str,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
    unit: str = "",
) -> float:
    """A finite float parameter within [low, high] (open ends where asked), or a ConfigError
    naming it."""
    accepted = _range_text(low, high, low_open, high_open, unit)
    if name not in params:
        raise ConfigError(name, "missing", accepted)
    value = params[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, f"not a number: {value!r}", accepted)
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(name, f"not finite: {value}", accepted)
    if value < low or value > high or (low_open and value == low) or (high_open and value == high):
        raise ConfigError(name, f"out of range: {value:g}", accepted)
    return value


def get_choice(
    params: Mapping[str, Any], name: str, choices: tuple[str, ...], default: str | None = None
) -> str:
    """A string parameter that must be one of ``choices``."""
    value = params.get(name, default)
    if value is None:
        raise ConfigError(name, "missing", " | ".join(choices))
    if value not in choices:
        raise ConfigError(name, f"unknown value {value!r}", " | ".join(choices))
    return value


def _range_text(low: float, high: float, low_open: bool, high_open: bool, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if math.isinf(low) and math.isinf(high):
        return f"a finite number{u}"
    if math.isinf(high):
        return f"a finite number {'>' if low_open else '>='} {low:g}{u}"
    if math.isinf(low):
        return f"a finite number {'<' if high_open else '<='} {high:g}{u}"
    return f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}{u}"


def check_known(
    params: Mapping[str, Any], defaults: Mapping[str, Any], where: str, also: tuple[str, ...] = ()
) -> None:
    """A ConfigError for the first parameter of ``params`` that no node has (not in ``defaults`` nor
    ``also``, e.g. ``ros.parameters.OTHER_NODE_PARAMS``; an entry of ``also`` ending with a dot is
    a prefix: ``law.``, the law's own, checked against the law), or whose value is not of its
    default's type, as a node refuses it when it declares it (``enabled: "false"`` is a string, not
    a bool; an integer is taken for a float)."""

    for name in sorted(params):
        value = params[name]
        if name not in defaults:
            if name in also or any(a.endswith(".") and name.startswith(a) for a in also):
                continue
            close = difflib.get_close_matches(name, list(defaults), n=1)
            raise ConfigError(
                name,
                f"unknown parameter in {where}"
                + (f" (did you mean '{close[0]}'?)" if close else ""),
                "the parameters of config/voltage.yaml; `ros2 param list` on a node shows them",
            )
        default = defaults[name]
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif isinstance(default, str):
            ok = isinstance(value, str)
        elif isinstance(default, (list, tuple)):
            ok = isinstance(value, (list, tuple))
        else:
            ok = True
        if not ok:
            kind = {
                bool: "a bool (true | false, unquoted)",
                int: "an integer",
                float: "a number",
                str: "a string",
                list: "a list",
                tuple: "a list",
            }[type(default)]
            raise ConfigError(name, f"{value!r} in {where} is a {type(value).__name__}", kind)
