"""Split recordings: one recording in several MCAP files, laid out as rosbag2 splits a bag.

* Layout: the recording of output ``DIR/NAME.mcap`` (or ``DIR/NAME``) is the directory
  ``DIR/NAME/`` holding ``NAME_0.mcap``, ``NAME_1.mcap``, ... and ``metadata.yaml``, rosbag2's
  index of the bag (its BagMetadata, version 9, under ``rosbag2_bagfile_information``: every file in
  ``relative_file_paths`` and ``files``, the messages of all of them in
  ``topics_with_message_count``). ``ros2 bag info DIR/NAME`` and ``ros2 bag play DIR/NAME`` read
  the set; :func:`recording_files` gives its files to this package's readers.
* Each file is a complete recording of its own (:class:`~.mcap_writer.McapWriter`): header,
  every topic registered since the start (in the same order, so a topic has the same channel id
  in every file), its chunks, the recorder's metadata records (run info, parameters, counts and
  gaps so far), its own ``rosbag2`` record (describing that file alone: ``ros2 bag info
  DIR/NAME/NAME_2.mcap`` reads it), summary and footer.
* Splits fall between messages: the file is finished before the message that is due in the next
  one is written, so a message is never cut and none is lost.
* ``max_bag_duration_s``: the scan's simulated time in windows of this length from the first
  sample's stamp: a new file begins before the first per-sample message (drive, measurement; the
  ``timeline`` topics) whose simulated stamp lies in a later window than the file's. The file set
  of a scan is the same at any pace of the run; with log_time simulated it is rosbag2's rule (log
  time). Other messages go to the file open when they arrive; a sample's drive and measurement
  can lie on either side of a split (readers join samples by index).
* ``max_bag_size_mb``: a new file begins before the next message once the file's size on disk
  reaches this many MB (10^6 bytes), as rosbag2's ``--max-bag-size``: it is over the limit by at
  most a chunk and the summary, and holds at least one chunk.
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.recordings.mcap_writer import McapWriter
from piezo_scanner.recordings.ros2_profile import bag_metadata_yaml, ros_distro

METADATA = "metadata.yaml"
LIMITS = {  # parameter: (largest value, unit); 0 = no split
    "max_bag_duration_s": (1.0e6, "s of simulated time"),
    "max_bag_size_mb": (1.0e6, "MB"),
}


def check_limit(name: str, value, option: str | None = None) -> float:
    """``value`` of the split parameter ``name`` as a float, or a PiezoScannerError naming it
    (``option``: the command-line option instead) and its accepted range."""
    high, unit = LIMITS[name]
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and 0.0 <= v <= high):
        raise PiezoScannerError(
            f"parameter '{option or name}': {value!r} (accepted: [0, {high:g}] {unit}; 0: no split)"
        )
    return v


def set_dir(output: str) -> str:
    """The directory of the split recording of ``output`` (``DIR/NAME.mcap`` or ``DIR/NAME``):
    ``DIR/NAME``."""
    out = output.rstrip(os.sep) or output
    return out[: -len(".mcap")] if out.lower().endswith(".mcap") else out


def file_name(directory: str, index: int) -> str:
    """The name of file ``index`` of the set in ``directory``: NAME_<index>.mcap, NAME the
    directory's (rosbag2's rule)."""
    return f"{os.path.basename(os.path.abspath(directory))}_{index}.mcap"


def _numbered(directory: str) -> list[str]:
    """The names NAME_0.mcap, NAME_1.mcap, ... present in ``directory``, up to the first missing."""
    out = []
    while os.path.isfile(os.path.join(directory, file_name(directory, len(out)))):
        out.append(file_name(directory, len(out)))
    return out


def is_split(path: str) -> bool:
    """Whether ``path`` is a split recording: a directory holding metadata.yaml or NAME_0.mcap,
    or the metadata.yaml of one."""
    if os.path.basename(path) == METADATA and os.path.isfile(path):
        return True
    return os.path.isdir(path) and (
        os.path.isfile(os.path.join(path, METADATA)) or bool(_numbered(path))
    )


def recording_files(path: str) -> list[str]:
    """The MCAP files of the recording at ``path``, in order: ``[path]`` for a file; for a split
    recording (its directory, or its metadata.yaml) the files metadata.yaml lists
    (``relative_file_paths``), then NAME_<n>.mcap past the last of them where present (the files a
    recorder that was stopped opened after it last wrote metadata.yaml); without metadata.yaml,
    NAME_0.mcap, NAME_1.mcap, ... A PiezoScannerError names what is missing."""
    if os.path.basename(path) == METADATA and os.path.isfile(path):
        path = os.path.dirname(path) or "."
    if not os.path.isdir(path):
        return [path]
    meta = os.path.join(path, METADATA)
    listed: list[str] = []
    if os.path.isfile(meta):
        import yaml

        try:
            with open(meta, encoding="utf-8") as fh:
                bag = yaml.safe_load(fh)["rosbag2_bagfile_information"]
            listed = [str(p) for p in bag["relative_file_paths"]]
        except Exception as exc:  # noqa: BLE001 - not rosbag2's metadata
            raise PiezoScannerError(
                f"parameter 'FILE': {meta} is not a rosbag2 metadata.yaml ({type(exc).__name__}: "
                f"{exc}) (accepted: the metadata.yaml of a split recording)"
            ) from None
        missing = [p for p in listed if not os.path.isfile(os.path.join(path, p))]
        if missing:
            raise PiezoScannerError(
                f"parameter 'FILE': {path}: its metadata.yaml lists {', '.join(missing)}, not "
                "there (accepted: a split recording with every file it lists)"
            )
    numbered = _numbered(path)
    if listed and numbered[: len(listed)] == listed:
        listed = numbered  # the files opened after metadata.yaml was last written, too
    if not listed:
        listed = numbered
    if not listed:
        raise PiezoScannerError(
            f"parameter 'FILE': {path} is a directory without a recording: no {METADATA}, no "
            f"{file_name(path, 0)} (accepted: an .mcap recording, or the directory of a split "
            "recording)"
        )
    return [os.path.join(path, p) for p in listed]


class SplitWriter:
    """The writer of a split recording: what :class:`~.mcap_writer.McapWriter` offers (add_topic,
    write, write_batch, metadata, poll, finish, abandon, channels, closed), over a set of files
    (the module's rules). ``on_split(writer)``: called with the writer of a file before it is
    finished at a split, to add the metadata records the file should hold."""

    def __init__(
        self,
        output: str,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        force: bool = False,
        max_bag_duration_s: float = 0.0,
        max_bag_size_mb: float = 0.0,
        on_split=None,
    ):
        duration = check_limit("max_bag_duration_s", max_bag_duration_s)
        size = check_limit("max_bag_size_mb", max_bag_size_mb)
        self.path = set_dir(output)
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise PiezoScannerError(
                f"parameter 'output': {self.path} is a file, where the split recording of "
                f"{output} goes (accepted: a new directory, or a file name elsewhere)"
            )
        old = self._old_files()
        if old and not force:
            raise PiezoScannerError(
                f"parameter 'output': {self.path} holds a recording (accepted: a new directory, "
                "or force / --force)"
            )
        for name in old:
            os.unlink(os.path.join(self.path, name))
        os.makedirs(self.path, exist_ok=True)
        self.compression, self.chunk_size = compression, chunk_size
        self.duration_ns = round(duration * 1e9)
        self.size_bytes = round(size * 1e6)
        self.on_split = on_split
        self.files: list[tuple] = []  # the finished files: (name, first, last, n, topic rows)
        self._topics: list[tuple[str, str, str]] = []  # (topic, type, qos) as added
        self.timeline: set[int] = set()  # the channels whose stamps count for the duration
        self._t0 = None  # the first timeline stamp: the windows' origin
        self._window = 0  # the current file's window
        # a timeline stamp at or past this starts a file (-1: until the first one sets _t0)
        self._next_ns = -1 if self.duration_ns else 2**64
        self.closed = False
        self._open()

    def _old_files(self) -> list[str]:
        """The names of the files of a recording in the directory (that of another set, which
        the new one replaces with force)."""
        if not os.path.isdir(self.path):
            return []
        base = re.escape(os.path.basename(os.path.abspath(self.path)))
        pattern = re.compile(rf"{base}_\d+\.mcap")
        return sorted(
            e.name
            for e in os.scandir(self.path)
            if e.is_file() and (e.name == METADATA or pattern.fullmatch(e.name))
        )

    def _open(self) -> None:
        path = os.path.join(self.path, file_name(self.path, len(self.files)))
        self.writer = w = McapWriter(path, self.compression, self.chunk_size)
        self._fh = w._fh
        for topic, type_name, qos in self._topics:
            w.add_topic(topic, type_name, qos)

    @property
    def channels(self) -> dict[str, int]:
        return self.writer.channels

    def add_topic(self, topic: str, type_name: str, qos: str, timeline: bool = False) -> int:
        """:meth:`McapWriter.add_topic`, in this file and every later one; ``timeline``: the
        topic's stamps are the scan's simulated time (max_bag_duration_s counts them)."""
        if topic in self.writer.channels:
            return self.writer.channels[topic]
        cid = self.writer.add_topic(topic, type_name, qos)
        self._topics.append((topic, type_name, qos))
        if timeline:
            self.timeline.add(cid)
        return cid

    def _due(self, stamp: int) -> bool:
        """Whether the timeline stamp ``stamp`` (at or past ``_next_ns``) belongs to a later
        window than the current file's; the next window's start set."""
        if self._t0 is None:
            self._t0 = stamp
        window = (stamp - self._t0) // self.duration_ns
        self._next_ns = self._t0 + (max(window, self._window) + 1) * self.duration_ns
        if window <= self._window:
            return False
        self._window = window
        return True

    def _full(self) -> bool:
        return (
            bool(self.size_bytes)
            and self._fh.written >= self.size_bytes
            and bool(self.writer._chunk_indexes)
        )

    def write(
        self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0
    ) -> None:
        """:meth:`McapWriter.write`, into a new file first when a split is due."""
        if (
            publish_time_ns >= self._next_ns
            and channel in self.timeline
            and self._due(publish_time_ns)
        ) or self._full():
            self.split()
        self.writer.write(channel, data, log_time_ns, publish_time_ns, sequence)

    def write_batch(
        self, channel: int, data: bytes, size: int, log_time_ns, publish_time_ns, sequence: int
    ) -> None:
        """:meth:`McapWriter.write_batch`, split where the batch's stamps enter a later window
        (each part into its file), into a new file first when the file is full."""

        if self._full():
            self.split()
        pub = np.asarray(publish_time_ns)
        if channel in self.timeline and self.duration_ns:
            while True:
                late = np.flatnonzero(pub >= self._next_ns)
                if not late.size:
                    break
                i = int(late[0])
                if not self._due(int(pub[i])):
                    continue  # (the same window, or the first stamp: _next_ns moved past it)
                if i:  # the messages before it, into the file they belong to
                    log = log_time_ns if np.ndim(log_time_ns) == 0 else log_time_ns[:i]
                    self.writer.write_batch(channel, data[: i * size], size, log, pub[:i], sequence)
                    data, pub, sequence = data[i * size :], pub[i:], sequence + i
                    if np.ndim(log_time_ns):
                        log_time_ns = log_time_ns[i:]
                self.split()
        if pub.size:
            self.writer.write_batch(channel, data, size, log_time_ns, pub, sequence)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record in the file being written."""
        self.writer.metadata(name, data)

    def poll(self) -> None:
        self.writer.poll()

    def split(self) -> None:
        """Finish the current file (``on_split``'s records, then summary and footer), update
        metadata.yaml, and open the next."""
        if self.on_split is not None:
            self.on_split(self.writer)
        self._close_file()
        self._open()

    def _close_file(self) -> None:
        w = self.writer
        w.finish()
        first, last, n = w.times
        self.files.append((os.path.basename(w.path), first, last, n, w.topic_rows()))
        self.write_index()

    def write_index(self) -> None:
        """metadata.yaml: rosbag2's BagMetadata of the finished files (written anew, then moved
        over the old one: never half written)."""
        counts: dict[str, int] = {}
        rows: dict[str, tuple] = {}
        for *_, topics in self.files:
            for row in topics:
                rows.setdefault(row[0], row)
                counts[row[0]] = counts.get(row[0], 0) + row[4]
        topics = [(*row[:4], counts[name]) for name, row in rows.items()]
        text = bag_metadata_yaml(
            "", topics, None, 0, ros_distro(), files=[f[:4] for f in self.files]
        )
        body = "rosbag2_bagfile_information:\n" + "".join(
            f"  {line}\n" for line in text.rstrip("\n").splitlines()
        )
        path = os.path.join(self.path, METADATA)
        with open(path + ".part", "w", encoding="utf-8") as fh:
            fh.write(body)
        os.replace(path + ".part", path)

    def finish(self) -> None:
        """Finish the last file and write metadata.yaml; a second call does nothing."""
        if self.closed:
            return
        self._close_file()
        self.closed = True

    def abandon(self) -> None:
        """Close the current file as it is (:meth:`McapWriter.abandon`); metadata.yaml keeps to the
        files finished before it, and readers read it after them (recovered)."""
        if self.closed:
            return
        self.writer.abandon()
        self.closed = True


def open_writer(
    output: str,
    compression: str = "zstd",
    chunk_size: int = 1 << 20,
    force: bool = False,
    max_bag_duration_s: float = 0.0,
    max_bag_size_mb: float = 0.0,
    on_split=None,
):
    """A :class:`McapWriter` of ``output``, or with a split limit a :class:`SplitWriter`."""
    duration = check_limit("max_bag_duration_s", max_bag_duration_s)
    size = check_limit("max_bag_size_mb", max_bag_size_mb)
    if not duration and not size:
        return McapWriter(output, compression, chunk_size, force=force)
    return SplitWriter(output, compression, chunk_size, force, duration, size, on_split)
