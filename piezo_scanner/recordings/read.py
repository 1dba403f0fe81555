"""Recordings read back into numpy: ``piezo_scanner.recordings.read.load(path)`` (the analysis
and the tests use it)."""

from __future__ import annotations

import array
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.config import flatten, params_from_text
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.loop.run_record import runs_of  # noqa: F401  (read.runs_of)
from piezo_scanner.recordings.bagset import recording_files
from piezo_scanner.recordings.mcap_reader import (
    CutShort,
    DamagedRecording,
    iter_chunks,
    read_metadata,
)
from piezo_scanner.recordings.regimes import initial_parameters
from piezo_scanner.recordings.sample_runs import SampleRuns


@dataclass
class Recording:
    """Per-sample arrays by topic (sorted by sample, duplicates dropped) and the file's metadata."""

    drive: np.ndarray  # (N, 3): sample, x_plus, y_plus
    measurement: np.ndarray  # (N, 5): sample, V_x-, V_y-, d_x (m), d_y (m)
    reference: dict  # start_sample -> (x, y, desired_dx) arrays
    status: list  # decoded ScannerStatus as dicts (needs the generated messages) or []
    counts: dict  # messages per topic, as recorded (duplicates included)
    metadata: dict = field(default_factory=dict)
    recovered: bool = False
    # (log, publish) times, ns, of the first and the last Measurement in the file: receive wall
    # time, stamp
    measurement_times: tuple | None = None
    # topic -> copies of a sample after the first valid one
    duplicates: dict = field(default_factory=dict)
    # topic -> copies non-finite or out of range (never kept)
    rejected: dict = field(default_factory=dict)
    # topic -> valid copies from a sender other than the loop's
    foreign: dict = field(default_factory=dict)
    # topic -> the loop's sender_id on that topic; a tuple of them, in order, when a restarted node
    # took over; None: no sample
    senders: dict = field(default_factory=dict)
    # topic -> messages skipped as unreadable: of the wrong size or byte order, or that do not
    # decode (never kept; :func:`load`)
    malformed: dict = field(default_factory=dict)
    # the chunks skipped as damaged, in file order: {"offset", "topics", "reason"} each
    # (mcap_reader.iter_raw); the samples they held are missing
    damaged: list = field(default_factory=list)
    # the samples the loop's plant drove zero for want of a drive (zero_drive: a controller fault);
    # ``drive`` holds 0 for them, what the plant applied, whatever drive came late
    zero_driven: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def real_time_factor(self) -> float:
        """Simulated time over wall time between the first and last measurement the recorder
        received; 0 (unknown) when the log times are not the recorder's wall clock (log_time
        simulated, an offline run)."""
        log_time = str(self.metadata.get("piezo_scanner.recording", {}).get("log_time", "wall"))
        if self.measurement_times is None or not log_time.startswith("wall"):
            return 0.0
        (log0, pub0), (log1, pub1) = self.measurement_times
        return (pub1 - pub0) / (log1 - log0) if log1 > log0 else 0.0

    def desired_dx(self, n: int | None = None) -> np.ndarray:
        """The desired d_x (m) of samples 0 .. n - 1 from the reference blocks, by their start
        sample; NaN where no block covers a sample. ``n`` defaults to the end of the last block."""
        return self.reference_samples(2, n)

    def reference_samples(self, column: int, n: int | None = None) -> np.ndarray:
        """Column 0 (r_x), 1 (r_y) or 2 (desired d_x) of the reference blocks by sample index
        (NaN where none)."""
        if n is None:
            n = max((k + len(v[column]) for k, v in self.reference.items()), default=0)
        out = np.full(n, np.nan)
        for k in sorted(self.reference, reverse=True):  # the lowest start wins where blocks overlap
            v = self.reference[k][column]
            if k < n:
                out[k : min(n, k + len(v))] = v[: max(0, n - k)]
        return out

    def samples(self) -> "Samples":
        """Drive, measurement and desired path joined on the sample index, up to the last sample
        that both drive and measurement have (see :class:`Samples`)."""
        kd = self.drive[:, 0].astype(np.int64)
        km = self.measurement[:, 0].astype(np.int64)
        # the record ends with the last sample both topics reached (an interrupted loop has the next
        # drive in flight): samples past it are not gaps
        n = int(min(kd.max(initial=-1), km.max(initial=-1))) + 1
        u = np.full((n, 2), np.nan)
        m = np.full((n, 4), np.nan)
        _put(u, kd, self.drive[:, 1:3], n)
        _put(m, km, self.measurement[:, 1:5], n)
        desired = self.desired_dx(n)
        gaps = {
            "drive": _index_gaps(np.isfinite(u[:, 0])),
            "measurement": _index_gaps(np.isfinite(m[:, 0])),
            "reference": _index_gaps(np.isfinite(desired)),
        }
        return Samples(n, u, m, desired, gaps, list(self.damaged))

    @property
    def run_info(self) -> dict:
        """How the run was made (mode, overrides, ...), as the recorder stored it; {} if it did
        not."""
        return run_info_of(self.metadata)

    @property
    def rate_hz(self) -> float:
        return float(self.metadata.get("piezo_scanner.recording", {}).get("rate_hz", 20000.0))


def _put(out: np.ndarray, k: np.ndarray, rows: np.ndarray, n: int) -> None:
    """``out[k] = rows`` for the rows whose index k is below n. Rows sorted by index, each once (as
    :func:`load` gives them): those are the first ones, assigned from views, not copies."""
    if k.size < 2 or bool(np.all(k[1:] > k[:-1])):
        c = int(np.searchsorted(k, n))
        out[k[:c]] = rows[:c]
    else:
        out[k[k < n]] = rows[k < n]


def _index_gaps(present: np.ndarray) -> list[tuple[int, int]]:
    """Runs of missing samples, [(first, last), ...], in a boolean array of samples present."""
    miss = np.concatenate([[False], ~present, [False]])
    edges = np.flatnonzero(np.diff(miss.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def load(path: str, recover: bool | None = None) -> Recording:
    """Read a recording: an MCAP file, or a split recording (its directory or its metadata.yaml:
    its files in order, one chunk at a time, as one; :func:`.bagset.recording_files`). ``recover``
    (default: for each file, when it has no summary) reads a killed writer's file. Of a split
    recording, each metadata record is the last file's that holds it.

    Samples are joined on their index, not their position in the file. On each of ``drive`` and
    ``measurement``, the loop's senders (:func:`loop_senders`) are the ``sender_id`` with the most
    valid samples and those that take over from it (a restarted node: a new id on samples nobody
    else sent); the valid copies of every other sender (a rogue or second node sending the same
    samples) are counted in ``foreign`` and never kept. Of the loop senders' copies of a sample
    (retransmissions, a restarted node's first message from behind), the first valid one in the file
    is kept, as the loop used it; copies with a non-finite value, or outside the physical limits of
    the recorded config (``limits.limits_for``, as the loop checks them; when the file records a
    config), are counted in ``rejected`` and never kept.

    A message that cannot be read is skipped and counted in ``malformed`` by topic: a
    ``DriveCommand`` or ``Measurement`` of another size than its layout's or not little-endian CDR
    (:mod:`piezo_scanner.loop.wire`), a ``ReferenceBlock`` or ``ScannerStatus`` that does not
    deserialize, or a block whose three arrays differ in length. A file whose per-sample messages
    are mostly of the layout without ``sender_id`` is refused (PiezoScannerError: regenerate it);
    fewer such messages than readable ones are malformed.

    A chunk that fails its checks (mcap_reader.iter_raw: CRC, header, framing) is skipped and
    listed in ``damaged``; its samples are missing (:class:`Samples` is then not ``complete``). A
    damaged summary, or data section outside the chunks, is refused
    (mcap_reader.DamagedRecording)."""
    meta, parts, recovered = recording_parts(path, recover)
    limits = recorded_limits(meta, path)
    copies = {"drive": Copies(2), "measurement": Copies(4)}  # the valid copies, in file order
    by_generator, status, counts = {}, [], {}  # reference blocks: {sender: {start: arrays}}
    zero = {}  # zero_drive: {plant sender: the samples it drove zero}
    dup = {"drive": 0, "measurement": 0, "reference": 0}
    rej = {"drive": 0, "measurement": 0}
    bad = {"drive": 0, "measurement": 0, "reference": 0, "status": 0}
    old = {"drive": 0, "measurement": 0}  # of the layout without sender_id
    damaged: list = []
    first = last = None
    for topic, schema, data, log, pub in _messages(parts, damaged):
        counts[topic] = counts.get(topic, 0) + 1
        kind = schema.rsplit("/", 1)[-1]
        if kind == "DriveCommand" and topic.rsplit("/", 1)[-1] == "lost_measurement":
            continue  # an injected loss (docs/injection.md): counted in counts only
        if kind == "DriveCommand" and topic.rsplit("/", 1)[-1] == "zero_drive":
            try:
                k, _, _, _, _, sender = wire.unpack_drive(data)
            except ValueError:
                bad["drive"] += 1
                continue
            zero.setdefault(sender, set()).add(k)
        elif kind == "DriveCommand":
            try:
                k, _, _, x, y, sender = wire.unpack_drive(data)
            except wire.OldLayout:
                old["drive"] += 1
                continue
            except ValueError:
                bad["drive"] += 1
                continue
            if (limits is None or limits.drive_ok(x, y)) and _finite(x, y):
                copies["drive"].add(sender, k, (x, y))
            else:
                rej["drive"] += 1
        elif kind == "Measurement":
            try:
                k, _, _, vx, vy, dx, dy, sender = wire.unpack_measurement(data)
            except wire.OldLayout:
                old["measurement"] += 1
                continue
            except ValueError:
                bad["measurement"] += 1
                continue
            if (limits is None or limits.measurement_ok(vx, vy, dx, dy)) and _finite(
                vx, vy, dx, dy
            ):
                copies["measurement"].add(sender, k, (vx, vy, dx, dy))
            else:
                rej["measurement"] += 1
            first = first or (log, pub)
            last = (log, pub)
        elif kind == "ReferenceBlock":
            try:
                msg = unpack_reference_block(data)
            except ValueError:
                msg = None
            if msg is None or not len(msg.x) == len(msg.y) == len(msg.desired_dx):
                bad["reference"] += 1
                continue
            blocks = by_generator.setdefault(msg.sender_id, {})
            if msg.start_sample in blocks:
                dup["reference"] += 1
            else:
                blocks[msg.start_sample] = (msg.x, msg.y, msg.desired_dx)
        elif kind == "ScannerStatus":
            msg = status_of(data)
            if msg is MALFORMED:
                bad["status"] += 1
            elif msg is not None:
                status.append(msg)
    for topic, n in old.items():
        if n > len(copies[topic].sample) + rej[topic] + bad[topic]:  # the file's own layout
            kind = "DriveCommand" if topic == "drive" else "Measurement"
            raise PiezoScannerError(f"{path}: {wire.OldLayout(kind)}")
        bad[topic] += n
    kept, foreign, senders = {}, {}, {}
    named = named_senders(meta)
    for topic in ("drive", "measurement"):
        kept[topic], loop, dup[topic], foreign[topic] = copies.pop(topic).join(named.get(topic))
        senders[topic] = (loop[0] if len(loop) == 1 else tuple(loop)) if loop else None
    plants = senders["measurement"]
    plants = set(plants if isinstance(plants, tuple) else [plants])
    zero_driven = np.array(sorted(set().union(*(v for p, v in zero.items() if p in plants))))
    kept["drive"] = applied_drive(kept["drive"], zero_driven)
    gen = loop_generator(by_generator, meta)
    refs = by_generator.pop(gen, {}) if gen is not None else {}
    foreign["reference"] = sum(len(b) for b in by_generator.values())
    senders["reference"] = gen
    return Recording(
        kept["drive"],
        kept["measurement"],
        refs,
        status,
        counts,
        meta,
        recovered,
        (first, last) if first is not None else None,
        dup,
        rej,
        foreign,
        senders,
        bad,
        damaged,
        zero_driven.astype(np.int64),
    )


def recording_parts(path: str, recover: bool | None = None) -> tuple[dict, list, bool]:
    """(metadata, parts, recovered) of the recording at ``path`` (a file or a split recording,
    :func:`.bagset.recording_files`): its metadata records, each as the latest file holds it and
    decoded from JSON where it can be; (file, recover) of each of its files, in order (``recover``
    None: for each file, whether it has no summary); whether any file is read recovered."""
    meta, parts = {}, []
    for part in recording_files(path):
        recover_part = recover
        if recover_part is None:
            try:
                found = read_metadata(part)
                recover_part = False
            except DamagedRecording:
                raise
            except Exception:  # noqa: BLE001 - no summary: the writer did not finish
                recover_part = True
        if recover_part:  # the metadata records before the torn end (none: the writer was killed)
            found = read_metadata(part, recover=True)
        # each record as the latest file holds it (a split recording's last file: the whole run's)
        meta.update({k: _maybe_json(v) for k, v in found.items()})
        parts.append((part, bool(recover_part)))
    return meta, parts, any(r for _, r in parts)


def recording_chunks(parts: list, damaged: list, parse=None):
    """:func:`.mcap_reader.iter_chunks` of each file of ``parts`` ((file, recover) each) in turn:
    (channels, ``parse(records, channels)``) of each chunk; the damaged chunks of a recording of
    several files name their file ("file"). A split recording's last file that its writer stopped
    before it finished a chunk holds nothing to read (mcap_reader.CutShort); the recording is
    refused only when no file holds a message."""
    read = False
    for i, (part, recover) in enumerate(parts):
        mark = len(damaged)
        try:
            for names, rows in iter_chunks(part, recover=recover, damaged=damaged, parse=parse):
                read = read or len(rows) > 0
                yield names, rows
        except CutShort:
            if not read or i < len(parts) - 1:
                raise
        if len(parts) > 1:
            for entry in damaged[mark:]:
                entry["file"] = os.path.basename(part)


def _messages(parts: list, damaged: list):
    """:func:`.mcap_reader.iter_raw`'s rows of each file of ``parts`` in turn
    (:func:`recording_chunks`)."""
    for names, rows in recording_chunks(parts, damaged):
        for cid, log, pub, data in rows:
            topic, schema = names[cid]
            yield topic, schema, data, log, pub


def recorded_summary(path: str) -> dict | None:
    """What a finished recording says of itself, without reading its messages: ``counts``, the
    messages per topic (each file's statistics), and ``metadata``, the recorder's records (each as
    the latest file holds it). None when a file has no summary or statistics (a writer that did
    not finish) or its summary cannot be read: then only :func:`load` can tell."""
    from mcap.reader import make_reader

    counts, meta = {}, {}
    try:
        for part in recording_files(path):
            with open(part, "rb") as fh:
                summary = make_reader(fh).get_summary()
            if summary is None or summary.statistics is None:
                return None
            for cid, c in summary.statistics.channel_message_counts.items():
                topic = summary.channels[cid].topic
                counts[topic] = counts.get(topic, 0) + c
            meta.update({k: _maybe_json(v) for k, v in read_metadata(part).items()})
    except Exception:  # noqa: BLE001 - unreadable here: load() says why
        return None
    return {"counts": counts, "metadata": meta}


def applied_drive(drive: np.ndarray, zero_driven: np.ndarray) -> np.ndarray:
    """The drive rows (sample, x, y; sorted by sample) as the plant applied them: 0 for each
    sample of ``zero_driven``, whether or not the controller's drive for it came (late)."""
    if not zero_driven.size:
        return drive
    keep = drive[~np.isin(drive[:, 0], zero_driven)]
    zeros = np.zeros((zero_driven.size, drive.shape[1]))
    zeros[:, 0] = zero_driven
    out = np.concatenate([keep, zeros])
    return out[np.argsort(out[:, 0], kind="stable")]


def run_info_of(meta: dict) -> dict:
    """How the run was made (mode, overrides, ...), from a recording's metadata records as the
    recorder stored it; {} if it did not."""
    info = meta.get("piezo_scanner.parameters", {}).get("run_info", "")
    if isinstance(info, str):  # (metadata values are decoded from JSON where they can be)
        try:
            info = json.loads(info) if info else {}
        except ValueError:
            info = {}
    return info if isinstance(info, dict) else {}


def named_senders(meta: dict) -> dict:
    """The loop's senders that the run named (its ``senders.*`` parameters, in the recorded
    run_info: `run` sets them; else the recorder's own, as the launch file gives them), by topic:
    {'drive': controller, 'measurement': plant, 'reference': generator}; {} for a recording that
    names none."""
    ov = run_info_of(meta).get("overrides")
    if not isinstance(ov, dict) or not any(k.startswith("senders.") for k in ov):
        ov = meta.get("piezo_scanner.recording", {}).get("senders")  # the recorder's own
    if not isinstance(ov, dict):
        return {}
    roles = {"drive": "controller", "measurement": "plant", "reference": "generator"}
    out = {t: ov.get(f"senders.{r}_id") for t, r in roles.items()}
    return {t: v for t, v in out.items() if isinstance(v, int) and v > 0}


def loop_generator(by_generator: dict, meta: dict) -> int | None:
    """The loop's generator among the senders of reference blocks (``{sender: {start: block}}``):
    the one the run named (:func:`named_senders`), else the one with the most blocks; None when
    there are none."""
    named = named_senders(meta).get("reference")
    if named in by_generator:
        return named
    if not by_generator:
        return None
    return max(by_generator, key=lambda s: len(by_generator[s]))


# A sender whose samples other loop senders sent already, more than this share of them, is foreign.
OVERLAP = 0.05
# A sender that takes over continues the loop: the first of its samples that nobody chosen had sent
# is at most this many past the last one taken so far, and those samples span at most twice their
# number plus as many. (A rogue at a far index, which the join would otherwise fill up to with
# gaps, is foreign.)
JOIN_SLACK = 100_000


def loop_senders(stores: dict) -> list:
    """The loop's senders on one topic, from ``{sender: its samples}`` (sorted, each once, as an
    array or as :class:`.sample_runs.SampleRuns`; in the order of the senders' first copy in the
    file): the one with the most samples, then every other, by size, whose samples the chosen ones
    had not sent (at most ``OVERLAP`` of them: a restarted node sends a few from behind before it
    joins). A rogue or a second node sends the loop's samples again: its overlap is large, and it
    is left out; so is one that does not continue the loop (``JOIN_SLACK``). In the order of their
    first sample."""
    runs = {s: v if isinstance(v, SampleRuns) else SampleRuns.of(v) for s, v in stores.items()}
    sizes = {s: r.size for s, r in runs.items()}
    chosen, covered = [], SampleRuns()
    for s in sorted(runs, key=lambda s: sizes[s], reverse=True):
        idx, size = runs[s], sizes[s]
        if not size:
            continue
        fresh = idx.minus(covered)  # the samples nobody chosen had sent
        if not chosen or (
            size - fresh.size <= OVERLAP * size
            and fresh.first <= covered.last + 1 + JOIN_SLACK
            and fresh.last - fresh.first < 2 * fresh.size + JOIN_SLACK
        ):
            chosen.append(s)
            covered = covered.union(idx)
    return sorted(chosen, key=lambda s: runs[s].first)


class Copies:
    """The valid copies of one per-sample topic's samples, in file order, packed in ``array``
    columns (no Python object a copy): the sample index (uint64); the row, the index as a float
    and the ``width`` values (a row of :attr:`Recording.drive` or ``measurement``); and the
    sender, by runs. Joined on the sample index by :meth:`join`."""

    def __init__(self, width: int):
        self.width = width
        self.sample = array.array("Q")
        self.rows = array.array("d")
        self.runs: list[tuple[int, int]] = []  # (first copy, sender) wherever the sender changes

    def add(self, sender: int, k: int, values: tuple) -> None:
        if not self.runs or self.runs[-1][1] != sender:
            self.runs.append((len(self.sample), sender))
        self.sample.append(k)
        self.rows.append(k)
        self.rows.extend(values)

    def join(self, named: int | None = None) -> tuple[np.ndarray, list, int, int]:
        """(rows, loop senders, duplicates, foreign copies): rows (N, 1 + width) of sample index
        and values, sorted by index, one a sample: the first copy in the file among the loop's
        senders (:func:`loop_senders`; ``named``: the one sender the run named, when it sent any);
        duplicates: the loop senders' other copies; foreign: the copies of every other sender."""
        w = self.width
        n = len(self.sample)
        if not n:
            return np.zeros((0, 1 + w)), [], 0, 0
        ks = np.frombuffer(self.sample, np.uint64)
        table = np.frombuffer(self.rows, float).reshape(n, 1 + w)
        if (
            len(self.runs) == 1
            and named in (None, self.runs[0][1])
            and bool(np.all(ks[1:] > ks[:-1]))
        ):
            return table, [self.runs[0][1]], 0, 0  # one sender, each sample once, in order
        starts = [p for p, _ in self.runs] + [n]
        snd = np.repeat(np.array([s for _, s in self.runs], np.uint64), np.diff(starts))
        # each sender's first copy of each of its samples (by sender, then sample, then position)
        o = np.lexsort((np.arange(n), ks, snd))
        so, ko = snd[o], ks[o]
        new = np.ones(n, bool)
        new[1:] = (so[1:] != so[:-1]) | (ko[1:] != ko[:-1])
        del so, ko
        firsts = o[new]
        cuts = np.flatnonzero(np.diff(snd[firsts])) + 1
        ids, first_copy, total = np.unique(snd, return_index=True, return_counts=True)
        runs = dict(zip(ids.tolist(), np.split(ks[firsts], cuts)))  # sender: its samples
        dups = {s: int(t) - len(runs[s]) for s, t in zip(ids.tolist(), total)}
        stores = {s: runs[s] for s in ids[np.argsort(first_copy, kind="stable")].tolist()}
        # the run named its sender, and the loop's nodes followed it alone (pinned): so does this
        loop = [named] if named in stores else loop_senders(stores)
        mine = np.isin(snd, np.array(loop, np.uint64))
        # of the loop senders' first copies of a sample, the first in the file
        ours = firsts[mine[firsts]]
        ours = ours[np.lexsort((ours, ks[ours]))]
        one = np.ones(ours.size, bool)
        one[1:] = ks[ours][1:] != ks[ours][:-1]
        rows = ours[one]
        duplicates = sum(dups[s] for s in loop) + int(ours.size - rows.size)
        return table[rows], loop, duplicates, int(n - np.count_nonzero(mine))


def recorded_setup(rec, path: str):
    """(InstrumentConfig, overrides, where) of the run a recording holds: its config text and run
    overrides. ``where`` says where the parameters came from; without any, the package's voltage
    config."""

    params_meta = rec.metadata.get("piezo_scanner.parameters", {})
    ov = dict(rec.run_info.get("overrides", {}))
    where = "config_text"
    if params_meta.get("config_text"):
        params = params_from_text(params_meta["config_text"], f"{path}: config_text")
    elif isinstance(params_meta.get("meta"), dict) and "params" in params_meta["meta"]:
        params = params_meta["meta"]["params"]
        spec = params_meta["meta"].get("spec", {})
        ov.setdefault("controller.type", spec.get("controller", "pvpf"))
        ov.setdefault("controller.shift_rad_s", spec.get("shift_rad_s", 2000.0))
        for name, value in (spec.get("law_params") or {}).items():
            ov.setdefault(f"law.{name}", value)
        ov.setdefault("perturb", spec.get("perturb", 1.0))
        where = "offline run"
    elif "plant_emulator" in _learnt(rec):
        from piezo_scanner.recordings.regimes import overrides_from_nodes

        nodes = _learnt(rec)
        params = nodes["plant_emulator"]
        for k, v in overrides_from_nodes(nodes).items():
            ov.setdefault(k, v)
        where = "learnt from the graph (the nodes' parameters)"
    else:
        from piezo_scanner.core.config import load_params, resolve_config

        params, where = (
            load_params(resolve_config("voltage")),
            "none recorded: config/voltage.yaml assumed",
        )
    inject = {k: v for k, v in ov.items() if k.startswith("inject.")}
    cfg = InstrumentConfig.from_params(flatten(params), float(ov.get("perturb", 1.0)), inject)
    return cfg, ov, where


def _learnt(rec) -> dict:

    return initial_parameters(rec)


def recorded_limits(meta: dict, path: str):
    """The physical limits (limits.limits_for) of the config the file records, as the loop checked
    them; None when it records none (a recovered file, an old one)."""

    probe = Recording(np.empty((0, 3)), np.empty((0, 5)), {}, [], {}, meta)
    try:
        cfg, _, where = recorded_setup(probe, path)
        return None if where.startswith("none recorded") else limits_for(cfg)
    except Exception:  # noqa: BLE001 - a config that does not build: values are checked for finiteness only
        return None


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass
class Samples:
    """A recording's samples 0 .. n - 1 by index; NaN where a topic has no valid copy of a
    sample."""

    n: int
    u: np.ndarray  # (n, 2) drive x+, y+
    m: np.ndarray  # (n, 4) V_x-, V_y-, d_x (m), d_y (m)
    desired_dx: np.ndarray  # (n,) m
    gaps: dict  # topic -> [(first, last), ...] missing samples
    # chunks skipped as damaged (Recording.damaged): what they held is missing, within the gaps
    # or past the last sample read
    damaged: list = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not any(self.gaps.values()) and not self.damaged

    def longest_run(self) -> tuple[int, int]:
        """[start, stop) of the longest stretch of samples that every topic has."""
        ok = np.isfinite(self.u[:, 0]) & np.isfinite(self.m[:, 0]) & np.isfinite(self.desired_dx)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        runs = list(zip(edges[::2], edges[1::2]))
        if not runs:
            return 0, 0
        a, b = max(runs, key=lambda r: r[1] - r[0])
        return int(a), int(b)


MALFORMED = object()  # what status_of gives for data that does not deserialize

STATUS_FIELDS = (
    "node",
    "mode",
    "sample",
    "saturated_samples",
    "rejected_nonfinite",
    "rejected_duplicate",
    "rejected_index",
    "timeouts",
    "real_time_factor",
    "controller_enabled",
    "controller_switch_sample",
)


def status_of(data: bytes):
    """A ScannerStatus message's fields (:data:`STATUS_FIELDS`) as a dict; None without the
    generated messages (no rclpy), :data:`MALFORMED` when it does not deserialize."""
    try:
        import piezo_scanner_msgs.msg as m
        from rclpy.serialization import deserialize_message
    except ImportError:
        return None
    try:
        msg = deserialize_message(data, m.ScannerStatus)
    except Exception:  # noqa: BLE001 - rclpy's RMWError (Fast CDR: data too short, bad header)
        return MALFORMED
    return {f: getattr(msg, f) for f in STATUS_FIELDS}


def _maybe_json(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out
