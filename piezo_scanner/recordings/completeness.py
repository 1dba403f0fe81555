"""Whether a recording holds what the loop ran: the recorder's own check as it wrote, and the
samples a recording misses beyond the loop's own gaps.
"""

from __future__ import annotations

from piezo_scanner.recordings.analysis import regime_entry
from piezo_scanner.recordings.read import recorded_summary
from piezo_scanner.recordings.regimes import REGIME_PREFIXES
from piezo_scanner.recordings.sample_runs import SampleRuns


def checked_by_the_recorder(m: dict, recording: str, loop_gaps: dict, spec) -> bool:
    """A complete run whose recording holds every sample by the recorder's own check as it wrote
    (its ``piezo_scanner.recording`` record: no gap, every sample of drive and measurement) and
    changed nothing while it ran (no ``scan.*`` or ``controller.*`` parameter event): ``m`` gets
    what reading the file back would give it (its messages, gaps, samples and one regime), and
    True. Else False, ``m`` untouched: the recording is read back."""

    if "tracking" not in m or m.get("interrupted") or any(loop_gaps.values()):
        return False
    quick = recorded_summary(recording)
    if quick is None:
        return False
    rec = quick["metadata"].get("piezo_scanner.recording") or {}
    graph = quick["metadata"].get("piezo_scanner.graph") or {}
    n = m["samples"]
    per_sample = {t.rsplit("/", 1)[-1]: t for t in rec.get("samples", {})}
    if set(per_sample) < {"drive", "measurement"} or any(
        rec["samples"][per_sample[t]] < n or rec["gaps"].get(per_sample[t])
        for t in ("drive", "measurement")
    ):
        return False
    for e in graph.get("parameter_events") or []:
        if any(k.startswith(REGIME_PREFIXES) for k in e.get("changed", {})):
            return False
    m["messages"] = quick["counts"]
    m["gaps"] = {t: len(g) for t, g in rec["gaps"].items()}
    m["recording"] = {
        "samples": n,
        "span": n,
        "missing": 0,
        "recovered": False,
        "checked": "by the recorder as it wrote (no gap, every sample; `analyze` reads it back)",
    }
    m["regimes"] = [regime_entry(0, n - 1, "start", {}, spec.controller != "off", m)]
    return True


def missing_from_recording(gaps: dict, loop_gaps: dict) -> int:
    """The samples the loop sent that the recording misses, each counted once: those in a gap of
    ``drive`` or ``measurement`` (``gaps``: topic -> [(first, last), ...]) that are not in the
    loop's own gap of the same topic (``loop_gaps``, the same form: samples for which no message
    was sent). A sample that misses both its drive and its measurement is one sample missing."""
    missing = SampleRuns()
    for topic in ("drive", "measurement"):
        lost = SampleRuns(gaps.get(topic, [])).minus(SampleRuns(loop_gaps.get(topic, [])))
        missing = missing.union(lost)
    return missing.size
