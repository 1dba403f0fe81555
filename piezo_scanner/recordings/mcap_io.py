"""MCAP files in the ROS 2 profile, written and read without rclpy.

* Schemas: encoding ``ros2msg``, the type's ``.msg`` text, then each nested type after a line of 80
  ``=`` and ``MSG: pkg/Type`` (as rosbag2 writes them). The ``.msg`` files are found in the share/
  directories of the ROS prefixes (the venv, AMENT_PREFIX_PATH) or in this checkout's msg_defs/.
* Channels: message encoding ``cdr``, metadata ``offered_qos_profiles`` (rosbag2's YAML).
* Messages: ``publish_time`` is the simulated stamp of the sample, ``log_time`` the wall-clock time
  (ns since the epoch) at which the recorder received it.
* The file is opened unbuffered: every finished chunk is on disk, so a file whose writer was killed
  can be read up to its last complete chunk (:func:`iter_raw` with ``recover=True``).
"""

from __future__ import annotations

import os
import re
import sys
from typing import Iterator

from piezo_scanner.core.errors import PiezoScannerError

SEPARATOR = "=" * 80
COMPRESSIONS = ("zstd", "lz4", "none")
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
    dirs = [os.path.join(sys.prefix, "share")]
    dirs += [
        os.path.join(p, "share")
        for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
        if p
    ]
    from piezo_scanner.core.config import PACKAGE_DIR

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


def qos_yaml(reliable: bool, transient_local: bool, depth: int) -> str:
    """rosbag2's offered_qos_profiles text for one publisher (history 1 = keep last)."""
    return (
        f"- history: 1\n  depth: {depth}\n  reliability: {1 if reliable else 2}\n"
        f"  durability: {1 if transient_local else 2}\n"
        "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  avoid_ros_namespace_conventions: false\n"
    )


class _DirectFile:
    """A file whose every write goes straight to the OS (no user-space buffer to lose on a SIGKILL).

    Not a RawIOBase, so the mcap Writer does not wrap it in a buffer of its own."""

    def __init__(self, path: str):
        self.path = path
        self._f = open(path, "wb", buffering=0)

    def write(self, data) -> int:
        view = memoryview(data)
        done = 0
        try:
            while done < len(view):
                done += self._f.write(view[done:])
        except OSError as exc:  # (a full disk): the error names the file
            raise OSError(exc.errno, exc.strerror, self.path) from None
        return done

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


class McapWriter:
    """Topics registered once; raw CDR messages appended; summary and metadata written by
    :meth:`finish`."""

    def __init__(
        self, path: str, compression: str = "zstd", chunk_size: int = 1 << 20, force: bool = False
    ):
        from mcap.writer import CompressionType, Writer

        if compression not in COMPRESSIONS:
            raise PiezoScannerError(
                f"parameter 'compression': {compression!r} (accepted: {' | '.join(COMPRESSIONS)})"
            )
        if not (1024 <= chunk_size <= 1 << 30):
            raise PiezoScannerError(
                f"parameter 'chunk_size': {chunk_size} (accepted: [1024, 1073741824] bytes)"
            )
        if os.path.exists(path) and not force:
            raise PiezoScannerError(
                f"parameter 'output': {path} exists (accepted: a new file, or force / --force)"
            )
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        self.path = path
        self._fh = _DirectFile(path)  # unbuffered: each finished chunk reaches the disk
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        try:
            self._w.start(profile="ros2", library="piezo_scanner")
        except OSError:  # not even the header fits (a full disk): leave no file behind
            self._fh.close()
            os.unlink(path)
            raise
        self._schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.closed = False

    def add_topic(self, topic: str, type_name: str, qos: str) -> int:
        """The channel id of ``topic``: registered on first call, with message encoding cdr, the
        ros2msg schema of ``type_name`` (registered once per type) and ``qos`` (see
        :func:`qos_yaml`) as offered_qos_profiles; a topic already added keeps its channel.
        """
        if topic in self.channels:
            return self.channels[topic]
        if type_name not in self._schemas:
            self._schemas[type_name] = self._w.register_schema(
                name=type_name.replace("/msg/", "/").replace("/", "/msg/", 1),
                encoding="ros2msg",
                data=schema_text(type_name).encode(),
            )
        cid = self._w.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos},
        )
        self.channels[topic] = cid
        return cid

    def write(
        self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0
    ) -> None:
        """Append one CDR message to ``channel``: ``publish_time_ns`` the sample's simulated
        stamp, ns; ``log_time_ns`` the recorder's wall-clock receive time, ns since the epoch
        (written offline: the simulated time too).
        """
        self._w.add_message(
            channel_id=channel,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns,
            sequence=sequence,
        )

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Add a metadata record ``name``, its values written as strings."""
        self._w.add_metadata(name, {k: str(v) for k, v in data.items()})

    def finish(self) -> None:
        """Write the summary and footer and close the file; a second call does nothing."""
        if not self.closed:
            self._w.finish()
            self._fh.close()
            self.closed = True


MAGIC = b"\x89MCAP0\r\n"  # the first (and last) 8 bytes of every MCAP file


def check_mcap(path: str) -> int:
    """The size of ``path``, bytes, once it is known to start as an MCAP file does; a
    PiezoScannerError naming 'FILE' for an empty file or one of another kind."""
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
        size = os.fstat(fh.fileno()).st_size
    if not head:
        raise PiezoScannerError(f"parameter 'FILE': {path} is empty (accepted: an MCAP recording)")
    if head != MAGIC:
        raise PiezoScannerError(
            f"parameter 'FILE': {path} is not an MCAP file: it does not start with the MCAP "
            "magic bytes (accepted: an MCAP recording, e.g. of `piezo-scanner run --out`)"
        )
    return size


def iter_raw(path: str, recover: bool = False) -> Iterator[tuple[str, str, bytes, int, int]]:
    """(topic, schema name, data, log_time, publish_time) of every message, in file order.

    With ``recover`` a file without summary or footer (its writer was killed) is read linearly up to
    its last complete chunk. A file that is not MCAP, cannot be read, or is cut short before its
    first complete message raises a PiezoScannerError that says which.
    """
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message, Schema

    size = check_mcap(path)
    if not recover:
        with open(path, "rb") as fh:
            try:
                r = make_reader(fh)
                for schema, channel, msg in r.iter_messages(log_time_order=False):
                    yield (
                        channel.topic,
                        schema.name if schema else "",
                        msg.data,
                        msg.log_time,
                        msg.publish_time,
                    )
            except PiezoScannerError:
                raise
            except Exception as exc:  # noqa: BLE001 - the mcap reader's errors: a damaged file
                raise PiezoScannerError(
                    f"parameter 'FILE': {path} is a damaged MCAP file ({_reason(exc)}; "
                    "accepted: a complete MCAP recording)"
                ) from None
        return
    schemas, channels = {}, {}
    n = 0
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    sc = schemas.get(ch.schema_id)
                    n += 1
                    yield ch.topic, sc.name if sc else "", rec.data, rec.log_time, rec.publish_time
        except Exception as exc:  # noqa: BLE001 - the torn end of a killed file: stop at the last whole record
            if n == 0:
                raise PiezoScannerError(
                    f"parameter 'FILE': {path} is cut short: its {size} bytes end before its first "
                    f"complete message ({_reason(exc)}; accepted: an MCAP recording with at least "
                    "one complete chunk)"
                ) from None
            return


def _reason(exc: Exception) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def read_metadata(path: str) -> dict[str, dict[str, str]]:
    """name -> {key: value} of every metadata record of the MCAP file at ``path``."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def channel_encodings(path: str) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, message encoding) of every channel, read from the
    start of the file (a killed writer's file too); a PiezoScannerError for a file that is not MCAP.
    """
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    check_mcap(path)
    schemas, out = {}, {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    sc = schemas.get(rec.schema_id)
                    out.setdefault(
                        rec.topic,
                        (sc.name if sc else "", sc.encoding if sc else "", rec.message_encoding),
                    )
        except Exception:  # noqa: BLE001 - a torn end: the channels before it
            pass
    return out
