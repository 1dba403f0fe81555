"""The cost per message of the package's MCAP writer against the ``mcap`` package's own
``mcap.writer.Writer``: the same 200,000 Measurement messages (60 bytes of CDR each, one channel),
the same chunk size (1 MiB) and compression (zstd), written to a file in a temporary directory.
Rows: ``mcap.writer.Writer.add_message``; ``McapWriter.write`` (one message a call, as a node's
callback writes); ``McapWriter.write_batch`` (1,000 messages a call, as the recorder writes its
intra-process queue). Each figure is the median of the runs, interleaved round by round. The
writer's compression thread runs beside the caller: on a machine with one free core the rows
also count its share.

    python -m benchmarks.mcap_write [--repeats 5] [--messages 200000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

SIZE = 60  # bytes of a Measurement message's CDR
BATCH = 1000


def _messages(n: int):
    from piezo_scanner.loop import wire

    return [
        wire.pack_measurement(k, k // 20000, k % 20000 * 50000, 1.0, 2.0, 3e-6, 4e-6)
        for k in range(n)
    ]


def _mcap_package(path: str, msgs) -> None:
    from mcap.writer import CompressionType, Writer

    from piezo_scanner.recordings.ros2_profile import schema_text

    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="bench")
        sid = w.register_schema(
            "piezo_scanner_msgs/msg/Measurement",
            "ros2msg",
            schema_text("piezo_scanner_msgs/msg/Measurement").encode(),
        )
        cid = w.register_channel("/measurement", "cdr", sid)
        for k, data in enumerate(msgs):
            t = k * 50000
            w.add_message(cid, t, data, t, k)
        w.finish()


def _writer(path: str):
    from piezo_scanner.recordings.mcap_writer import McapWriter
    from piezo_scanner.recordings.ros2_profile import qos_yaml

    w = McapWriter(path, force=True)
    cid = w.add_topic(
        "/measurement",
        "piezo_scanner_msgs/msg/Measurement",
        qos_yaml(True, False, 0, keep_all=True),
    )
    return w, cid


def _one_at_a_time(path: str, msgs) -> None:
    w, cid = _writer(path)
    for k, data in enumerate(msgs):
        t = k * 50000
        w.write(cid, data, t, t, k)
    w.finish()


def _batches(path: str, msgs) -> None:
    import numpy as np

    w, cid = _writer(path)
    for start in range(0, len(msgs), BATCH):
        part = msgs[start : start + BATCH]
        t = np.arange(start, start + len(part), dtype=np.uint64) * 50000
        w.write_batch(cid, b"".join(part), SIZE, t, t, start)
    w.finish()


ROWS = {
    "mcap.writer.Writer.add_message": _mcap_package,
    "McapWriter.write": _one_at_a_time,
    "McapWriter.write_batch (1,000 a call)": _batches,
}


def mcap_write(repeats: int = 5, messages: int = 200_000) -> dict:
    """{row: {'runs': [us a message, ...], 'median': us a message, 'bytes': file size}}."""
    msgs = _messages(messages)
    out = {name: {"runs": []} for name in ROWS}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            for name, fn in ROWS.items():
                path = os.path.join(tmp, "bench.mcap")
                t0 = time.perf_counter()
                fn(path, msgs)
                out[name]["runs"].append((time.perf_counter() - t0) / messages * 1e6)
                out[name]["bytes"] = os.path.getsize(path)
                os.remove(path)
    for row in out.values():
        row["median"] = statistics.median(row["runs"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--messages", type=int, default=200_000)
    args = ap.parse_args(argv)
    r = mcap_write(max(1, args.repeats), max(1, args.messages))
    base = r["mcap.writer.Writer.add_message"]["median"]
    print(
        f"{args.messages:,} Measurement messages of {SIZE} bytes, 1 MiB zstd chunks; median of "
        f"{args.repeats} runs"
    )
    for name, row in r.items():
        runs = ", ".join(f"{x:.2f}" for x in row["runs"])
        print(
            f"  {name:40s} {row['median']:6.2f} us a message  ({row['median'] / base:5.2f} of "
            f"mcap's; {row['bytes'] / 1e6:.1f} MB; runs {runs})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
