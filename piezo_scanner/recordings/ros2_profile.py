"""The ROS 2 profile of MCAP, as rosbag2's MCAP storage plugin writes it on Jazzy (no rclpy).

* Schemas: encoding ``ros2msg``, the type's ``.msg`` text, then each nested type after a line of 80
  ``=`` and ``MSG: pkg/Type`` (as rosbag2 writes them). The ``.msg`` files are found in the share/
  directories of the ROS prefixes (the venv, AMENT_PREFIX_PATH) or in this checkout's msg_defs/.
* Channels: message encoding ``cdr``, metadata ``offered_qos_profiles`` (rosbag2's YAML,
  :func:`qos_yaml`) and ``topic_type_hash`` (the type's RIHS01 hash, :func:`type_hash`).
* Metadata record ``rosbag2``: key ``serialized_metadata``, the YAML of rosbag2's BagMetadata
  (version 9; :func:`bag_metadata_yaml`), which ``ros2 bag info`` and ``ros2 bag reindex`` read.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys

from piezo_scanner.core.config import PACKAGE_DIR
from piezo_scanner.core.errors import PiezoScannerError

SEPARATOR = "=" * 80
_BUILTIN = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}


def _msg_dirs() -> list[str]:
    """The share/ directories of the ROS prefixes (the venv, AMENT_PREFIX_PATH), then msg_defs/."""
    dirs = [os.path.join(sys.prefix, "share")]
    dirs += [
        os.path.join(p, "share")
        for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
        if p
    ]

    here = os.path.dirname(PACKAGE_DIR)
    dirs.append(os.path.join(here, "msg_defs"))
    return dirs


def msg_text(pkg: str, name: str) -> str:
    """The text of ``pkg/msg/name.msg``, from the first of the share/ directories (the venv,
    AMENT_PREFIX_PATH) or msg_defs/ that holds it; a PiezoScannerError naming them if none does.
    """
    for d in _msg_dirs():
        path = os.path.join(d, pkg, "msg", f"{name}.msg")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                return fh.read()
    raise PiezoScannerError(
        f"message definition {pkg}/msg/{name}.msg not found (looked in {', '.join(_msg_dirs())})"
    )


def _field_types(text: str, pkg: str) -> list[tuple[str, str]]:
    """The non-builtin types of the fields of a .msg text (constants and comments skipped)."""
    out = []
    for line in text.splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) < 2 or "=" in parts[1]:
            continue  # empty, or a constant 'TYPE NAME=VALUE'
        t = re.sub(r"(<=\d+)?(\[.*\])?$", "", parts[0])
        if t in _BUILTIN:
            continue
        p, _, n = t.rpartition("/")
        out.append((p.replace("/msg", "") or pkg, n))
    return out


def schema_text(type_name: str) -> str:
    """The ros2msg schema of 'pkg/msg/Type' (or 'pkg/Type') with its dependencies."""
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    main = msg_text(pkg, name)
    parts, seen, todo = [main], {(pkg, name)}, _field_types(main, pkg)
    while todo:
        p, n = todo.pop(0)
        if (p, n) in seen:
            continue
        seen.add((p, n))
        t = msg_text(p, n)
        parts.append(f"{SEPARATOR}\nMSG: {p}/{n}\n{t}")
        todo += _field_types(t, p)
    return "\n".join(s.rstrip("\n") for s in parts) + "\n"


def qos_yaml(reliable: bool, transient_local: bool, depth: int, keep_all: bool = False) -> str:
    """rosbag2's offered_qos_profiles text for one publisher, in the form of its metadata version 9
    (Jazzy: policies by name, an infinite duration as sec 9223372036, nsec 854775807; a keep-all
    profile has depth 0)."""
    inf = "    sec: 9223372036\n    nsec: 854775807\n"
    return (
        f"- history: {'keep_all' if keep_all else 'keep_last'}\n"
        f"  depth: {0 if keep_all else depth}\n"
        f"  reliability: {'reliable' if reliable else 'best_effort'}\n"
        f"  durability: {'transient_local' if transient_local else 'volatile'}\n"
        f"  deadline:\n{inf}  lifespan:\n{inf}  liveliness: automatic\n"
        f"  liveliness_lease_duration:\n{inf}  avoid_ros_namespace_conventions: false\n"
    )


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash ('RIHS01_' and 64 hex digits, REP 2011) of 'pkg/msg/Type' (or
    'pkg/Type'), read from the type description ``pkg/msg/Type.json`` that rosidl generates next to
    the .msg file; "" where no such file is found (rosbag2 writes "" for a type without a hash)."""
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    full = f"{pkg}/msg/{name}"
    for d in _msg_dirs():
        path = os.path.join(d, pkg, "msg", f"{name}.json")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                hashes = json.load(fh).get("type_hashes", [])
            for h in hashes:
                if h.get("type_name") == full:
                    return h["hash_string"]
    return ""


_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_/.\-]*")
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null"}


def _scalar(text: str) -> str:
    """A YAML scalar for ``text``: plain where that reads back as the same string, else quoted."""
    if _PLAIN.fullmatch(text) and text.lower() not in _YAML_WORDS:
        return text
    return json.dumps(text)  # a JSON string is a YAML double-quoted scalar


def bag_metadata_yaml(
    file_name: str,
    topics: list[tuple[str, str, str, str, int]],
    start_ns: int | None,
    end_ns: int,
    ros_distro: str = "jazzy",
    files: list[tuple[str, int | None, int, int]] | None = None,
) -> str:
    """The YAML of rosbag2's BagMetadata, version 9 (rosbag2_storage/yaml.hpp on Jazzy), for one
    MCAP file ``file_name`` holding ``topics``: (name, 'pkg/msg/Type', offered_qos_profiles text,
    type hash, message count) each. ``start_ns``, ``end_ns``: the first and last log time, ns
    (``start_ns`` None: no message; rosbag2 then writes the largest int64 and a duration of 0).

    ``files``: the bag of several files (a split recording, whose ``topics`` count the messages of
    them all): (relative path, first log time or None, last log time, message count) of each, in
    order, for ``relative_file_paths`` and ``files``; ``file_name``, ``start_ns`` and ``end_ns``
    are then not used."""
    if files is None:
        files = [(file_name, start_ns, end_ns, sum(t[4] for t in topics))]
    starts = [f[1] for f in files if f[1] is not None]
    start_ns = min(starts) if starts else None
    end_ns = max((f[2] for f in files if f[1] is not None), default=0)
    start = 2**63 - 1 if start_ns is None else start_ns
    duration = 0 if start_ns is None else end_ns - start_ns
    n = sum(t[4] for t in topics)
    lines = [
        "version: 9",
        "storage_identifier: mcap",
        f"duration:\n  nanoseconds: {duration}",
        f"starting_time:\n  nanoseconds_since_epoch: {start}",
        f"message_count: {n}",
        "topics_with_message_count:" + ("" if topics else "\n  []"),
    ]
    for name, type_name, qos, hash_, count in topics:
        profiles = "".join(f"\n        {q}" for q in qos.rstrip("\n").splitlines())
        lines += [
            f"  - topic_metadata:\n      name: {_scalar(name)}",
            f"      type: {_scalar(type_name)}",
            "      serialization_format: cdr",
            "      offered_qos_profiles:" + (profiles if profiles else " []"),
            f"      type_description_hash: {_scalar(hash_)}",
            f"    message_count: {count}",
        ]
    lines += ['compression_format: ""', 'compression_mode: ""', "relative_file_paths:"]
    lines += [f"  - {_scalar(f[0])}" for f in files]
    lines.append("files:")
    for name, f_start, f_end, f_n in files:
        lines += [
            f"  - path: {_scalar(name)}",
            "    starting_time:\n      nanoseconds_since_epoch: "
            f"{2**63 - 1 if f_start is None else f_start}",
            f"    duration:\n      nanoseconds: {0 if f_start is None else f_end - f_start}",
            f"    message_count: {f_n}",
        ]
    lines += [
        "custom_data: ~",
        f"ros_distro: {_scalar(ros_distro)}",
    ]
    return "\n".join(lines) + "\n"


def ros_distro() -> str:
    """The ROS distribution the metadata names: $ROS_DISTRO, else jazzy."""
    return os.environ.get("ROS_DISTRO") or "jazzy"
