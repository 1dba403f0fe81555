"""MCAP files of the ROS 2 profile read without rclpy: the messages chunk by chunk, the metadata,
the channels, with every CRC checked (:data:`CHECK_CRCS`): a chunk that fails is skipped and named
(:func:`iter_raw`'s ``damaged``), a summary or data section that fails is refused
(:class:`DamagedRecording`).
"""

from __future__ import annotations

import functools
import io
import os
import struct
import zlib
from typing import Iterator

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.recordings.mcap_records import (
    CHUNK,
    DATA_END,
    FOOTER,
    MAGIC,
    MESSAGE,
    MESSAGE_FIXED,
    MESSAGE_HEAD,
    RECORD,
)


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


# Checked on reading (:func:`iter_raw`, :func:`read_metadata`): each chunk's CRC of its
# uncompressed records, the data section's CRC (DataEnd) and the summary's (Footer); a CRC of 0 is
# not set and not checked.
CHECK_CRCS = True
_BLOCK = 1 << 22  # bytes read at a time for a CRC over a part of the file


class DamagedRecording(PiezoScannerError):
    """A recording whose summary, or whose data section outside its chunks, fails its check: the
    metadata or the index of the file cannot be trusted, and the file is refused."""


class CutShort(PiezoScannerError):
    """A file whose writer stopped before it finished a chunk: no message to read."""


class BadChunk(ValueError):
    """A chunk that cannot be read as written: CRC, header or records."""


def iter_raw(
    path: str, recover: bool = False, damaged: list | None = None
) -> Iterator[tuple[str, str, bytes, int, int]]:
    """(topic, schema name, data, log_time, publish_time) of every message, in file order.

    With ``recover`` a file without summary or footer (its writer was killed) is read linearly up to
    its last complete chunk. A file that is not MCAP, cannot be read, or is cut short before its
    first complete message raises a PiezoScannerError that says which.

    Every chunk is checked before any of its messages is given: its header against the chunk
    index, its records' CRC (``uncompressed_crc``), their framing. A chunk that fails is skipped
    whole, and ``{"offset", "topics", "reason"}`` (its byte offset, the topics the index says it
    holds, why) is appended to ``damaged``; without a ``damaged`` list the first bad chunk raises a
    :class:`DamagedRecording` naming it. A summary that fails its CRC, or a data section that fails
    its CRC with no bad chunk to account for it (a schema, channel, metadata or message index record
    changed), raises a :class:`DamagedRecording`.
    """
    for names, rows in iter_chunks(path, recover, damaged):
        for cid, log, pub, data in rows:
            topic, schema = names[cid]
            yield topic, schema, data, log, pub


def iter_chunks(path: str, recover: bool = False, damaged: list | None = None, parse=None):
    """The messages of :func:`iter_raw` a chunk at a time: (channels, ``parse(records,
    channels)``) of each chunk in file order, a message outside any chunk as a chunk of its own;
    ``channels``: channel id -> (topic, schema name); ``records``: the chunk's uncompressed records,
    checked. ``parse``: :func:`chunk_messages` (the default) or :func:`chunk_runs`; a
    :class:`BadChunk` it raises makes the chunk a damaged one. ``recover``, ``damaged`` and the
    errors are :func:`iter_raw`'s."""
    size = check_mcap(path)
    bad: list = [] if damaged is None else damaged
    parse = chunk_messages if parse is None else parse
    with open(path, "rb") as fh:
        try:
            if recover:
                yield from _linear_messages(fh, path, size, bad, damaged is not None, parse)
            else:
                yield from _indexed_messages(fh, path, size, bad, damaged is not None, parse)
        except PiezoScannerError:
            raise
        except Exception as exc:  # noqa: BLE001 - the mcap reader's errors: a damaged file
            raise PiezoScannerError(
                f"parameter 'FILE': {path} is a damaged MCAP file ({_reason(exc)}; "
                "accepted: a complete MCAP recording)"
            ) from None


def _bad_chunk(path: str, entry: dict, keep: bool, bad: list) -> None:
    """Note a chunk that failed in ``bad``, or refuse the file when the caller keeps no list."""
    if not keep:
        raise DamagedRecording(f"parameter 'FILE': {path}: {chunk_text(entry)}")
    bad.append(entry)


def chunk_text(entry: dict) -> str:
    """One damaged chunk, for a message: 'chunk at byte N [of FILE] (topics) fails ...: reason'
    (FILE: the file of a split recording that holds it)."""
    topics = f" ({', '.join(entry['topics'])})" if entry.get("topics") else ""
    where = f" of {entry['file']}" if entry.get("file") else ""
    return f"the chunk at byte {entry['offset']}{where}{topics} is skipped: {entry['reason']}"


def _crc_of(fh, start: int, stop: int, crc: int = 0) -> int:
    """zlib.crc32 of bytes [start, stop) of ``fh``, continuing ``crc``."""
    fh.seek(start)
    while start < stop:
        block = fh.read(min(_BLOCK, stop - start))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        start += len(block)
    return crc


def _footer(fh, path: str, size: int) -> tuple[int, int] | None:
    """(summary start, data section CRC) of a file that ends with a footer and the magic, its
    summary's CRC checked (a DamagedRecording when it fails); None when it does not end so (its
    writer did not finish: the mcap reader says what it finds)."""
    if size < 2 * len(MAGIC) + FOOTER.size:
        return None
    fh.seek(size - len(MAGIC) - FOOTER.size)
    tail = fh.read(FOOTER.size + len(MAGIC))
    op, length, start, _offsets, crc = FOOTER.unpack_from(tail)
    if tail[-len(MAGIC) :] != MAGIC or op != 0x02 or length != 20:
        return None
    end = size - len(MAGIC) - 4  # the summary's CRC runs up to the footer's crc field
    if start == 0:  # no summary
        return None
    if not (len(MAGIC) <= start <= end):
        raise DamagedRecording(
            f"parameter 'FILE': {path} is damaged: its footer puts the summary at byte {start} "
            f"(accepted: {len(MAGIC)} to {end})"
        )
    if CHECK_CRCS and crc and start and _crc_of(fh, start, end) != crc:
        raise DamagedRecording(
            f"parameter 'FILE': {path} is damaged: its summary (bytes {start}-{size}) fails its "
            "CRC check (accepted: an undamaged MCAP recording)"
        )
    data_crc = 0
    if start >= len(MAGIC) + DATA_END.size:
        fh.seek(start - DATA_END.size)
        op, length, data_crc = DATA_END.unpack(fh.read(DATA_END.size))
        if op != 0x0F or length != 4:
            raise DamagedRecording(
                f"parameter 'FILE': {path} is damaged: no DataEnd record before its summary at "
                f"byte {start} (accepted: an undamaged MCAP recording)"
            )
    return start, data_crc


def _data_section_refused(path: str, end: int) -> DamagedRecording:
    return DamagedRecording(
        f"parameter 'FILE': {path} is damaged: its data section (bytes 0-{end}) fails its CRC "
        "check outside its chunks, so its metadata, schemas or channels may have changed "
        "(accepted: an undamaged MCAP recording)"
    )


def read_chunk(record: bytes, index=None) -> bytes:
    """The uncompressed records of a whole Chunk record (opcode and length included), checked: its
    lengths, against ``index`` (its ChunkIndex) where given, and the CRC of the records when set
    (and :data:`CHECK_CRCS`). A :class:`BadChunk` says what fails."""
    if len(record) < CHUNK.size + 4:
        raise BadChunk(f"{len(record)} bytes, shorter than a chunk's header")
    op, length, t0, t1, usize, crc = CHUNK.unpack_from(record)
    if op != 0x06 or 9 + length != len(record):
        raise BadChunk(f"opcode {op:#04x}, length {length} (expected 0x06, {len(record) - 9})")
    (clen,) = struct.unpack_from("<I", record, CHUNK.size)
    at = CHUNK.size + 4 + clen
    if at + 8 > len(record):
        raise BadChunk(f"a compression name of {clen} bytes runs past the chunk's end")
    compression = record[CHUNK.size + 4 : at].decode("ascii", "replace")
    (rlen,) = struct.unpack_from("<Q", record, at)
    if at + 8 + rlen != len(record):
        raise BadChunk(f"records of {rlen} bytes (the record holds {len(record) - at - 8})")
    body = record[at + 8 :]
    if index is not None:
        got = (t0, t1, usize, compression, rlen)
        want = (
            index.message_start_time,
            index.message_end_time,
            index.uncompressed_size,
            index.compression,
            index.compressed_size,
        )
        if got != want:
            raise BadChunk(f"its header (times, sizes, compression) {got} differs from its index's")
    try:
        if compression == "zstd":
            import zstandard

            declared = zstandard.frame_content_size(body)
            if declared not in (-1, usize):  # (-1: the frame does not say)
                raise BadChunk(f"its zstd frame holds {declared} bytes, its header says {usize}")
            raw = zstandard.ZstdDecompressor().decompress(body, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            raw = lz4.frame.decompress(body)
        elif compression == "":
            raw = body
        else:
            raise BadChunk(f"compression {compression!r} (accepted: zstd, lz4 or none)")
    except BadChunk:
        raise
    except Exception as exc:  # noqa: BLE001 - the decompressor's errors: damaged records
        raise BadChunk(f"its records do not decompress ({_reason(exc)})") from None
    if len(raw) != usize:
        raise BadChunk(f"{len(raw)} bytes uncompressed, its header says {usize}")
    if CHECK_CRCS and crc and zlib.crc32(raw) != crc:
        raise BadChunk(
            f"its records fail their CRC check (CRC32 {zlib.crc32(raw):#010x}, "
            f"recorded {crc:#010x})"
        )
    return raw


def _record_error(raw: bytes, pos: int, channels) -> str | None:
    """Why the record at byte ``pos`` of a chunk's records cannot be read (it runs past their end,
    or is a message too short or of a channel ``channels`` does not hold); None when it can."""
    n = len(raw)
    if pos + 9 > n:
        return f"a record header at byte {pos} of {n} runs past the records' end"
    op, length = RECORD.unpack_from(raw, pos)
    if pos + 9 + length > n:
        return f"a record of {length} bytes at byte {pos} of {n} runs past their end"
    if op == 0x05:
        if length < MESSAGE_HEAD.size:
            return f"a message record of {length} bytes at byte {pos}"
        cid = MESSAGE_HEAD.unpack_from(raw, pos + 9)[0]
        if cid not in channels:
            return f"a message of channel {cid}, which the file does not define"
    return None


def chunk_messages(raw: bytes, channels) -> list[tuple[int, int, int, bytes]]:
    """(channel id, log time, publish time, data) of each Message record of a chunk's uncompressed
    records (other records skipped); a :class:`BadChunk` for a record that runs past their end, or
    a message of a channel ``channels`` does not hold."""
    out, pos, n = [], 0, len(raw)
    record, head = RECORD.unpack_from, MESSAGE_HEAD.unpack_from
    while pos < n:
        if pos + 9 > n:
            raise BadChunk(_record_error(raw, pos, channels))
        op, length = record(raw, pos)
        end = pos + 9 + length
        if end > n:
            raise BadChunk(_record_error(raw, pos, channels))
        if op == 0x05:
            if length < MESSAGE_HEAD.size:
                raise BadChunk(_record_error(raw, pos, channels))
            cid, _, log, pub = head(raw, pos + 9)
            if cid not in channels:
                raise BadChunk(_record_error(raw, pos, channels))
            out.append((cid, log, pub, raw[pos + 9 + MESSAGE_HEAD.size : end]))
        pos = end
    return out


class MessageRuns:
    """The Message records of a chunk's records (:func:`chunk_runs`), as runs of consecutive
    records of one length: ``runs`` [(byte offset, count, content length), ...] in order, in
    ``records``; ``len()`` the messages. :func:`run_records` views a run as numpy arrays."""

    __slots__ = ("records", "runs", "count")

    def __init__(self, records: bytes, runs: list, count: int):
        self.records, self.runs, self.count = records, runs, count

    def __len__(self) -> int:
        return self.count


_PROBE = 1024  # records checked at once at the start of a run (doubling as the run goes on)


def chunk_runs(raw: bytes, channels) -> MessageRuns:
    """The Message records of a chunk's uncompressed records as :func:`chunk_messages` reads them,
    the same records and the same :class:`BadChunk`, found by numpy a run of records of one length
    at a time (the recorder writes each topic's messages in batches): each record of a run is
    checked where the one before it ends (a message's opcode, its length, a channel of
    ``channels``), the first that is not goes through the checks of one record."""

    n = len(raw)
    known = np.zeros(1 << 16, bool)  # by channel id: whether ``channels`` holds it
    known[[c for c in channels if 0 <= c < 1 << 16]] = True
    runs, count, pos = [], 0, 0
    record = RECORD.unpack_from
    while pos < n:
        why = _record_error(raw, pos, channels)
        if why is not None:
            raise BadChunk(why)
        op, length = record(raw, pos)
        step = 9 + length
        if op != 0x05:
            pos += step
            continue
        c, probe = 1, _PROBE
        while True:
            fit = (n - pos) // step - c  # the records of this length that fit after those taken
            if fit <= 0:
                break
            m = min(fit, probe)
            view = np.ndarray((m,), _run_head(step), raw, pos + c * step)
            ok = (view["op"] == 5) & (view["length"] == length) & known[view["channel"]]
            fails = np.flatnonzero(~ok)
            stop = int(fails[0]) if fails.size else m
            c += stop
            if stop < m:
                break
            probe *= 2
        runs.append((pos, c, length))
        count += c
        pos += c * step
    return MessageRuns(raw, runs, count)


@functools.lru_cache(maxsize=64)
def _run_head(step: int):

    return np.dtype(
        {
            "names": ["op", "length", "channel"],
            "formats": ["u1", "<u8", "<u2"],
            "offsets": [0, 1, 9],
            "itemsize": step,
        }
    )


@functools.lru_cache(maxsize=256)
def _run_dtype(step: int, fields: tuple):

    names = ["channel", "log", "publish"] + [f[0] for f in fields]
    formats = ["<u2", "<u8", "<u8"] + [f[1] for f in fields]
    offsets = [9, 15, 23] + [9 + MESSAGE_HEAD.size + f[2] for f in fields]
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})


def run_records(records: bytes, offset: int, count: int, length: int, fields: tuple = ()):
    """The ``count`` Message records of content length ``length`` from byte ``offset`` of
    ``records`` (a run of :class:`MessageRuns`) as a numpy structured array over the bytes (no
    copy): ``channel``, ``log``, ``publish``, and each of ``fields`` ((name, numpy format, byte
    offset in the message's data), ...) of their data."""

    return np.ndarray((count,), _run_dtype(9 + length, tuple(fields)), records, offset)


def run_data(records: bytes, offset: int, length: int, i: int) -> bytes:
    """The data of message ``i`` of the run of content length ``length`` at byte ``offset``."""
    at = offset + i * (9 + length) + 9 + MESSAGE_HEAD.size
    return records[at : at + length - MESSAGE_HEAD.size]


def _indexed_messages(fh, path: str, size: int, bad: list, keep: bool, parse=chunk_messages):
    """What :func:`iter_chunks` yields, for a file with a summary: the messages of each chunk of
    the chunk index in turn, in file order, one chunk in memory at a time, each checked first
    (:func:`read_chunk`). The data section's CRC is computed on the way (the chunks are read in
    file order, and the bytes between them)."""
    from mcap.reader import make_reader

    tail = _footer(fh, path, size)
    fh.seek(0)
    reader = make_reader(fh)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:  # no index: mcap reads the file linearly
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            names = {channel.id: (channel.topic, schema.name if schema else "")}
            one = MESSAGE.pack(
                5,
                MESSAGE_FIXED + len(msg.data),
                channel.id,
                msg.sequence,
                msg.log_time,
                msg.publish_time,
            )
            yield names, parse(one + msg.data, names)
        return
    names = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id) if ch.schema_id else None
        names[cid] = (ch.topic, schema.name if schema else "")
    data_end = tail[0] - DATA_END.size if tail else 0
    data_crc = tail[1] if tail and CHECK_CRCS else 0
    pos, crc, before, in_order = 0, 0, len(bad), True
    for index in summary.chunk_indexes:
        start, length = index.chunk_start_offset, index.chunk_length
        entry = {
            "offset": start,
            "topics": sorted(names[c][0] for c in index.message_index_offsets if c in names),
        }
        in_order = in_order and pos <= start and start + length <= data_end
        if data_crc and in_order:
            crc = _crc_of(fh, pos, start, crc)
            pos = start + length
        fh.seek(start)
        record = fh.read(length)
        if data_crc and in_order:
            crc = zlib.crc32(record, crc)
        try:
            rows = parse(read_chunk(record, index), names)
        except BadChunk as exc:
            _bad_chunk(path, {**entry, "reason": str(exc)}, keep, bad)
            continue
        del record
        yield names, rows
        del rows
    if data_crc and not in_order:  # (chunks not in file order: the data section read again)
        pos, crc = 0, 0
    if data_crc and _crc_of(fh, pos, data_end, crc) != data_crc and len(bad) == before:
        raise _data_section_refused(path, data_end)


def _linear_messages(fh, path: str, size: int, bad: list, keep: bool, parse=chunk_messages):
    """What :func:`iter_chunks` yields with ``recover``: the records in file order, up to the
    footer or the first record that does not fit in the file (the torn end of a killed writer's
    file); chunks checked as by :func:`_indexed_messages`, the data section's CRC where a DataEnd
    record is reached."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    schemas, channels, names = {}, {}, {}
    n, pos, crc, before, why = 0, len(MAGIC), zlib.crc32(MAGIC), len(bad), "its end"
    fh.seek(pos)
    while pos + 9 <= size:
        head = fh.read(9)
        op, length = RECORD.unpack(head)
        if length > size - pos - 9:
            why = f"a record of {length} bytes at byte {pos}, past the end of the file"
            break
        body = fh.read(length)
        if op == 0x0F:  # DataEnd: the data section's CRC, then the summary
            (data_crc,) = struct.unpack_from("<I", body) if length >= 4 else (0,)
            if CHECK_CRCS and data_crc and data_crc != crc and len(bad) == before:
                raise _data_section_refused(path, pos)
            return
        crc = zlib.crc32(body, zlib.crc32(head, crc))
        rows = None
        try:
            if op == 0x03:
                rec = Schema.read(ReadDataStream(io.BytesIO(body)))
                schemas[rec.id] = rec
            elif op == 0x04:
                rec = Channel.read(ReadDataStream(io.BytesIO(body)))
                channels[rec.id] = rec
                sc = schemas.get(rec.schema_id)
                names[rec.id] = (rec.topic, sc.name if sc else "")
            elif op == 0x02:  # a footer without DataEnd before it
                return
            elif op == 0x05:  # a message outside any chunk
                rows = parse(head + body, names)
        except Exception as exc:  # noqa: BLE001 - a record that does not parse: read up to it
            why = f"a record at byte {pos} that does not parse ({_reason(exc)})"
            break
        if op == 0x06:
            try:
                rows = parse(read_chunk(head + body), names)
            except BadChunk as exc:
                _bad_chunk(path, {"offset": pos, "topics": [], "reason": str(exc)}, keep, bad)
        if rows is not None and len(rows):
            n += len(rows)
            yield names, rows
        rows = None
        pos += 9 + length
    if n == 0:
        raise CutShort(
            f"parameter 'FILE': {path} is cut short: its {size} bytes end before its first "
            f"complete message ({why}; accepted: an MCAP recording with at least one complete "
            "chunk)"
        )


def _reason(exc: Exception) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def read_metadata(path: str, recover: bool = False) -> dict[str, dict[str, str]]:
    """name -> {key: value} of every metadata record of the MCAP file at ``path``: through its
    summary's index, its summary's CRC checked (a :class:`DamagedRecording` when it fails); with
    ``recover``, the metadata records met reading the file linearly up to its torn end."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Metadata

    with open(path, "rb") as fh:
        if not recover:
            _footer(fh, path, os.fstat(fh.fileno()).st_size)
            fh.seek(0)
            return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
        out, size, pos = {}, os.fstat(fh.fileno()).st_size, len(MAGIC)
        while pos + 9 <= size:
            fh.seek(pos)
            op, length = RECORD.unpack(fh.read(9))
            if length > size - pos - 9 or op in (0x0F, 0x02):
                break
            if op == 0x0C:
                try:
                    m = Metadata.read(ReadDataStream(io.BytesIO(fh.read(length))))
                except Exception:  # noqa: BLE001 - a record that does not parse: the ones before it
                    break
                out[m.name] = dict(m.metadata)
            pos += 9 + length
        return out


def channel_encodings(path: str) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, message encoding) of every channel, read from the
    start of the file (a killed writer's file too); a PiezoScannerError for a file that is not MCAP.
    """
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    check_mcap(path)
    schemas, out = {}, {}
    with open(path, "rb") as fh:
        try:  # a finished file: its summary's channels, without reading the chunks
            from mcap.reader import make_reader

            summary = make_reader(fh).get_summary()
            if summary is not None and summary.channels:
                for ch in summary.channels.values():
                    sc = summary.schemas.get(ch.schema_id)
                    out.setdefault(
                        ch.topic,
                        (sc.name if sc else "", sc.encoding if sc else "", ch.message_encoding),
                    )
                return out
        except Exception:  # noqa: BLE001 - no summary: read from the start
            fh.seek(0)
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
