"""`bench long`: what a scan's length costs. The recorded main job (`run --out`, PVPF with
closed-loop feed-forward, the y ramp) at several simulated lengths, composed and one process per
node: the peak RSS of every process of the run, the loop's real-time factor (over the whole run,
its first and its last simulated minute), the time after the loop (``after_loop_s``: finishing,
checking the recording, the figures, the plot) against the loop's wall time, the recording's size,
and `analyze`'s peak RSS and time on it. The RSS of every process is sampled once a second; with
``--plot``, RSS against simulated time goes to a PNG.

    python -m benchmarks.bench long [--lengths 5,60,600] [--modes composed,processes] [--plot F]
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

PROGRESS = re.compile(r"\[run\] t_sim\s+([\d.]+) s .* wall\s+([\d.]+) s")


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc)."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out


def _rss_mb(pid: int) -> tuple[str, float] | None:
    """(name, RSS in MB) of a process: its node's name when it runs one, else its program's."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            rss = next(int(ln.split()[1]) for ln in fh if ln.startswith("VmRSS:")) / 1024
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            cmd = fh.read().split(b"\0")
    except (OSError, StopIteration):
        return None
    text = " ".join(c.decode(errors="replace") for c in cmd)
    for node in ("plant_emulator", "pvpf_controller", "raster_generator", "recorder", "watch"):
        if node in text:
            return node, rss
    return ("run" if "piezo_scanner.app.cli" in text else os.path.basename(cmd[0].decode())), rss


class Sampler(threading.Thread):
    """The RSS of every process under ``pid``, once every ``period_s``: (wall s, {name: MB})."""

    def __init__(self, pid: int, period_s: float = 1.0):
        super().__init__(daemon=True)
        self.pid, self.period = pid, period_s
        self.samples: list[tuple[float, dict]] = []
        self.stop = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        while not self.stop.is_set():
            got = {}
            for p in _tree(self.pid):
                r = _rss_mb(p)
                if r is not None:
                    got[r[0]] = got.get(r[0], 0.0) + r[1]
            self.samples.append((time.monotonic() - self.t0, got))
            self.stop.wait(self.period)

    def peaks(self) -> dict:
        out: dict[str, float] = {}
        for _, got in self.samples:
            for k, v in got.items():
                out[k] = max(out.get(k, 0.0), v)
        return out


def _minute_rtfs(progress: list[tuple[float, float]], seconds: float) -> tuple[float, float]:
    """The real-time factor over the first and over the last simulated minute (or fifth of the
    run, when shorter), from the progress lines (simulated s, wall s)."""
    span = min(60.0, seconds / 5)

    def rtf(a: float, b: float) -> float:
        pts = [(s, w) for s, w in progress if a <= s <= b]
        if len(pts) < 2 or pts[-1][1] <= pts[0][1]:
            return float("nan")
        return (pts[-1][0] - pts[0][0]) / (pts[-1][1] - pts[0][1])

    start = next((s for s, _ in progress if s > 0), 0.0)  # (start-up left out)
    return rtf(start, start + span), rtf(seconds - span, seconds)


def one(seconds: float, processes: bool, tmp: str) -> dict:
    out = os.path.join(tmp, f"long_{int(seconds)}_{'p' if processes else 'c'}.mcap")
    cmd = [
        sys.executable,
        "-m",
        "piezo_scanner.app.cli",
        "run",
        "--config",
        "config/voltage.yaml",
        "--controller",
        "pvpf",
        "--feedforward",
        "closed-loop",
        "--y-amplitude",
        "10",
        "--duration",
        str(seconds),
        "--out",
        out,
        "--json",
        "--force",
    ] + (["--processes"] if processes else [])
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = Sampler(p.pid)
    sampler.start()
    progress: list[tuple[float, float]] = []
    said: list[str] = []  # the run's other lines (its nodes' warnings and errors, its last words)

    def read_err():
        for line in p.stderr:
            m = PROGRESS.search(line)
            if m:
                progress.append((float(m.group(1)), float(m.group(2))))
            elif "[INFO]" not in line and line.strip():
                said.append(line.rstrip()[:300])
                del said[:-20]

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    stdout = p.stdout.read()
    p.wait()
    reader.join(5)
    sampler.stop.set()
    sampler.join(5)
    wall = time.monotonic() - t0
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    # exit 3 (the recording misses samples) still has the run's figures and the RSS of every
    # process: they are kept, with what the run said
    if p.returncode not in (0, 3) or not lines:
        return {"seconds": seconds, "processes": processes, "code": p.returncode, "said": said}
    m = json.loads(lines[-1])
    first, last = _minute_rtfs(progress, seconds)
    size = (
        sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(out) for f in fs)
        if os.path.isdir(out)
        else os.path.getsize(out)
    )
    # analyze of the recording: its peak RSS (the kernel's high-water mark) and its time
    t1 = time.monotonic()
    a = subprocess.run(
        [
            "/usr/bin/time",
            "-f",
            "%M",
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "analyze",
            out,
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    analyze_s = time.monotonic() - t1
    analyze_mb = int(a.stderr.strip().splitlines()[-1]) / 1024 if a.returncode == 0 else None
    os.unlink(out) if os.path.isfile(out) else None
    loop_wall = m["samples"] / 20000.0 / m["real_time_factor"] if m["real_time_factor"] else None
    return {
        "seconds": seconds,
        "processes": processes,
        "code": p.returncode,
        "samples": m["samples"],
        "missing": m.get("recording", {}).get("missing"),
        "rtf": m["real_time_factor"],
        "rtf_first": first,
        "rtf_last": last,
        "loop_wall_s": loop_wall,
        "after_loop_s": m.get("after_loop_s"),
        "command_wall_s": wall,
        "file_mb": size / 1e6,
        "peak_rss_mb": sampler.peaks(),
        "rss": sampler.samples,
        "progress": progress,
        "analyze_s": analyze_s,
        "analyze_peak_mb": analyze_mb,
        "rms_pct": m["tracking"]["rms_central80_pct"],
        "said": said,
    }


def print_rows(rows: list[dict]) -> None:
    print(
        "| mode | simulated | peak RSS, MB (per process) | loop RTF (first min, last min) | loop "
        "wall | after the loop | file | analyze: peak RSS, time |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        mode = "processes" if r["processes"] else "composed"
        if "rtf" not in r:
            print(f"| {mode} | {r['seconds']:g} s | failed (exit {r.get('code')}) | | | | | |")
            continue
        if r.get("code"):  # (exit 3: the recording misses samples; its figures are the loop's)
            mode += f" (exit {r['code']}: {r.get('missing')} samples missing from the recording)"
        peaks = ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["peak_rss_mb"].items()))
        share = 100 * r["after_loop_s"] / r["loop_wall_s"] if r["loop_wall_s"] else float("nan")
        print(
            f"| {mode} | {r['seconds']:g} s | {peaks} | {r['rtf']:.2f} ({r['rtf_first']:.2f}, "
            f"{r['rtf_last']:.2f}) | {r['loop_wall_s']:.1f} s | {r['after_loop_s']:.2f} s "
            f"({share:.1f} %) | {r['file_mb']:.0f} MB | {r['analyze_peak_mb'] or float('nan'):.0f} "
            f"MB, {r['analyze_s']:.1f} s |"
        )


def plot_rss(rows: list[dict], path: str) -> None:
    """RSS of each process against simulated time (from the progress lines: wall -> simulated)."""
    import numpy as np

    from piezo_scanner.app.plots import plt, save_figure

    longest = {}
    for r in rows:
        if r.get("rss") and r.get("progress"):
            key = "processes" if r["processes"] else "composed"
            if r["seconds"] >= longest.get(key, {}).get("seconds", 0):
                longest[key] = r
    if not longest:
        return
    fig, axes = plt.subplots(1, len(longest), figsize=(6 * len(longest), 4), squeeze=False)
    for ax, (key, r) in zip(axes[0], sorted(longest.items())):
        sim = np.array([s for s, _ in r["progress"]])
        wall = np.array([w for _, w in r["progress"]])
        names = sorted({k for _, got in r["rss"] for k in got})
        for name in names:
            t = np.array([w for w, got in r["rss"] if name in got])
            v = np.array([got[name] for _, got in r["rss"] if name in got])
            ax.plot(np.interp(t, wall, sim), v, lw=1, label=name)
        ax.set_xlabel("simulated time (s)")
        ax.set_ylabel("RSS (MB)")
        ax.set_title(f"{key}: main job, {r['seconds']:g} s simulated", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path)


def main(lengths, modes, plot: str | None, json_out: str | None) -> int:
    from piezo_scanner.ros.domains import own_domain

    own_domain()  # (a domain of its own: a graph run beside it for an hour is not its business)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode in modes:
            for seconds in lengths:
                r = one(seconds, mode == "processes", tmp)
                rows.append(r)
                slim = {k: v for k, v in r.items() if k not in ("rss", "progress", "said")}
                for line in r.get("said", []):
                    print(f"#   {line}", file=sys.stderr)
                print(f"# {mode} {seconds:g} s: {slim}", file=sys.stderr, flush=True)
    print_rows(rows)
    if plot:
        plot_rss(rows, plot)
        print(f"plot: {plot}")
    if json_out:
        with open(json_out, "w") as fh:
            json.dump(rows, fh)
    return 0 if all(r.get("code") == 0 for r in rows) else 1
