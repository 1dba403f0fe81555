"""Recordings that hold unreadable or foreign messages, and recordings with damaged bytes.

Copies of an example bag, written with the package's own McapWriter, with rogue messages mixed in
(of the wrong size, big-endian, truncated, of the layout without sender_id, well-formed from
another sender): ``analyze`` gives the clean copy's figures exactly and counts each message as
``malformed`` or ``foreign``. Then 50 one-byte flips of a copy: each is refused in one line,
reported as a damaged chunk, or gives the original figures exactly; with the CRC checks off, some
of the same flips change the figures without a word."""

import json
import subprocess
import sys

import numpy as np
import pytest
from common import EVERY, KINDS, copy_recording, rogue_edit
from mcap.reader import make_reader

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.recordings import mcap_reader
from piezo_scanner.recordings.analysis import analyze
from piezo_scanner.recordings.read import load

BAG = "bags/pvpf.mcap"


FIGURES_ONLY = ("messages", "malformed", "foreign")  # the counts that rogues change


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("clean") / "clean.mcap")
    copy_recording(BAG, path)
    return path, analyze(path)


def test_the_copy_reads_as_the_bag(clean):
    _, m = clean
    assert m == analyze(BAG)
    assert m["malformed"] == {"drive": 0, "measurement": 0, "reference": 0, "status": 0}
    assert m["damaged"] == [] and m["foreign"] == {"drive": 0, "measurement": 0, "reference": 0}


@pytest.mark.parametrize("kinds", [[k] for k in KINDS] + [list(KINDS)], ids=lambda k: "+".join(k))
def test_rogue_messages_are_counted_and_leave_the_figures_as_they_were(tmp_path, clean, kinds):
    path = str(tmp_path / "rogue.mcap")
    hits: dict = {}
    copy_recording(BAG, path, rogue_edit(kinds, hits))
    m = analyze(path)
    want = {k: v for k, v in clean[1].items() if k not in FIGURES_ONLY}
    assert {k: v for k, v in m.items() if k not in FIGURES_ONLY} == want
    per_topic = 5000 // EVERY  # samples 3, 253, ..., 4753
    counted = [KINDS[k][1] for k in kinds]
    for name in ("drive", "measurement"):
        assert m["foreign"][name] == per_topic * counted.count("foreign"), name
        assert m["malformed"][name] == per_topic * counted.count("malformed"), name
    blocks = clean[1]["messages"]["/reference"]
    statuses = clean[1]["messages"]["/status"]
    truncated = "truncated" in kinds
    assert m["malformed"]["reference"] == (2 * blocks if truncated else 0)
    assert m["malformed"]["status"] == (statuses if truncated else 0)
    added = sum(hits.values())
    assert sum(m["messages"].values()) == sum(clean[1]["messages"].values()) + added


def test_analyze_says_what_it_skipped_in_one_line(tmp_path, clean):
    path = str(tmp_path / "rogue.mcap")
    copy_recording(BAG, path, rogue_edit(list(KINDS), {}))
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", path],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "malformed" in ln]
    assert len(lines) == 1
    n = 5000 // EVERY
    blocks, statuses = (clean[1]["messages"][t] for t in ("/reference", "/status"))
    foreign, malformed = lines[0].split("; ")
    assert foreign.endswith(f"drive {2 * n}, measurement {2 * n}"), lines[0]
    assert malformed.endswith(
        f"drive {4 * n}, measurement {4 * n}, reference {2 * blocks}, status {statuses}"
    ), lines[0]


def test_a_file_of_the_layout_without_sender_id_is_still_refused(tmp_path):
    path = str(tmp_path / "old.mcap")
    copy_recording(BAG, path, lambda t, d: [d[:-8]] if t == "/drive" else [d])
    with pytest.raises(PiezoScannerError, match="DriveCommand of 36 bytes.*regenerate it"):
        load(path)


# --- damaged bytes ---

FLIPS = 50
CHUNK = 16384  # small chunks: a damaged one holds a few hundred samples, not the whole scan


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    path = tmp_path_factory.mktemp("flips") / "chunked.mcap"
    copy_recording(BAG, str(path), chunk_size=CHUNK)
    with open(path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    return path, path.read_bytes(), chunks, analyze(str(path))


def _flips(data: bytes, chunks) -> list[tuple[int, int]]:
    """(position, xor mask): half anywhere in the file, half inside the chunk records."""
    rng = np.random.default_rng(26)
    where = [int(p) for p in rng.integers(0, len(data), FLIPS // 2)]
    for c in rng.choice(len(chunks), FLIPS - FLIPS // 2):
        c = chunks[int(c)]
        where.append(int(c.chunk_start_offset + rng.integers(0, c.chunk_length)))
    return [(p, int(rng.integers(1, 256))) for p in where]


def _outcome(path, baseline: dict, checked: bool = True) -> str:
    """'refused' (one line), 'gap' (one line naming the damaged chunk), 'same' (the original
    figures exactly), 'recovered' (read linearly, the original figures), else 'CHANGED'; without
    the checks (``checked`` False) any other error is 'broke'."""
    try:
        m = analyze(str(path))
    except PiezoScannerError as exc:
        text = str(exc)
        assert "\n" not in text and str(path) in text, text
        return "gap" if "the chunk at byte" in text else "refused"
    except Exception:
        if checked:
            raise
        return "broke"
    if m == baseline:
        return "same"
    if m["recovered"]:
        rest = ("recovered", "gaps")
        if {k: v for k, v in m.items() if k not in rest} == {
            k: v for k, v in baseline.items() if k not in rest
        }:
            return "recovered"
    return "CHANGED"


def _flipped(tmp_path, data: bytes, pos: int, mask: int, i: int):
    bad = bytearray(data)
    bad[pos] ^= mask
    path = tmp_path / f"flip{i}.mcap"
    path.write_bytes(bytes(bad))
    return path


def test_50_one_byte_flips_are_refused_named_or_harmless(tmp_path, chunked, monkeypatch):
    path, data, chunks, baseline = chunked
    assert len(chunks) > 20 and baseline["damaged"] == []
    outcomes = {}
    for i, (pos, mask) in enumerate(_flips(data, chunks)):
        outcomes[pos, mask] = _outcome(_flipped(tmp_path, data, pos, mask, i), baseline)
    changed = [k for k, v in outcomes.items() if v == "CHANGED"]
    assert not changed, f"flips at {changed} changed the figures silently"
    tally = {v: list(outcomes.values()).count(v) for v in set(outcomes.values())}
    assert tally.get("gap", 0) >= 10, tally  # the flips inside chunks
    # without the CRC checks some of the flips they caught change the figures silently
    monkeypatch.setattr(mcap_reader, "CHECK_CRCS", False)
    unchecked = [
        _outcome(_flipped(tmp_path, data, pos, mask, i), baseline, checked=False)
        for i, ((pos, mask), v) in enumerate(outcomes.items())
        if v in ("gap", "refused")
    ]
    assert "CHANGED" in unchecked, unchecked


def _first_flip(data, chunks, baseline, tmp_path, kind):
    for i, (pos, mask) in enumerate(_flips(data, chunks)):
        path = _flipped(tmp_path, data, pos, mask, i)
        if _outcome(path, baseline) == kind:
            return path
    raise AssertionError(f"no flip gives {kind}")


def test_a_damaged_chunk_is_a_named_gap_on_the_command_line(tmp_path, chunked):
    path, data, chunks, baseline = chunked
    bad = _first_flip(data, chunks, baseline, tmp_path, "gap")
    cli = [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", str(bad)]
    r = subprocess.run(cli, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "the chunk at byte" in r.stderr
    r = subprocess.run(
        cli + ["--allow-gaps", "--json"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    offsets = {c.chunk_start_offset for c in chunks}
    assert len(m["damaged"]) == 1 and m["damaged"][0]["offset"] in offsets
    assert "/drive" in m["damaged"][0]["topics"] and "the chunk at byte" in m["skipped"]["text"]
    assert m["samples"] < baseline["samples"]


def test_a_damaged_record_outside_the_chunks_is_refused_in_one_line(tmp_path, chunked):
    path, data, chunks, baseline = chunked
    meta = data.rindex(b"config_text")  # the recorded config, in a metadata record
    bad = _flipped(tmp_path, data, meta + 40, 0x01, 0)
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "fails its CRC check" in r.stderr


def test_a_damaged_chunk_is_skipped_by_replay_with_one_warning(tmp_path, chunked):
    """replay reads the recording as it publishes: a chunk that fails its CRC is skipped, said in
    one warning naming it, and every other message is replayed, in order."""
    from piezo_scanner.ros.replay_node import Messages

    path, data, chunks, baseline = chunked
    bad = _first_flip(data, chunks, baseline, tmp_path, "gap")

    class Log:
        def __init__(self):
            self.lines = []

        def warning(self, text):
            self.lines.append(text)

    log = Log()
    msgs = Messages(str(bad), set(), log)
    got = []
    while (m := msgs.peek()) is not None:
        got.append(m)
        msgs.pop()
    assert len(log.lines) == 1 and "the chunk at byte" in log.lines[0], log.lines
    assert "not replayed" in log.lines[0]
    # every message but those of the damaged chunk, in the file's order
    every = [(t, d, pub) for t, _s, d, _l, pub in mcap_reader.iter_raw(str(path))]
    lost = len(every) - len(got)
    assert 0 < lost < len(every) // 5
    it = iter(every)
    assert all(any(m == e for e in it) for m in got)  # a subsequence of the original
    msgs.rewind()  # loop: from the start again, the warning not repeated
    again = []
    while (m := msgs.peek()) is not None:
        again.append(m)
        msgs.pop()
    assert again == got and len(log.lines) == 1
