"""Recordings are read by sample index, not by row: tampered copies of an example bag (samples
removed, a duplicate with other values, NaN payloads, rows shuffled) give the right metrics or a
clear refusal."""

import json
import math
import struct
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.loop import wire
from piezo_scanner.recordings.analysis import analyze

BAG = "bags/pvpf_feedforward.mcap"


def rewrite(src: str, dst: str, edit, edit_meta=None) -> None:
    """Copy a recording; ``edit(topic, data, log, pub)`` returns a list of (data, log, pub) to
    write instead; ``edit_meta(name, record)`` the metadata record to write instead."""
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        rows = [
            (ch.topic, msg.data, msg.log_time, msg.publish_time, ch.id, sc)
            for sc, ch, msg in reader.iter_messages(log_time_order=False)
        ]
        fh.seek(0)
        meta = [(m.name, dict(m.metadata)) for m in make_reader(fh).iter_metadata()]
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="ros2", library="test")
        sids, cids = {}, {}
        for sid, sc in summary.schemas.items():
            sids[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        for cid, ch in summary.channels.items():
            cids[cid] = w.register_channel(
                ch.topic, ch.message_encoding, sids[ch.schema_id], dict(ch.metadata)
            )
        for topic, data, log, pub, cid, _ in edit_rows(rows, edit):
            w.add_message(cids[cid], log, data, pub)
        for name, m in meta:
            w.add_metadata(name, edit_meta(name, m) if edit_meta else m)
        w.finish()


def edit_rows(rows, edit):
    out = []
    for topic, data, log, pub, cid, sc in rows:
        for d, lg, pb in edit(topic, data, log, pub):
            out.append((topic, d, lg, pb, cid, sc))
    return out


def _sample(data: bytes) -> int:
    """The sample index of a DriveCommand or a Measurement (both start with the header, then the
    index)."""
    return struct.unpack_from("<Q", data, 4)[0]


def _with_drive_x(data: bytes, x: float) -> bytes:
    k, sec, ns, _, y, sender = wire.unpack_drive(data)
    return wire.pack_drive(k, sec, ns, x, y, sender)


@pytest.fixture(scope="module")
def clean():
    return analyze(BAG)


def test_removed_measurements_are_refused_with_one_line_and_allowed_on_request(tmp_path, clean):
    path = str(tmp_path / "gap.mcap")
    rewrite(
        BAG,
        path,
        lambda t, d, lg, pb: (
            [] if t.endswith("measurement") and 2000 <= _sample(d) < 2400 else [(d, lg, pb)]
        ),
    )
    with pytest.raises(
        PiezoScannerError, match=r"measurement misses 400 sample\(s\) \(2000-2399\)"
    ):
        analyze(path)
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", path],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--allow-gaps" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    m = analyze(path, allow_gaps=True)
    assert m["skipped"]["kept"] == [2400, 4999]
    # the stretch after the gap is a steady scan: the same tracking as the whole clean file, not 23
    # %
    assert m["tracking"]["rms_central80_pct"] == pytest.approx(
        clean["tracking"]["rms_central80_pct"], rel=0.3
    )
    assert m["hysteresis_width_pct"] is None  # the linear reference needs the drive from sample 0


def test_a_second_copy_with_other_values_does_not_replace_the_first(tmp_path, clean):
    path = str(tmp_path / "dup.mcap")

    def edit(t, d, lg, pb):
        if t.endswith("drive") and _sample(d) == 3000:
            return [
                (d, lg, pb),
                (_with_drive_x(d, 150.0), lg + 1, pb),
            ]  # a rogue copy after the real one
        return [(d, lg, pb)]

    rewrite(BAG, path, edit)
    m = analyze(path)
    assert m["duplicates"]["drive"] == 1
    for key in ("rms_central80_pct", "peak_pct"):
        assert m["tracking"][key] == clean["tracking"][key]
    assert m["hysteresis_width_pct"] == clean["hysteresis_width_pct"]
    assert m["io_loop_width_pct"] == clean["io_loop_width_pct"]


def test_nan_copies_are_rejected_and_never_used(tmp_path, clean):
    path = str(tmp_path / "nan.mcap")

    def edit(t, d, lg, pb):
        if t.endswith("drive") and _sample(d) % 500 == 7:
            return [
                (_with_drive_x(d, math.nan), lg - 1, pb),
                (d, lg, pb),
            ]  # a NaN copy first, then the real one
        return [(d, lg, pb)]

    rewrite(BAG, path, edit)
    m = analyze(path)
    assert m["rejected"]["drive"] == 10 and m["duplicates"]["drive"] == 0
    assert m["tracking"]["rms_central80_pct"] == clean["tracking"]["rms_central80_pct"]
    assert math.isfinite(m["io_loop_width_pct"])


def test_rows_in_any_order_give_the_same_metrics(tmp_path, clean):
    path = str(tmp_path / "shuffled.mcap")
    rng = np.random.default_rng(3)
    with open(BAG, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages(log_time_order=False))
    order = iter(rng.permutation(n))
    rewrite(
        BAG, path, lambda t, d, lg, pb: [(d, int(next(order)), pb)]
    )  # log times shuffled: file order changes
    m = analyze(path)
    for key in ("rms_central80_pct", "peak_pct"):
        assert m["tracking"][key] == clean["tracking"][key]
    assert m["samples"] == clean["samples"] == 5000


def test_analyze_json_of_a_clean_file_has_the_join_counts():
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", BAG, "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["duplicates"] == {"drive": 0, "measurement": 0, "reference": 0}
    assert m["rejected"] == {"drive": 0, "measurement": 0}
    assert m["skipped"] is None
    assert m["foreign"] == {"drive": 0, "measurement": 0, "reference": 0}
    assert m["zero_driven"] == []


def _with_sender(data: bytes, sender: int) -> bytes:
    k, sec, ns, x, y, _ = wire.unpack_drive(data)
    return wire.pack_drive(k, sec, ns, x, y, sender)


def test_a_restarted_controller_continues_the_loop_and_a_rogue_sender_is_foreign(tmp_path, clean):
    """A controller restarted at sample 3000 sends with a new id (and first resends drive 0, from
    behind); a rogue sends altered copies of samples 1000-1999 under a third id. The loop's drives
    are the first controller's up to 2999 and the new one's after: the metrics are the clean file's,
    the rogue is foreign."""
    path = str(tmp_path / "restart.mcap")
    first_drive = []

    def edit(t, d, lg, pb):
        if not t.endswith("drive"):
            return [(d, lg, pb)]
        k = _sample(d)
        if k == 0:
            first_drive.append(d)
        out = [(d if k < 3000 else _with_sender(d, 0xBEEF), lg, pb)]
        if (
            k == 3000
        ):  # the new controller's drive 0, sent when it started (the plant answers it from behind)
            out.insert(0, (_with_sender(first_drive[0], 0xBEEF), lg - 1, pb))
        if 1000 <= k < 2000:
            out.append((_with_sender(_with_drive_x(d, 12.5), 0xBAD), lg + 1, pb))
        return out

    def unnamed(name, record):
        # a graph whose nodes follow the first sender they hear (started node by node, no
        # senders.* parameters): a restarted node with a new id takes over
        if "run_info" in record:
            info = json.loads(record["run_info"])
            info["overrides"] = {
                k: v for k, v in info.get("overrides", {}).items() if not k.startswith("senders.")
            }
            record = dict(record, run_info=json.dumps(info))
        return record

    rewrite(BAG, path, edit, unnamed)
    from piezo_scanner.recordings.read import load

    rec = load(path)
    loop = rec.senders["drive"]
    assert isinstance(loop, tuple) and len(loop) == 2 and loop[1] == 0xBEEF and 0xBAD not in loop
    assert rec.foreign["drive"] == 1000
    assert rec.duplicates["drive"] == 1  # the new controller's drive 0
    m = analyze(path)
    for key in ("rms_central80_pct", "peak_pct"):
        assert m["tracking"][key] == clean["tracking"][key]
    assert m["samples"] == 5000
