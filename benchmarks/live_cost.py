"""The live view's cost to the loop: the main job (`run --out`, the nodes and the recorder
composed in one process, PVPF with closed-loop feed-forward, 1 s simulated) without the live view,
with it, and with it watched by a Foxglove WebSocket client (a process of its own, as a browser
would be) subscribed to every channel. The runs of the rows are interleaved, round by round, so that
the machine's drift spreads over all of them; each figure is the median of the loop's real-time
factors (start-up left out).

    python -m benchmarks.live_cost [--repeats 5] [--seconds 1]

:func:`watch` is the client: also the one of test/test_live_view.py.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time

SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK's server (0.30) refuses the older foxglove.websocket.v1
# a message frame: opcode 1, subscription id, log time (ns), then the payload
MESSAGE_DATA = struct.Struct("<BIQ")
ROWS = ("without live view", "live view", "live view, watched")


async def _watch(
    url: str, seconds: float, keep: bool, connect_timeout_s: float, counts: dict | None = None
) -> dict:
    import websockets

    t0 = time.monotonic()
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
            break
        except OSError:
            if time.monotonic() - t0 > connect_timeout_s:
                raise
            await asyncio.sleep(0.02)
    channels, by_sub, messages = {}, {}, {}
    counts = {} if counts is None else counts  # (a caller may watch it fill)
    end = time.monotonic() + seconds
    async with ws:
        while (left := end - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    subs = []
                    for ch in op["channels"]:
                        channels[ch["topic"]] = ch
                        by_sub[len(by_sub) + 1] = ch["topic"]
                        subs.append({"id": len(by_sub), "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[0] != 1:
                continue
            _, sub, log_time = MESSAGE_DATA.unpack_from(frame)
            topic = by_sub[sub]
            counts[topic] = counts.get(topic, 0) + 1
            if keep:
                messages.setdefault(topic, []).append((log_time, bytes(frame[13:])))
    return {"channels": channels, "counts": counts, "messages": messages}


def watch(
    url: str,
    seconds: float,
    keep: bool = True,
    connect_timeout_s: float = 30.0,
    counts: dict | None = None,
) -> dict:
    """Connect to the Foxglove WebSocket server at ``url`` (retrying for ``connect_timeout_s``),
    subscribe to every channel it advertises, and take messages for ``seconds`` of wall time or
    until the server closes. ``channels``: topic -> the advertised channel (encoding, schemaName,
    schemaEncoding, schema); ``counts``: topic -> messages; with ``keep``, ``messages``: topic ->
    [(log time ns, payload bytes)]. ``counts``, if given, is filled as the messages come."""
    return asyncio.run(_watch(url, seconds, keep, connect_timeout_s, counts))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_cost(repeats: int = 5, seconds: float = 1.0, rows=ROWS) -> dict:
    """The loop's real-time factor of the main job per row of ROWS: ``runs`` and their ``rtf``
    median; ``cost_pct``: how much slower than the row without the live view, %."""
    from piezo_scanner.ros.domains import own_domain

    own_domain()
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.scan.spec import ScanSpec

    out = {name: {"runs": []} for name in rows}
    with tempfile.TemporaryDirectory() as tmp:
        bag = os.path.join(tmp, "scan.mcap")

        def one(name: str) -> float:
            spec = ScanSpec(
                duration_s=seconds, controller="pvpf", feedforward="closed-loop", y_amplitude=10.0
            )
            port = _free_port() if name != "without live view" else None
            client = None
            if name.endswith("watched"):
                client = subprocess.Popen(
                    [sys.executable, "-m", "benchmarks.live_cost", "--watch", str(port)],
                    stdout=subprocess.DEVNULL,
                )
            try:
                run = run_composed(
                    "config/voltage.yaml",
                    spec,
                    progress=False,
                    record=bag,
                    force=True,
                    log_level="warn",
                    live_port=port,
                )
            finally:
                if client is not None:
                    client.wait(timeout=60)
            return run.metrics["real_time_factor"]

        for _ in range(repeats):
            for name in rows:
                out[name]["runs"].append(one(name))
    for name in rows:
        out[name]["rtf"] = statistics.median(out[name]["runs"])
    base = out.get("without live view", {}).get("rtf")
    for name in rows:
        if base:
            out[name]["cost_pct"] = 100.0 * (1.0 - out[name]["rtf"] / base)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated s per run")
    ap.add_argument("--watch", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the client
    args = ap.parse_args(argv)
    if args.watch:
        r = watch(f"ws://127.0.0.1:{args.watch}", seconds=600.0, keep=False)
        print(json.dumps(r["counts"]))
        return 0
    r = live_cost(args.repeats, args.seconds)
    for name in ROWS:
        runs = ", ".join(f"{x:.2f}" for x in r[name]["runs"])
        cost = f", {r[name]['cost_pct']:+.1f} % slower" if "cost_pct" in r[name] else ""
        print(f"{name:22s} RTF {r[name]['rtf']:.2f} (median of {runs}){cost}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
