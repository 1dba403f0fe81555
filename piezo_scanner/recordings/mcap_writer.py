"""An MCAP writer in the ROS 2 profile (:mod:`piezo_scanner.recordings.ros2_profile`), built for
the loop's message rate.

* Messages: ``publish_time`` is the simulated stamp of the sample, ``log_time`` the time the
  recorder gives it (its parameter ``log_time``: the wall-clock receive time, ns since the epoch, or
  the simulated stamp).
* The file is opened unbuffered: every finished chunk is on disk, so a file whose writer was killed
  can be read up to its last complete chunk (:func:`piezo_scanner.recordings.mcap_reader.iter_raw`
  with ``recover=True``).
* CRCs: each chunk's (of its uncompressed records), the data section's and the summary's are
  written; the readers check them.
* The records other than messages are the ``mcap`` package's own record classes, written by its
  ``mcap.data_stream.RecordBuilder``. That class is not part of the package's documented interface:
  it is held by the exact pin of ``mcap`` in requirements.txt, and ``bench mcap`` measures this
  writer against ``mcap.writer.Writer``.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.recordings.mcap_records import CHUNK, FOOTER, MAGIC, MESSAGE, MESSAGE_FIXED
from piezo_scanner.recordings.ros2_profile import (
    bag_metadata_yaml,
    ros_distro,
    schema_text,
    type_hash,
)

COMPRESSIONS = ("zstd", "lz4", "none")


class _DirectFile:
    """A file whose every write goes straight to the OS (no user-space buffer to lose on a SIGKILL).

    Not a RawIOBase, so the mcap Writer does not wrap it in a buffer of its own."""

    def __init__(self, path: str):
        self.path = path
        self._f = open(path, "wb", buffering=0)
        self.crc = 0  # zlib.crc32 of every byte written (the data section's CRC, at its end)
        self.written = 0  # bytes written: the file's size

    def write(self, data) -> int:
        view = memoryview(data)
        self.crc = zlib.crc32(view, self.crc)
        done = 0
        try:
            while done < len(view):
                done += self._f.write(view[done:])
        except OSError as exc:  # (a full disk): the error names the file
            self.written += done
            raise OSError(exc.errno, exc.strerror, self.path) from None
        self.written += done
        return done

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


def _compress(compression: str, raw: bytes) -> bytes:
    """A chunk's body (in the compression thread: both libraries release the GIL)."""
    if compression == "zstd":
        import zstandard

        return zstandard.compress(raw)
    import lz4.frame

    return lz4.frame.compress(raw)


# A Message record's fixed part: opcode 0x05, record length, channel id, sequence, log time,


class McapWriter:
    """Topics registered once; raw CDR messages appended; summary and metadata written by
    :meth:`finish`.

    The messages of a chunk are packed by this class (one ``struct.pack`` and two appends a
    message; the chunk's message indexes packed by numpy when it is full), and everything else
    (header, schemas, channels, chunk indexes, statistics, metadata, summary offsets, footer) is
    written with the ``mcap`` package's record classes: the file is the one ``mcap.writer.Writer``
    writes, at a fifth of its cost per message. Schema and channel records go to the data section
    when registered, ahead of the chunk that holds their first message, so a file cut short reads
    up to its last complete chunk.
    """

    def __init__(
        self, path: str, compression: str = "zstd", chunk_size: int = 1 << 20, force: bool = False
    ):
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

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
        self.compression = "" if compression == "none" else compression
        self.chunk_size = chunk_size
        self._fh = _DirectFile(path)  # unbuffered: each finished chunk reaches the disk
        self._rb = RecordBuilder()
        self._pending = None  # (future of the compressed body, raw chunk, its index)
        self._batch_types: dict = {}
        self._pool = None
        try:
            self._fh.write(MAGIC)
            Header(profile="ros2", library="piezo_scanner").write(self._rb)
            self._flush()
        except OSError:  # not even the header fits (a full disk): leave no file behind
            self._fh.close()
            os.unlink(path)
            raise
        self._schemas: dict[str, object] = {}  # type name -> mcap Schema
        self._channel_records: dict[int, object] = {}  # id -> mcap Channel
        self.channels: dict[str, int] = {}
        self._chunk = bytearray()
        self._index: dict[int, tuple[list, list]] = {}  # channel -> (log times, offsets)
        self._counts: dict[int, int] = {}
        self._chunk_indexes: list = []
        self._metadata_indexes: list = []
        self._n_messages = 0
        self._t_min: int | None = None
        self._t_max = 0
        self._n_metadata = 0
        self.closed = False

    def _flush(self) -> None:
        self._write_pending()  # records follow the chunk before them
        self._fh.write(self._rb.end())

    def add_topic(self, topic: str, type_name: str, qos: str, timeline: bool = False) -> int:
        """The channel id of ``topic``: registered on first call, with message encoding cdr, the
        ros2msg schema of ``type_name`` (registered once per type), ``qos`` (see :func:`qos_yaml`)
        as offered_qos_profiles and the type's hash as topic_type_hash; a topic already added keeps
        its channel. (``timeline``: for the writer of a split recording, bagset.SplitWriter; one
        file has no use for it.)
        """
        from mcap.records import Channel, Schema

        if topic in self.channels:
            return self.channels[topic]
        if type_name not in self._schemas:
            schema = Schema(
                id=len(self._schemas) + 1,
                name=type_name.replace("/msg/", "/").replace("/", "/msg/", 1),
                encoding="ros2msg",
                data=schema_text(type_name).encode(),
            )
            schema.write(self._rb)
            self._flush()
            self._schemas[type_name] = schema
        cid = len(self.channels) + 1
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name].id,
            metadata={"offered_qos_profiles": qos, "topic_type_hash": type_hash(type_name)},
        )
        channel.write(self._rb)
        self._flush()
        self._channel_records[cid] = channel
        self.channels[topic] = cid
        self._counts[cid] = 0
        return cid

    def write(
        self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0
    ) -> None:
        """Append one CDR message to ``channel``: ``publish_time_ns`` the sample's simulated
        stamp, ns; ``log_time_ns`` the recorder's wall-clock receive time, ns since the epoch, or
        the simulated stamp (the recorder's ``log_time`` simulated; written offline).
        """
        chunk = self._chunk
        index = self._index.get(channel)
        if index is None:
            index = self._index[channel] = ([], [])
        index[0].append(log_time_ns)
        index[1].append(len(chunk))
        chunk += MESSAGE.pack(
            5, MESSAGE_FIXED + len(data), channel, sequence, log_time_ns, publish_time_ns
        )
        chunk += data
        if len(chunk) >= self.chunk_size:
            self._finish_chunk()

    def write_batch(
        self, channel: int, data: bytes, size: int, log_time_ns, publish_time_ns, sequence: int
    ) -> None:
        """Append ``len(data) // size`` messages of ``size`` bytes each (``data``: them joined) to
        ``channel``, packed by numpy in one go: what :meth:`write` does for each, at a fraction of
        its cost a message. ``publish_time_ns``: an array, one a message; ``log_time_ns``: an
        array, or one time for all; ``sequence``: the first message's, counting up (mod 2**32)."""

        n = len(data) // size
        dtype = self._batch_types.get(size)
        if dtype is None:
            dtype = self._batch_types[size] = np.dtype(
                [
                    ("op", "u1"),
                    ("length", "<u8"),
                    ("channel", "<u2"),
                    ("sequence", "<u4"),
                    ("log", "<u8"),
                    ("publish", "<u8"),
                    ("data", f"V{size}"),
                ]
            )
        rec = np.empty(n, dtype)
        rec["op"] = 5
        rec["length"] = MESSAGE_FIXED + size
        rec["channel"] = channel
        rec["sequence"] = (sequence + np.arange(n, dtype=np.uint64)) & 0xFFFFFFFF
        rec["log"] = log_time_ns
        rec["publish"] = publish_time_ns
        rec["data"] = np.frombuffer(data, f"V{size}", n)
        chunk = self._chunk
        index = self._index.get(channel)
        if index is None:
            index = self._index[channel] = ([], [])
        logs = rec["log"].tolist()
        index[0].extend(logs)
        index[1].extend(range(len(chunk), len(chunk) + n * dtype.itemsize, dtype.itemsize))
        chunk += rec.tobytes()
        if len(chunk) >= self.chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        """Hand the pending messages to the compression thread, to become a Chunk record followed
        by its Message Index records (:meth:`_write_chunk`). One chunk is compressed at a time
        while the messages of the next are packed: zstd and lz4 release the GIL, so the compression
        of a chunk (~10 ms for 1 MB of the graph's messages with zstd) runs on the other core
        instead of in the recorder's thread. The chunk before is written first."""
        if not self._index:
            return
        raw = bytes(self._chunk)
        index = self._index
        self._chunk = bytearray()
        self._index = {}
        self._write_pending()
        if not self.compression:
            self._write_chunk(raw, raw, index)
            return
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-compress")
        self._pending = (self._pool.submit(_compress, self.compression, raw), raw, index)

    def poll(self) -> None:
        """Write the chunk compressed in the meantime, if it is done (so that it reaches the disk
        without waiting for the next chunk to fill)."""
        if self._pending is not None and self._pending[0].done():
            self._write_pending()

    def _write_pending(self) -> None:
        """Write the chunk still being compressed, if there is one (before any other record)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            future, raw, index = pending
            self._write_chunk(raw, future.result(), index)

    def _write_chunk(self, raw: bytes, body: bytes, index: dict) -> None:
        """The Chunk record of ``raw`` (compressed: ``body``) and its Message Index records; its
        Chunk Index kept for the summary."""

        from mcap.records import ChunkIndex

        t_min = min(min(t) for t, _ in index.values())
        t_max = max(max(t) for t, _ in index.values())
        comp = self.compression.encode()
        content = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(body)
        start = self._fh.tell()
        head = CHUNK.pack(6, content, t_min, t_max, len(raw), zlib.crc32(raw))
        self._fh.write(
            head + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(body)) + body
        )
        chunk_length = self._fh.tell() - start
        offsets, parts, pos = {}, [], self._fh.tell()
        for cid, (times, offs) in sorted(index.items()):
            pairs = np.empty((len(times), 2), dtype="<u8")
            pairs[:, 0], pairs[:, 1] = times, offs
            entries = pairs.tobytes()
            record = struct.pack("<BQHI", 7, 2 + 4 + len(entries), cid, len(entries)) + entries
            offsets[cid] = pos
            pos += len(record)
            parts.append(record)
            self._counts[cid] += len(times)
            self._n_messages += len(times)
        self._fh.write(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_min,
                message_end_time=t_max,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=pos - start - chunk_length,
                compression=self.compression,
                compressed_size=len(body),
                uncompressed_size=len(raw),
            )
        )
        self._t_min = t_min if self._t_min is None else min(self._t_min, t_min)
        self._t_max = max(self._t_max, t_max)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Add a metadata record ``name``, its values written as strings."""
        from mcap.records import Metadata, MetadataIndex

        self._write_pending()  # (its offset is where the file stands after the chunk)
        offset = self._fh.tell()
        Metadata(name=name, metadata={k: str(v) for k, v in data.items()}).write(self._rb)
        length = self._rb.count
        self._flush()
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._n_metadata += 1

    def topic_rows(self) -> list[tuple[str, str, str, str, int]]:
        """(topic, type, offered_qos_profiles, type hash, messages written so far) of each channel,
        in the order they were added (:func:`bag_metadata_yaml`'s ``topics``)."""
        names = {sc.id: sc.name for sc in self._schemas.values()}
        return [
            (
                ch.topic,
                names[ch.schema_id],
                ch.metadata["offered_qos_profiles"],
                ch.metadata["topic_type_hash"],
                self._counts[cid],
            )
            for cid, ch in self._channel_records.items()
        ]

    @property
    def times(self) -> tuple[int | None, int, int]:
        """(first log time or None, last log time, messages) of the finished chunks."""
        return self._t_min, self._t_max, self._n_messages

    def rosbag2_yaml(self) -> str:
        """The ``serialized_metadata`` of the ``rosbag2`` record: the topics with the messages
        written so far (those of finished chunks), the first and last log time."""
        return bag_metadata_yaml(
            os.path.basename(self.path), self.topic_rows(), self._t_min, self._t_max, ros_distro()
        )

    def abandon(self) -> None:
        """Close the file as it is, without the pending chunk, the summary or the footer (after a
        write that failed: a full disk); it reads up to its last complete chunk, as a killed
        writer's (``recover=True``). A later :meth:`finish` does nothing."""
        if self.closed:
            return
        self.closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pending = None
        self._fh.close()

    def finish(self) -> None:
        """Write the last chunk, the ``rosbag2`` metadata record, the summary and footer and close
        the file; a second call does nothing."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Statistics, SummaryOffset

        if self.closed:
            return
        self._finish_chunk()
        self._write_pending()
        if self._pool is not None:
            self._pool.shutdown()
        self.metadata("rosbag2", {"serialized_metadata": self.rosbag2_yaml()})
        self._write_pending()
        DataEnd(data_section_crc=self._fh.crc).write(self._rb)
        self._flush()
        summary_start = self._fh.tell()
        sb = RecordBuilder()
        groups = []
        stats = Statistics(
            message_count=self._n_messages,
            schema_count=len(self._schemas),
            channel_count=len(self.channels),
            attachment_count=0,
            metadata_count=self._n_metadata,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_min or 0,
            message_end_time=self._t_max,
            channel_message_counts={c: n for c, n in self._counts.items() if n},
        )
        for opcode, records in (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channel_records.values())),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ):
            if not records:
                continue
            g0 = sb.count
            for r in records:
                r.write(sb)
            groups.append(SummaryOffset(opcode, summary_start + g0, sb.count - g0))
        offsets_start = summary_start + sb.count
        for g in groups:
            g.write(sb)
        summary = sb.end()
        # the summary's CRC: from its start up to the footer's crc field (the MCAP specification)
        crc = zlib.crc32(
            FOOTER.pack(2, 20, summary_start, offsets_start, 0)[:-4], zlib.crc32(summary)
        )
        footer = FOOTER.pack(2, 20, summary_start, offsets_start, crc)
        self._fh.write(summary + footer + MAGIC)
        self._fh.close()
        self.closed = True
