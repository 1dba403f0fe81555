"""A recording read chunk by chunk, in memory that does not grow with it: what
:func:`.read.load` finds in it (:func:`census`, a first pass that keeps counts and runs of sample
indices, not samples), then its samples in order of their index, handed to the metrics as they
are joined (:meth:`Census.feed`, a second pass that keeps a window of them).

The rules are load's, to the sample and the count: the loop's senders (:func:`.read.loop_senders`,
from each sender's samples, which the first pass gathers as runs), the first valid copy of a
sample among theirs, rejected (non-finite or beyond the recorded limits), foreign, malformed,
duplicate and old-layout messages counted alike, the plant's zero drives applied, damaged chunks
skipped and named, each reference sample from the block of the lowest start that holds it (the
loop generator's first copy of each block). The first pass knows which samples each topic holds,
so the second one hands a sample to the metrics as soon as its drive, measurement and reference
have all come; the window holds the samples whose messages lie apart in the file (a few
thousand in the recorder's files). Reference blocks recorded ahead of their samples are kept until
their samples come (a file that held every block before the samples would cost 8 bytes a
sample, 24 read by identify; the recorder's and the offline simulator's put each block just before
its samples).

Messages are decoded a run of equal-size records at a time by numpy
(:func:`.mcap_reader.chunk_runs`), not one by one.
"""

from __future__ import annotations

import array
import heapq

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.loop import wire
from piezo_scanner.loop.reference_wire import unpack_reference_block
from piezo_scanner.recordings.mcap_reader import chunk_runs, run_data, run_records
from piezo_scanner.recordings.read import (
    MALFORMED,
    Recording,
    loop_generator,
    loop_senders,
    named_senders,
    recorded_limits,
    recorded_setup,
    recording_chunks,
    recording_parts,
    status_of,
)
from piezo_scanner.recordings.reference_blocks import ReferenceBlocks
from piezo_scanner.recordings.regimes import scan_changes
from piezo_scanner.recordings.sample_runs import SampleRuns
from piezo_scanner.scan.reference import ReferenceGenerator

_HEADER = int.from_bytes(wire.HEADER, "little")
# the fields of a DriveCommand's and a Measurement's CDR (cdr.DRIVE, cdr.MEASUREMENT): (name,
# numpy format, byte offset in the data)
DRIVE_FIELDS = (
    ("header", "<u4", 0),
    ("sample", "<u8", 4),
    ("x", "<f8", 20),
    ("y", "<f8", 28),
    ("sender", "<u8", 36),
)
MEASUREMENT_FIELDS = (
    ("header", "<u4", 0),
    ("sample", "<u8", 4),
    ("vx", "<f8", 20),
    ("vy", "<f8", 28),
    ("dx", "<f8", 36),
    ("dy", "<f8", 44),
    ("sender", "<u8", 52),
)
_MESSAGE_HEAD = 22  # a Message record's content before its data (mcap_records.MESSAGE_FIXED)
# samples at or past this index (beyond a float64's integers) are read by load, as load reads them
EXACT_SAMPLES = 1 << 53
WINDOW = 1 << 16  # the samples the window of the second pass holds at first (it grows if need be)

_DRIVE, _MEASUREMENT, _REFERENCE = 1, 2, 4  # what a sample of the window holds
_WHOLE = _DRIVE | _MEASUREMENT | _REFERENCE


class Fallback(Exception):
    """The recording is one the streamed reading does not give load's answer for (the reason);
    :func:`.read.load` reads it."""


def message_kind(topic: str, schema: str) -> str | None:
    """How :func:`.read.load` reads a topic's messages: 'zero' (the plant's zero drives), 'drive',
    'measurement', 'reference', 'status', or None (counted only)."""
    kind = schema.rsplit("/", 1)[-1]
    if kind == "DriveCommand":
        last = topic.rsplit("/", 1)[-1]
        if last == "lost_measurement":  # an injected loss (docs/injection.md): counted only
            return None
        return "zero" if last == "zero_drive" else "drive"
    return {
        "Measurement": "measurement",
        "ReferenceBlock": "reference",
        "ScannerStatus": "status",
    }.get(kind)


class Census:
    """What a first pass through a recording finds (:func:`census`): :func:`.read.load`'s counts,
    senders and gaps, and which samples each topic holds, without the samples."""

    def __init__(self, path: str, recover: bool | None = None):
        self.path = path
        self.meta, self.parts, self.recovered = recording_parts(path, recover)
        self.limits = recorded_limits(self.meta, path)
        self.counts: dict = {}
        self.dup = {"drive": 0, "measurement": 0, "reference": 0}
        self.rej = {"drive": 0, "measurement": 0}
        self.bad = {"drive": 0, "measurement": 0, "reference": 0, "status": 0}
        self.old = {"drive": 0, "measurement": 0}
        self.valid = {"drive": 0, "measurement": 0}  # valid copies, every sender's
        # topic -> {sender: [valid copies, SampleRuns of its samples]}, in the order of the
        # senders' first valid copy in the file
        self.stores: dict = {"drive": {}, "measurement": {}}
        self.zero: dict = {}  # plant sender -> SampleRuns it drove zero
        self.blocks: dict = {}  # generator -> ReferenceBlocks
        self.switches: dict = {}  # controller switch sample -> its status (the last one)
        self.saturated = None  # the plant's largest saturated_samples in its status
        self.resets = 0  # the plant's statuses 'reset' (its reset service: the scan from 0 again)
        self.first = self.last = None  # (log, publish) of the first and last Measurement
        self.damaged: list = []
        self._kinds: dict = {}
        self._changes = self._scan_changes()

    # --- the first pass -----------------------------------------------------------------------

    def _scan_changes(self) -> list:
        """[(spec_old, generator or None)] of each scan change (regimes.scan_changes), whose
        blocks the first pass compares with the scan before it; a generator that cannot be built
        leaves its comparisons to raise when the regimes are found (as load's path raises)."""

        probe = Recording(np.empty((0, 3)), np.empty((0, 5)), {}, [], {}, self.meta)
        try:
            cfg, ov, _ = recorded_setup(probe, self.path)
            changes = scan_changes(probe, ov)
        except Exception:  # noqa: BLE001 - analyze's recorded_setup says why
            return []

        out = []
        for _, _, spec_old in changes:
            try:
                out.append(ReferenceGenerator(cfg, spec_old))
            except Exception as exc:  # noqa: BLE001 - raised again where load's path raises it
                out.append(exc)
        return out

    def read(self) -> "Census":
        for names, parsed in recording_chunks(self.parts, self.damaged, chunk_runs):
            for topic, kind, run in _runs_of(self, names, parsed):
                self.counts[topic] = self.counts.get(topic, 0) + len(run)
                if kind is not None:
                    getattr(self, "_" + kind)(run)
        self._join()
        return self

    def _drive(self, run: "_Run") -> None:
        v = _per_sample(self, "drive", run, wire.DRIVE.size, DRIVE_FIELDS)
        if v is None:
            return
        ok = np.isfinite(v["x"]) & np.isfinite(v["y"])
        if self.limits is not None:
            lim = self.limits.drive
            ok &= (np.abs(v["x"]) <= lim) & (np.abs(v["y"]) <= lim)
        self.rej["drive"] += int(len(v) - np.count_nonzero(ok))
        self._add("drive", v[ok])

    def _measurement(self, run: "_Run") -> None:
        v = _per_sample(self, "measurement", run, wire.MEASUREMENT.size, MEASUREMENT_FIELDS)
        if v is None:
            return
        ok = np.isfinite(v["vx"]) & np.isfinite(v["vy"]) & np.isfinite(v["dx"])
        ok &= np.isfinite(v["dy"])
        if self.limits is not None:
            vl, dl = self.limits.voltage, self.limits.displacement_m
            ok &= (np.abs(v["vx"]) <= vl) & (np.abs(v["vy"]) <= vl)
            ok &= (np.abs(v["dx"]) <= dl) & (np.abs(v["dy"]) <= dl)
        self.rej["measurement"] += int(len(v) - np.count_nonzero(ok))
        if len(v):
            if self.first is None:
                self.first = (int(v["log"][0]), int(v["publish"][0]))
            self.last = (int(v["log"][-1]), int(v["publish"][-1]))
        self._add("measurement", v[ok])

    def _zero(self, run: "_Run") -> None:
        if run.size != wire.DRIVE.size:  # (the layout without sender_id too)
            self.bad["drive"] += len(run)
            return
        v = run.fields(DRIVE_FIELDS)
        ok = v["header"] == _HEADER
        self.bad["drive"] += int(len(v) - np.count_nonzero(ok))
        v = v[ok]
        for s, idx in _by_sender(v["sender"]):
            self.zero.setdefault(s, SampleRuns()).add(np.unique(v["sample"][idx]))

    def _add(self, topic: str, v) -> None:
        """The valid copies ``v`` (in file order) into their senders' runs."""
        if not len(v):
            return
        self.valid[topic] += len(v)
        stores = self.stores[topic]
        for s, idx in _by_sender(v["sender"]):
            k = v["sample"] if idx is None else v["sample"][idx]
            st = stores.get(s)
            if st is None:
                st = stores[s] = [0, SampleRuns()]
            st[0] += len(k)
            st[1].add(k if k.size < 2 or bool(np.all(k[1:] > k[:-1])) else np.unique(k))

    def _reference(self, run: "_Run") -> None:
        for i in run.positions():
            try:
                msg = unpack_reference_block(run.data(i))
            except ValueError:
                msg = None
            if msg is None or not len(msg.x) == len(msg.y) == len(msg.desired_dx):
                self.bad["reference"] += 1
                continue
            blocks = self.blocks.get(msg.sender_id)
            if blocks is None:
                blocks = self.blocks[msg.sender_id] = ReferenceBlocks()
            if msg.start_sample in blocks:
                self.dup["reference"] += 1
                continue
            differs = None
            if self._changes:
                from piezo_scanner.recordings.regimes import block_differs

                block = (msg.x, msg.y, msg.desired_dx)
                differs = tuple(
                    g if isinstance(g, Exception) else block_differs(block, g, msg.start_sample)
                    for g in self._changes
                )
            blocks.add(msg.start_sample, msg.desired_dx, differs)

    def _status(self, run: "_Run") -> None:
        for i in run.positions():
            s = status_of(run.data(i))
            if s is MALFORMED:
                self.bad["status"] += 1
            elif s is not None:
                if s["node"].endswith("plant_emulator"):
                    sat = s["saturated_samples"]
                    self.saturated = sat if self.saturated is None else max(self.saturated, sat)
                    self.resets += s.get("mode") == "reset"
                if s.get("node", "").endswith("pvpf_controller") and s.get(
                    "controller_switch_sample"
                ):
                    self.switches.pop(int(s["controller_switch_sample"]), None)
                    self.switches[int(s["controller_switch_sample"])] = s

    # --- what load makes of it ----------------------------------------------------------------

    def _join(self) -> None:
        for topic, n in self.old.items():
            if n > self.valid[topic] + self.rej[topic] + self.bad[topic]:  # the file's own layout
                kind = "DriveCommand" if topic == "drive" else "Measurement"
                raise PiezoScannerError(f"{self.path}: {wire.OldLayout(kind)}")
            self.bad[topic] += n
        named = named_senders(self.meta)
        self.loop, self.held, self.senders, self.foreign = {}, {}, {}, {}
        for topic in ("drive", "measurement"):
            stores = self.stores[topic]
            runs = {s: st[1] for s, st in stores.items()}
            if not runs:
                loop = []
            else:
                loop = [named[topic]] if named.get(topic) in runs else loop_senders(runs)
            mine = sum(stores[s][0] for s in loop)
            held = SampleRuns(r for s in loop for r in runs[s].runs())
            self.loop[topic], self.held[topic] = loop, held
            self.dup[topic] = mine - held.size
            self.foreign[topic] = self.valid[topic] - mine
            self.senders[topic] = (loop[0] if len(loop) == 1 else tuple(loop)) if loop else None
        plants = self.senders["measurement"]
        plants = set(plants if isinstance(plants, tuple) else [plants])
        self.zero_driven = SampleRuns(
            r for p, runs in self.zero.items() if p in plants for r in runs.runs()
        )
        gen = loop_generator(self.blocks, self.meta)
        self.reference = self.blocks.pop(gen) if gen is not None else ReferenceBlocks()
        self.foreign["reference"] = sum(len(b) for b in self.blocks.values())
        self.senders["reference"] = gen
        self.blocks = {}  # (the other generators': counted)
        drive, measurement = self.held["drive"].union(self.zero_driven), self.held["measurement"]
        tops = [r.last if len(r) else -1 for r in (drive, measurement)]
        self.exact = max(tops) < EXACT_SAMPLES
        self.n = n = min(tops) + 1
        # each reference sample from the block of the lowest start that holds it
        ref = self.reference
        ref.effective = array.array("Q", bytes(8 * len(ref.lengths)))
        end, covered, nonfinite = 0, [], []  # covered: runs of the blocks' samples, merged
        for start in sorted(ref.rows):
            row = ref.rows[start]
            length = ref.lengths[row]
            lo = ref.effective[row] = max(start, end)
            end = max(end, start + length)
            if not length:
                continue
            if covered and start <= covered[-1][1] + 1:
                covered[-1][1] = max(covered[-1][1], start + length - 1)
            else:
                covered.append([start, start + length - 1])
            if row in ref.nonfinite:
                nonfinite += ref.nonfinite[row].clipped(lo, start + length)
        reference = SampleRuns(covered).minus(SampleRuns(nonfinite))
        self.gaps = {
            "drive": drive.gaps(n),
            "measurement": measurement.gaps(n),
            "reference": reference.gaps(n),
        }

    @property
    def complete(self) -> bool:
        return not any(self.gaps.values()) and not self.damaged

    def longest_run(self) -> tuple[int, int]:
        """[start, stop) of the longest stretch of samples that every topic has
        (read.Samples.longest_run)."""
        missing = SampleRuns(r for runs in self.gaps.values() for r in runs)
        runs = missing.gaps(self.n)
        if not runs:
            return 0, 0
        a, b = max(runs, key=lambda r: r[1] - r[0])
        return a, b + 1

    def recording(self) -> Recording:
        """A :class:`.read.Recording` of the census: load's counts, senders, metadata and times,
        the controller's switches for status, no samples and no reference blocks."""
        first = self.first
        return Recording(
            np.empty((0, 3)),
            np.empty((0, 5)),
            {},
            list(self.switches.values()),
            self.counts,
            self.meta,
            self.recovered,
            (first, self.last) if first is not None else None,
            self.dup,
            self.rej,
            self.foreign,
            self.senders,
            self.bad,
            self.damaged,
        )

    def zero_runs(self) -> list[list[int]]:
        """The samples the loop's plant drove zero, as [first, last] runs (run_record.runs_of)."""
        return [[a, b] for a, b in self.zero_driven.runs()]

    def block_starts(self) -> list[int]:
        """The loop generator's block starts, sorted."""
        return sorted(self.reference.rows)

    def differs(self, i: int, spec_old, start: int) -> bool:
        """Whether the loop generator's block at ``start`` differs from the scan before scan
        change ``i`` (regimes.find_regimes)."""
        d = self.reference.differs[self.reference.rows[start]][i]
        if isinstance(d, Exception):
            raise d
        return d

    # --- the second pass ----------------------------------------------------------------------

    def feed(self, a: int, b: int, taps: list) -> None:
        """Samples a .. b - 1 (each with its drive, measurement and reference: a stretch without
        gaps) in order to each tap (lo, hi, ScanMetricsStream, both drive columns) for the samples
        of lo .. hi - 1 it takes: d_x, the desired d_x, the drive as the plant applied it (both
        columns, or x alone); a tap with ``takes_samples`` gets every field instead
        (``feed_samples(r, V, d, u)``: the reference x and y, V_x- and V_y-, d_x and d_y in m, the
        drive, each (m, 2)). A :class:`Fallback` when the file does not hold what the first pass
        found."""
        if not self.exact:
            raise Fallback("sample indices beyond 2**53")
        window = _Window(self, a, b, taps)
        for names, parsed in recording_chunks(self.parts, [], chunk_runs):
            for _topic, kind, run in _runs_of(self, names, parsed):
                if kind in ("drive", "measurement", "reference"):
                    getattr(window, kind)(run)
            window.advance()
        window.advance()
        if window.done != b:
            raise Fallback(f"samples {window.done}-{b - 1} not found again")


def census(path: str, recover: bool | None = None) -> Census:
    """The first pass through the recording at ``path`` (an MCAP file or a split recording; errors
    and ``recover`` as :func:`.read.load`'s)."""
    return Census(path, recover).read()


def _runs_of(c: Census, names: dict, parsed):
    """(topic, kind, :class:`_Run`) of each run of one topic's records in a chunk's
    :class:`.mcap_reader.MessageRuns`, in file order."""
    records = parsed.records
    for off, count, length in parsed.runs:
        ch = run_records(records, off, count, length)["channel"]
        if count == 1 or ch[0] == ch[-1] and bool(np.all(ch == ch[0])):
            cids = [(int(ch[0]), None)]
        else:  # topics mixed in one run of records of one size: each on its own, in order
            u, first = np.unique(ch, return_index=True)
            cids = [(int(u[i]), ch == u[i]) for i in np.argsort(first)]
        for cid, mask in cids:
            topic, schema = names[cid]
            kind = c._kinds.get((topic, schema), 0)
            if kind == 0:
                kind = c._kinds[topic, schema] = message_kind(topic, schema)
            yield topic, kind, _Run(records, off, count, length, mask)


class _Run:
    """Records of one topic in a run of a chunk's records of one length (all of them, or those of
    ``mask``)."""

    __slots__ = ("records", "offset", "count", "length", "mask")

    def __init__(self, records: bytes, offset: int, count: int, length: int, mask=None):
        self.records, self.offset, self.count = records, offset, count
        self.length, self.mask = length, mask

    def __len__(self) -> int:
        return self.count if self.mask is None else int(np.count_nonzero(self.mask))

    @property
    def size(self) -> int:
        """Each message's data, bytes."""
        return self.length - _MESSAGE_HEAD

    def fields(self, fields):
        """The records as a numpy structured array with the data ``fields``
        (mcap_reader.run_records)."""
        v = run_records(self.records, self.offset, self.count, self.length, fields)
        return v if self.mask is None else v[self.mask]

    def positions(self) -> list[int]:
        return list(range(self.count)) if self.mask is None else np.flatnonzero(self.mask).tolist()

    def data(self, i: int) -> bytes:
        return run_data(self.records, self.offset, self.length, i)


def _per_sample(c: Census, topic: str, run: _Run, size: int, fields):
    """The records of a run of DriveCommand or Measurement messages that unpack (of ``size``
    bytes, little-endian CDR), the others counted as old-layout or malformed as load counts them;
    None when none unpack."""
    n = len(run)
    if run.size != size:
        kind = "DriveCommand" if topic == "drive" else "Measurement"
        (c.old if run.size == wire.OLD_SIZE[kind] else c.bad)[topic] += n
        return None
    v = run.fields(fields)
    ok = v["header"] == _HEADER
    if not ok.all():
        c.bad[topic] += int(n - np.count_nonzero(ok))
        v = v[ok]
    return v


def _by_sender(senders: np.ndarray):
    """(sender, index of its rows or None for all) of the senders of ``senders``, in the order of
    their first row."""
    if not senders.size:
        return []
    if senders[0] == senders[-1] and bool(np.all(senders == senders[0])):
        return [(int(senders[0]), None)]
    u, first = np.unique(senders, return_index=True)
    return [(int(u[i]), np.flatnonzero(senders == u[i])) for i in np.argsort(first)]


class _Window:
    """The samples of the second pass between the last one handed on and the newest one come, by
    index (a ring of slots); the reference blocks recorded ahead of them."""

    def __init__(self, c: Census, a: int, b: int, taps: list):
        self.c, self.a, self.b, self.taps = c, a, b, taps
        # a tap that takes every field (identify's: the reference x and y, the electrode voltages)
        self.full = any(getattr(t[2], "takes_samples", False) for t in taps)
        self.done = a
        self.size = 1 << (int(min(WINDOW, max(1, b - a)) - 1).bit_length())
        self._alloc(self.size)
        self.loop = {t: np.array(c.loop[t], np.uint64) for t in ("drive", "measurement")}
        self.generator = c.senders["reference"]
        self.blocks = c.reference
        self.blocks.taken = bytearray(len(self.blocks.lengths))  # the blocks come
        self.pending: list = []  # (start, desired) of block parts beyond the window, a heap
        self.zero = c.zero_driven.clipped(a, b)
        self.zero_at = 0  # the first run of ``zero`` not applied yet
        self.zero_upto = a  # zero drives applied below this sample

    def _alloc(self, size: int) -> None:
        self.ux, self.uy = np.zeros(size), np.zeros(size)
        self.dx, self.desired = np.zeros(size), np.zeros(size)
        self.dy = np.zeros(size)
        self.flags = np.zeros(size, np.uint8)
        if self.full:
            self.vx, self.vy, self.rx, self.ry = (np.zeros(size) for _ in range(4))

    def _arrays(self) -> tuple:
        extra = (self.vx, self.vy, self.rx, self.ry) if self.full else ()
        return (self.ux, self.uy, self.dx, self.desired, self.dy, self.flags, *extra)

    def _grow(self, upto: int) -> None:
        """Room for samples below ``upto``."""
        size = self.size
        while self.done + size < upto:
            size *= 2
        k = np.arange(self.done, self.done + self.size)
        old, new = k % self.size, k % size
        arrays = self._arrays()
        self.size = size
        self._alloc(size)
        grown = self._arrays()
        for src, dst in zip(arrays, grown):
            dst[new] = src[old]

    def _room(self, top: int) -> None:
        if top >= self.done + self.size:
            self.advance()
            if top >= self.done + self.size:
                self._grow(top + 1)

    def _take(self, topic: str, v) -> tuple:
        """(rows, slots) of the first copies among ``v`` (valid copies, in file order) of the
        loop's samples in a .. b - 1 not taken yet, their slots marked taken; (None, None) when
        there are none."""
        loop = self.loop[topic]
        s = v["sender"]
        mine = s == loop[0] if loop.size == 1 else np.isin(s, loop)
        k = v["sample"]
        mine &= (k >= self.a) & (k < self.b)
        if not mine.all():
            v, k = v[mine], k[mine]
        if not len(k):
            return None, None
        if k.size > 1 and not bool(np.all(k[1:] > k[:-1])):
            _, first = np.unique(k, return_index=True)
            first.sort()
            v, k = v[first], k[first]
        k = k.astype(np.int64)
        self._room(int(k.max()))  # (which may hand samples on)
        keep = k >= self.done  # (copies of samples handed on are later ones)
        if not keep.all():
            v, k = v[keep], k[keep]
            if not len(k):
                return None, None
        slots = k % self.size
        bit = _DRIVE if topic == "drive" else _MEASUREMENT
        new = (self.flags[slots] & bit) == 0
        if not new.all():
            v, slots = v[new], slots[new]
        self.flags[slots] |= bit
        return v, slots

    def drive(self, run: _Run) -> None:
        v = self._valid(run, wire.DRIVE.size, DRIVE_FIELDS)
        if v is None:
            return
        ok = np.isfinite(v["x"]) & np.isfinite(v["y"])
        if self.c.limits is not None:
            lim = self.c.limits.drive
            ok &= (np.abs(v["x"]) <= lim) & (np.abs(v["y"]) <= lim)
        v, slots = self._take("drive", v[ok] if not ok.all() else v)
        if v is not None:
            self.ux[slots] = v["x"]
            self.uy[slots] = v["y"]

    def measurement(self, run: _Run) -> None:
        v = self._valid(run, wire.MEASUREMENT.size, MEASUREMENT_FIELDS)
        if v is None:
            return
        ok = np.isfinite(v["vx"]) & np.isfinite(v["vy"]) & np.isfinite(v["dx"])
        ok &= np.isfinite(v["dy"])
        lim = self.c.limits
        if lim is not None:
            vl, dl = lim.voltage, lim.displacement_m
            ok &= (np.abs(v["vx"]) <= vl) & (np.abs(v["vy"]) <= vl)
            ok &= (np.abs(v["dx"]) <= dl) & (np.abs(v["dy"]) <= dl)
        v, slots = self._take("measurement", v[ok] if not ok.all() else v)
        if v is not None:
            self.dx[slots] = v["dx"]
            self.dy[slots] = v["dy"]
            if self.full:
                self.vx[slots] = v["vx"]
                self.vy[slots] = v["vy"]

    @staticmethod
    def _valid(run: _Run, size: int, fields):
        if run.size != size:
            return None
        v = run.fields(fields)
        ok = v["header"] == _HEADER
        return v if ok.all() else v[ok]

    def reference(self, run: _Run) -> None:
        for i in run.positions():
            try:
                msg = unpack_reference_block(run.data(i))
            except ValueError:
                continue
            if msg.sender_id != self.generator:
                continue
            row = self.blocks.rows.get(msg.start_sample)
            if row is None or self.blocks.taken[row]:
                continue
            if not len(msg.x) == len(msg.y) == len(msg.desired_dx):
                continue
            self.blocks.taken[row] = 1
            start = msg.start_sample
            lo = max(self.blocks.effective[row], self.a, self.done)
            hi = min(start + len(msg.desired_dx), self.b)
            if lo < hi:
                if self.full:  # (desired, x, y) by sample
                    part = np.column_stack([msg.desired_dx, msg.x, msg.y])[lo - start : hi - start]
                else:
                    part = msg.desired_dx[lo - start : hi - start].copy()
                heapq.heappush(self.pending, (lo, id(part), part))
        self._place()

    def _place(self) -> None:
        """The pending reference samples that the window now holds, into it."""
        top = self.done + self.size
        while self.pending and self.pending[0][0] < top:
            lo, _, desired = heapq.heappop(self.pending)
            m = min(len(desired), top - lo)
            slots = np.arange(lo, lo + m) % self.size
            if desired.ndim == 2:
                self.desired[slots] = desired[:m, 0]
                self.rx[slots], self.ry[slots] = desired[:m, 1], desired[:m, 2]
            else:
                self.desired[slots] = desired[:m]
            self.flags[slots] |= _REFERENCE
            if m < len(desired):
                rest = desired[m:]
                heapq.heappush(self.pending, (lo + m, id(rest), rest))

    def advance(self) -> None:
        """Hand on the samples from the last one handed on whose drive, measurement and reference
        have all come."""
        while True:
            hi = min(self.b, self.done + self.size)
            self._place()
            self._apply_zero(hi)
            if hi <= self.done:
                return
            k = np.arange(self.done, hi)
            slots = k % self.size
            short = np.flatnonzero(self.flags[slots] != _WHOLE)
            stop = int(short[0]) if short.size else len(k)
            if stop == 0:
                return
            s = slots[:stop]
            self._hand_on(self.done, s)
            self.flags[s] = 0
            self.done += stop
            if stop < len(k):
                return

    def _apply_zero(self, hi: int) -> None:
        """The plant's zero drives of samples up to ``hi``: what it applied, whatever drive came."""
        if self.zero_upto >= hi:
            return
        while self.zero_at < len(self.zero):
            za, zb = self.zero[self.zero_at]
            lo, top = max(za, self.zero_upto), min(zb + 1, hi)
            if lo < top:
                slots = np.arange(lo, top) % self.size
                self.ux[slots] = 0.0
                self.uy[slots] = 0.0
                self.flags[slots] |= _DRIVE
            if zb + 1 > hi:
                break
            self.zero_at += 1
        self.zero_upto = hi

    def _hand_on(self, start: int, slots: np.ndarray) -> None:
        dx, desired = self.dx[slots], self.desired[slots]
        ux, uy = self.ux[slots], self.uy[slots]
        stop = start + len(slots)
        for lo, hi, stream, both in self.taps:
            i, j = max(lo, start) - start, min(hi, stop) - start
            if i < j:
                u = np.column_stack([ux[i:j], uy[i:j]]) if both else ux[i:j]
                if getattr(stream, "takes_samples", False):  # (identify's: every field)
                    sl = slots[i:j]
                    stream.feed_samples(
                        np.column_stack([self.rx[sl], self.ry[sl]]),
                        np.column_stack([self.vx[sl], self.vy[sl]]),
                        np.column_stack([dx[i:j], self.dy[sl]]),
                        u,
                    )
                elif getattr(stream, "takes_dy", False):  # (a plot's trace: traces.py)
                    stream.feed(dx[i:j], desired[i:j], u, self.dy[slots[i:j]])
                else:
                    stream.feed(dx[i:j], desired[i:j], u)
