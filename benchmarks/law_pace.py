"""The pace of a plug-in law in the composed graph against the built-in PVPF's: `run` composed in
one process (intra-process delivery, no recorder), the same scan (30 V / 40 Hz triangle, no
feed-forward, no y ramp), once with ``--controller pvpf`` and once with the law. The runs are
interleaved, round by round, so that the machine's drift spreads over both; each figure is the
median of the loop's samples/s (start-up left out). Measure it on a quiet machine.

    python -m benchmarks.law_pace [--repeats 5] [--seconds 2] [--law FILE.py:CLASS]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "examples", "velocity_feedback.py") + ":VelocityFeedback"


def law_pace(law: str, repeats: int = 5, seconds: float = 2.0) -> dict:
    """{'pvpf': [...], law: [...]} samples/s of each run, and their medians and ratio."""
    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.scan.spec import ScanSpec

    config = os.path.join(ROOT, "config", "voltage.yaml")
    rows = {"pvpf": [], law: []}
    for _ in range(repeats):
        for name in rows:
            spec = ScanSpec(duration_s=seconds, controller=name, feedforward="none")
            run = run_composed(config, spec, progress=False)
            rows[name].append(run.metrics["real_time_factor"] * 20000.0)
    med = {name: statistics.median(v) for name, v in rows.items()}
    return {"runs": rows, "median": med, "ratio": med[law] / med["pvpf"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated s per run")
    ap.add_argument("--law", default=EXAMPLE, help="the law against PVPF (default: the example)")
    args = ap.parse_args(argv)
    r = law_pace(args.law, args.repeats, args.seconds)
    for name, runs in r["runs"].items():
        text = ", ".join(f"{x:,.0f}" for x in runs)
        print(f"{name}: {r['median'][name]:,.0f} samples/s (median of {text})")
    print(f"the law at {100 * r['ratio']:.0f} % of PVPF's pace")
    return 0


if __name__ == "__main__":
    sys.exit(main())
