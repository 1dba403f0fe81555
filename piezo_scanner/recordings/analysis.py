"""Metrics of a recording: the same definitions as ``simulate --json``
(:mod:`piezo_scanner.scan.metrics`)."""

from __future__ import annotations

import math

from piezo_scanner.core.errors import PiezoScannerError, refuse
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.recordings.mcap_reader import chunk_text
from piezo_scanner.recordings.read import load, recorded_setup, runs_of
from piezo_scanner.recordings.regimes import find_regimes
from piezo_scanner.recordings.stream_read import Fallback, census
from piezo_scanner.scan.metrics_stream import ScanMetricsStream, metrics_of
from piezo_scanner.scan.params import spec_from_params
from piezo_scanner.scan.paths import settle_time_s


def spec_of_overrides(ov: dict):
    """The ScanSpec of a run's node parameters (``run_graph.overrides``; those a recording lacks:
    ScanSpec's defaults)."""

    return spec_from_params(ov)


def _gap_text(gaps: dict, damaged: list = ()) -> str:
    """The missing samples by topic, then the chunks skipped as damaged (what they held is among
    the missing samples, or past the last sample read), in one line."""
    parts = []
    for topic, runs in gaps.items():
        if runs:
            missing = sum(b - a + 1 for a, b in runs)
            shown = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:3]) + (
                " ..." if len(runs) > 3 else ""
            )
            parts.append(f"{topic} misses {missing} sample(s) ({shown})")
    parts += [chunk_text(d) for d in damaged[:3]]
    if len(damaged) > 3:
        parts.append(f"{len(damaged) - 3} more damaged chunk(s)")
    return "; ".join(parts)


def unread_text(metrics: dict) -> str:
    """One line of the messages read but not kept as another sender's (``foreign``) or unreadable
    (``malformed``), by topic; "" when there are none."""
    parts = []
    for key, what in (
        ("foreign", "foreign (another sender's copies, not kept)"),
        ("malformed", "malformed (wrong size or byte order, or undecodable: skipped)"),
    ):
        some = {t: n for t, n in (metrics.get(key) or {}).items() if n}
        if some:
            parts.append(f"{what}: " + ", ".join(f"{t} {n}" for t, n in some.items()))
    return "; ".join(parts)


def _per_regime(metrics: dict, rec, cfg, ov: dict, smp, a: int, b: int, saturated: int) -> None:
    """The metrics of each regime (controller and scan as set, :mod:`.regimes`) into
    ``metrics["regimes"]``, and a ``warning`` when the run mixes more than one: the figures over
    the whole run then mix them."""

    plan = regime_plan(find_regimes(rec, cfg, ov, smp.n), cfg, a, b)
    for _, stream, lo, hi in plan:
        if stream is not None:
            stream.feed(smp.m[lo:hi, 2], smp.desired_dx[lo:hi], smp.u[lo:hi, 0])
    put_regimes(metrics, plan, saturated)


def regime_plan(regimes: list, cfg, a: int, b: int) -> list:
    """(entry, stream, lo, hi) of each regime (regimes.find_regimes) that samples a .. b - 1
    reach: its entry of ``metrics["regimes"]`` (:func:`regime_entry`) and, when it is at least a
    period long, the metrics (ScanMetricsStream) its samples lo .. hi - 1 are to be fed to: the
    drive's x column, the transient of the switch (or of the start) settled first."""

    out = []
    for r in regimes:
        lo, hi = max(a, r["first_sample"]), min(b, r["last_sample"] + 1)
        if hi <= lo:
            continue
        spec = spec_from_params(r["overrides"])
        entry = regime_entry(
            lo,
            hi - 1,
            r["started_by"],
            r["changed"],
            bool(r["overrides"].get("controller.enabled", True)),
        )
        stream = None
        if hi - lo >= int(round(cfg.rate_hz / spec.frequency_hz)):
            settle = max(0.0, settle_time_s(cfg, spec) - (lo - r["first_sample"]) / cfg.rate_hz)
            stream = ScanMetricsStream(cfg.rate_hz, spec.frequency_hz, settle, spec.waveform)
        out.append((entry, stream, lo, hi))
    return out


def put_regimes(metrics: dict, plan: list, saturated: int) -> None:
    """``metrics["regimes"]`` of a :func:`regime_plan` whose streams were fed, and the warning of
    a run that mixes regimes."""
    out = []
    for entry, stream, _, _ in plan:
        if stream is not None:
            m = stream.result(saturated)
            entry.update({k: m[k] for k in ("tracking", "harmonics_db", "window")})
        out.append(entry)
    metrics["regimes"] = out
    if len(out) > 1:
        what = "; ".join(
            f"samples {e['first_sample']}-{e['last_sample']}: {e['started_by']}" for e in out
        )
        metrics["warning"] = (
            f"the run mixes {len(out)} regimes ({what}): the figures over the whole run mix them; "
            "each regime has its own (the regime lines; --json: 'regimes')"
        )


def regime_entry(
    first: int, last: int, started_by: str, changed: dict, controller_enabled: bool, m=None
) -> dict:
    """One regime of ``metrics["regimes"]``: its samples, what started it, what it changed, the
    controller's state, and the figures of its metrics ``m`` (tracking, harmonics, window) when it
    is at least a period long."""
    entry = {
        "first_sample": first,
        "last_sample": last,
        "started_by": started_by,
        "changed": changed,
        "controller_enabled": controller_enabled,
    }
    if m is not None:
        entry.update({k: m[k] for k in ("tracking", "harmonics_db", "window")})
    return entry


def regimes_of(metrics: dict, rec, smp) -> None:
    """``metrics`` (of a run's whole scan) with the regimes of its recording ``rec`` (samples
    ``smp``), as :func:`analyze` reports them."""
    cfg, ov, _ = recorded_setup(rec, "the run's recording")
    _per_regime(metrics, rec, cfg, ov, smp, 0, smp.n, saturated_of(rec.status))


def _checked_frequency(f, rate_hz: float) -> float:
    """``f``, the scan frequency given to `analyze --frequency`, or a ConfigError naming the option
    and the frequencies the recording's loop rate accepts."""
    f = float(f)
    accepted = f"(0, {rate_hz / 4:g}] Hz, dividing the recording's loop rate {rate_hz:g} Hz"
    if not (math.isfinite(f) and 0 < f <= rate_hz / 4):
        refuse("--frequency", f, accepted)
    per = rate_hz / f
    if abs(per - round(per)) > 1e-9 * per:
        refuse("--frequency", f, accepted)
    return f


def saturated_of(status: list) -> int:
    """The plant's saturated samples, from a recording's statuses (the largest it reported)."""
    plant_status = [s for s in status if s["node"].endswith("plant_emulator")]
    return max((s["saturated_samples"] for s in plant_status), default=0)


def resets_of(status: list) -> int:
    """The times the plant's reset service started the scan again, from a recording's statuses
    (the plant's status says ``reset`` once at each)."""
    return sum(s["node"].endswith("plant_emulator") and s.get("mode") == "reset" for s in status)


def _refuse_resets(path: str, resets: int) -> None:
    """A recording of a loop that was reset holds samples of more than one run under the same
    indices: refused, in one line, rather than mixed."""
    if resets:
        raise PiezoScannerError(
            f"{path}: the loop was reset {resets} time(s) while it was recorded (the plant's "
            "status 'reset'): the scan started again at sample 0, so its samples before and after "
            "share their indices and are not joined; record each run on its own "
            "(docs/protocol.md: reset)"
        )


def _stretch(path: str, smp, allow_gaps: bool) -> tuple[int, int, dict | None]:
    """(a, b, skipped): the samples a .. b - 1 the metrics cover, and what was left out (None: all
    of them); a PiezoScannerError for a recording with gaps without ``allow_gaps``."""
    if smp.complete:
        return 0, smp.n, None
    text = _gap_text(smp.gaps, smp.damaged)
    if not allow_gaps:
        raise PiezoScannerError(
            f"parameter 'FILE': {path}: {text}; metrics over a gap would be wrong "
            "(accepted: a complete recording, or --allow-gaps for the longest complete "
            "stretch)"
        )
    a, b = smp.longest_run()
    return a, b, {"kept": [a, b - 1], "gaps": smp.gaps, "text": text}


def _counts(metrics: dict, rec, zero_driven: list, samples: int, skipped, where: str) -> dict:
    """``metrics`` with what the recording holds: its messages, gaps, copies and senders."""
    meta = rec.metadata.get("piezo_scanner.recording", {})
    metrics["messages"] = rec.counts
    metrics["gaps"] = meta.get("gaps", {}) if not rec.recovered else "unknown: recovered file"
    metrics["duplicates"] = rec.duplicates
    metrics["rejected"] = rec.rejected
    metrics["foreign"] = rec.foreign  # valid copies from a sender other than the loop's (read.load)
    metrics["zero_driven"] = zero_driven  # [first, last] runs: controller faults
    metrics["malformed"] = rec.malformed  # unreadable messages, skipped
    metrics["damaged"] = rec.damaged  # chunks skipped as damaged
    metrics["samples"] = samples
    metrics["skipped"] = skipped
    metrics["parameters_from"] = where
    metrics["real_time_factor"] = rec.real_time_factor
    metrics["recovered"] = rec.recovered
    return metrics


def _no_samples(path: str) -> PiezoScannerError:
    return PiezoScannerError(f"parameter 'FILE': {path} holds no drive and measurement samples")


def analyze(path: str, frequency_hz: float | None = None, allow_gaps: bool = False) -> dict:
    """The metrics of ``simulate --json`` of a recording, over its samples joined by index.

    A recording with missing samples, or with chunks skipped as damaged (``damaged``: each chunk's
    byte offset, topics and reason), is refused (one line naming them) unless ``allow_gaps``: then
    the metrics are those of the longest stretch every topic has, and ``skipped`` says what was left
    out. Messages skipped as unreadable are counted in ``malformed``, those of other senders in
    ``foreign``; neither changes the figures.

    The recording is read chunk by chunk, twice (:mod:`.stream_read`: what it holds, then its
    samples in order into the metrics), in memory that does not grow with it; the figures and
    counts are :func:`analyze_loaded`'s, which reads it whole (:func:`.read.load`), and which
    reads the recordings the streamed reading does not (sample indices past 2**53)."""

    c = census(path)
    _refuse_resets(path, c.resets)
    if not c.exact:
        return analyze_loaded(path, frequency_hz, allow_gaps)
    rec = c.recording()
    if c.n == 0:
        raise _no_samples(path)
    cfg, ov, where, spec = _recorded_scan(rec, path, frequency_hz)
    a, b, skipped = _stretch(path, c, allow_gaps)
    rate = cfg.rate_hz
    f = spec.frequency_hz
    saturated = c.saturated if c.saturated is not None else 0
    metrics, whole, plan = {}, None, []
    if spec.waveform in ("sweep", "multisine"):
        metrics["excitation"] = {k[5:]: v for k, v in ov.items() if k.startswith("scan.")}
    elif b - a >= int(round(rate / f)):
        settle = max(0.0, settle_time_s(cfg, spec) - a / rate)
        linear = LinearDx(cfg) if a == 0 else None
        whole = ScanMetricsStream(rate, f, settle, spec.waveform, linear)
        regimes = find_regimes(rec, cfg, ov, c.n, c.block_starts(), c.differs)
        plan = regime_plan(regimes, cfg, a, b)
        # a regime over the same samples, scan and settling as the whole run has its figures
        same = (a, b, whole.frequency_hz, whole.settle_s, whole.waveform)
        for i, (entry, st, lo, hi) in enumerate(plan):
            if st is not None and (lo, hi, st.frequency_hz, st.settle_s, st.waveform) == same:
                plan[i] = (entry, whole, lo, hi)
    if whole is not None:
        taps = [(a, b, whole, a == 0)]
        taps += [(lo, hi, st, False) for _, st, lo, hi in plan if st not in (None, whole)]
        try:
            c.feed(a, b, taps)
        except Fallback:
            return analyze_loaded(path, frequency_hz, allow_gaps)
        metrics = whole.result(saturated)
        put_regimes(metrics, plan, saturated)
    return _counts(metrics, rec, c.zero_runs(), b - a, skipped, where)


def _recorded_scan(rec, path: str, frequency_hz: float | None):
    """(config, overrides, where they came from, the scan) of a recording, the scan's frequency
    replaced by ``frequency_hz`` (`analyze --frequency`) when given."""
    cfg, ov, where = recorded_setup(rec, path)
    spec = spec_of_overrides(ov)
    if frequency_hz is not None:
        spec.frequency_hz = _checked_frequency(frequency_hz, cfg.rate_hz)
    return cfg, ov, where, spec


def analyze_loaded(path: str, frequency_hz: float | None = None, allow_gaps: bool = False) -> dict:
    """:func:`analyze` of the recording read whole (:func:`.read.load`, its samples as arrays)."""

    rec = load(path)
    _refuse_resets(path, resets_of(rec.status))
    smp = rec.samples()
    if smp.n == 0:
        raise _no_samples(path)
    cfg, ov, where, spec = _recorded_scan(rec, path, frequency_hz)
    a, b, skipped = _stretch(path, smp, allow_gaps)
    rate = cfg.rate_hz
    f = spec.frequency_hz
    saturated = saturated_of(rec.status)
    metrics = {}
    if spec.waveform in ("sweep", "multisine"):
        metrics["excitation"] = {k[5:]: v for k, v in ov.items() if k.startswith("scan.")}
    elif b - a >= int(round(rate / f)):
        settle = max(0.0, settle_time_s(cfg, spec) - a / rate)
        u = smp.u[a:b]
        metrics = metrics_of(
            smp.m[a:b, 2],
            smp.desired_dx[a:b],
            u if a == 0 else u[:, 0],
            rate,
            f,
            settle,
            saturated,
            spec.waveform,
            LinearDx(cfg) if a == 0 else None,
        )
    if "tracking" in metrics:
        _per_regime(metrics, rec, cfg, ov, smp, a, b, saturated)
    return _counts(metrics, rec, runs_of(rec.zero_driven), b - a, skipped, where)
