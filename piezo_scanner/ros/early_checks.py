"""Checks a node can make from its command line before it imports rclpy and numpy (a second or more
of CPU, several on a machine whose cores start four nodes at once): a recorder whose ``output``
exists is refused in a fraction of a second, so that ``ros2 launch`` ends at once with its line.
This module imports nothing of the package at its top.
"""

from __future__ import annotations

import os

TRUE = ("true", "1", "yes", "on")


def ros_parameters(argv: list[str], node: str) -> dict:
    """The ``-p name:=value`` and ``--params-file FILE`` values of ``argv``'s ROS arguments that
    apply to a node named ``node`` (a params file's ``/**`` section and the node's own), as
    strings or YAML values; the ``-p`` ones win, as rcl applies them."""
    files, given = [], {}
    ros = False
    it = iter(argv)
    for a in it:
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a in ("-p", "--param"):
            name, _, value = next(it, "").partition(":=")
            given[name] = value
        elif ros and a == "--params-file":
            files.append(next(it, ""))
        elif ros and a in ("-r", "--remap", "--log-level", "-e", "--enclave"):
            next(it, None)
    out = {}
    for path in files:
        out.update(_file_parameters(path, node))
    out.update(given)
    return out


def _file_parameters(path: str, node: str) -> dict:
    try:
        import yaml
    except ImportError:
        return {}
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
    except (OSError, ValueError, yaml.YAMLError):
        return {}
    out = {}
    for key, section in data.items() if isinstance(data, dict) else ():
        name = str(key).rsplit("/", 1)[-1]
        if key in ("/**", "**") or name == node:
            params = (section or {}).get("ros__parameters") if isinstance(section, dict) else None
            if isinstance(params, dict):
                out.update(_flat(params))
    return out


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def recorder_refusal(argv: list[str]) -> str | None:
    """The recorder's one line when its ``output`` (given on the command line or in a params file)
    is an existing file and ``force`` is not set: the line the recorder itself would give once
    started; None when it may start (or when this cannot tell: the node checks again)."""
    p = ros_parameters(argv, "recorder")
    output = p.get("output")
    if not output or not isinstance(output, str):
        return None
    if any(str(p.get(k, "0")).strip() not in ("0", "0.0", "") for k in SPLIT_LIMITS):
        return None  # a split recording: a directory, with its own rules
    if str(p.get("force", "false")).strip().lower() in TRUE:
        return None
    if os.path.isfile(output):
        return f"parameter 'output': {output} exists (accepted: a new file, or force / --force)"
    return None


SPLIT_LIMITS = ("max_bag_duration_s", "max_bag_size_mb")
