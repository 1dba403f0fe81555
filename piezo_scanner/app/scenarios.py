"""`piezo-scanner check-controller --scenarios`: a control law through a rig's scenarios, with pass
or fail per scenario on thresholds the caller sets (a CI gate).

A scenario is a params file with an ``inject`` section (docs/injection.md). For each, the law runs
offline through the lock-step sides the graph's nodes step
(:class:`piezo_scanner.loop.simulator.ClosedLoop`; the graph gives the same samples):

* a raster scan: stable or not (no saturated sample, no drive refused by the plant, and the law's
  part of the drive ``u - r`` not growing: its RMS over the last quarter at most
  ``GROWTH_LIMIT`` times that of the second quarter), e_rms and e_max of the tracking error (% of
  the range, the central 80 % of each line: :mod:`piezo_scanner.scan.metrics`), and the
  faults the loop handled (lost measurements sent again, samples driven zero);
* a short multisine on x, open loop and closed by the law, both under the scenario: the damping is
  the open-loop peak of |G_dx| over the closed-loop one, in dB (H1 over whole periods,
  :func:`piezo_scanner.ident.frf.h1_periodic`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR, cfg_path, check_known
from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import LinearDx
from piezo_scanner.instrument.sensors import UM
from piezo_scanner.loop.simulator import ClosedLoop
from piezo_scanner.scan.metrics_stream import metrics_of
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.spec import ScanSpec

SHIPPED = ("scenario_noisy_sensor", "scenario_thermal_drift", "scenario_dropouts")
GROWTH_LIMIT = 2.0  # the law's drive may grow by this factor from the second to the last quarter
SWEEP = {  # the damping's multisine: x only, 1 V peak, 300-2000 Hz, 4096-sample periods
    "waveform": "multisine",
    "amplitude": 1.0,
    "band_low_hz": 300.0,
    "band_high_hz": 2000.0,
    "period_samples": 4096,
    "excite": "x",
}
SWEEP_PERIODS = 3  # one to settle, two averaged


@dataclass
class Thresholds:
    """What a scenario must meet: e_rms and e_max at most (% of the range), damping at least
    (dB)."""

    max_e_rms_pct: float = 1.5
    max_e_max_pct: float = 3.0
    min_damping_db: float = 10.0

    def check(self) -> None:
        for name, v, hi in (
            ("--max-e-rms", self.max_e_rms_pct, 1000.0),
            ("--max-e-max", self.max_e_max_pct, 1000.0),
            ("--min-damping-db", self.min_damping_db, 100.0),
        ):
            if not (math.isfinite(v) and 0 <= v <= hi):
                raise PiezoScannerError(f"parameter '{name}': {v:g} (accepted: [0, {hi:g}])")


@dataclass
class ScenarioResult:
    name: str
    stable: bool
    e_rms_pct: float
    e_max_pct: float
    damping_db: float
    lost: int  # measurements lost on their way
    resent: int  # the plant's retransmissions
    zero_driven: int  # samples the plant drove zero (a drive refused or missing)
    saturated: int
    growth: float  # RMS of u - r, last quarter over second quarter
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict:
        return {**{k: v for k, v in self.__dict__.items()}, "passed": self.passed}


def scenario_paths(names) -> list[str]:
    """The params files of the scenarios named (paths, or names of the package's config/); the
    shipped three for none."""
    out = []
    for name in names or [os.path.join(PACKAGE_CONFIG_DIR, f"{s}.yaml") for s in SHIPPED]:
        out.append(cfg_path(name, "--scenarios"))
    return out


def _scan(plan: RunPlan):
    """The loop over the plan's scan (its ClosedLoop and the rows of ClosedLoop.run) and its
    references."""
    refs = plan.references()
    loop = ClosedLoop.of(plan)
    return loop, loop.run(refs.r), refs


def damping_db(cfg: InstrumentConfig, spec: ScanSpec) -> float:
    """The open-loop peak of |G_dx| (x drive to d_x) over the closed-loop one, from the short
    multisine :data:`SWEEP` run through the scenario ``cfg`` with and without the law, dB."""
    from piezo_scanner.ident.frf import h1_periodic

    peaks = []
    P = SWEEP["period_samples"]
    for controller in ("off", spec.controller):
        sweep = ScanSpec(
            **SWEEP,
            duration_s=SWEEP_PERIODS * P / cfg.rate_hz,
            controller=controller,
            shift_rad_s=spec.shift_rad_s,
            law_params=spec.law_params if controller != "off" else {},
        )
        _, out, refs = _scan(RunPlan.build(cfg, sweep))
        lines = sweep.excitation(cfg.rate_hz).lines()
        frf = h1_periodic(refs.r[:, :1], out[:, 4:5] / UM, cfg.rate_hz, P, P, lines)
        h = frf.H[:, 0, 0]
        peaks.append(float(np.nanmax(np.abs(h))))
    if not all(math.isfinite(p) and p > 0 for p in peaks):
        return float("nan")
    return 20.0 * math.log10(peaks[0] / peaks[1])


def run_scenario(path: str, spec: ScanSpec, limits: Thresholds) -> ScenarioResult:
    """The law of ``spec`` through the scenario of the params file ``path``: its figures and the
    thresholds it fails (each a reason)."""
    from piezo_scanner.ros.parameters import OTHER_NODE_PARAMS, package_defaults

    cfg = InstrumentConfig.load(path, perturb=spec.perturb, inject=spec.inject)
    check_known(cfg.params, package_defaults(), path, also=OTHER_NODE_PARAMS)
    spec.check(cfg.rate_hz, cfg.rail_V)
    name = os.path.splitext(os.path.basename(path))[0]
    plan = RunPlan.build(cfg, spec)
    loop, out, refs = _scan(plan)
    ok = np.all(np.isfinite(out), axis=1)
    sat = loop.instrument.saturated_samples
    m = metrics_of(
        out[:, 4],
        refs.desired_dx_m,
        out[:, 0:2],
        cfg.rate_hz,
        spec.frequency_hz,
        plan.settle_s,
        sat,
        spec.waveform,
        LinearDx(cfg),
    )
    tr = m.get("tracking", {})
    e_rms, e_max = float(tr.get("rms_central80_pct", math.nan)), float(tr.get("peak_pct", math.nan))
    z = out[:, 0] - refs.r[:, 0]  # the law's part of the x drive
    q = len(z) // 4
    second, last = (float(np.sqrt(np.mean(z[a : a + q] ** 2))) for a in (q, len(z) - q))
    growth = last / second if second > 0 else (0.0 if last == 0 else math.inf)
    zero = len(loop.plant.zero_driven)
    stable = bool(ok.all()) and sat == 0 and zero == 0 and growth <= GROWTH_LIMIT
    damping = damping_db(cfg, spec) if stable else float("nan")
    res = ScenarioResult(
        name,
        stable,
        e_rms,
        e_max,
        damping,
        len(loop.plant.lost),
        loop.plant.counters.retransmissions,
        zero,
        sat,
        growth,
    )
    if not stable:
        why = []
        if sat:
            why.append(f"{sat} saturated samples")
        if zero:
            why.append(f"{zero} samples driven zero (drives refused)")
        if not ok.all():
            why.append("non-finite samples")
        if growth > GROWTH_LIMIT:
            why.append(f"the law's drive grows x{growth:.3g} over the scan")
        res.failures.append("unstable: " + ", ".join(why))
    if not e_rms <= limits.max_e_rms_pct:
        res.failures.append(f"e_rms {e_rms:.3g} % > {limits.max_e_rms_pct:g} %")
    if not e_max <= limits.max_e_max_pct:
        res.failures.append(f"e_max {e_max:.3g} % > {limits.max_e_max_pct:g} %")
    if stable and not damping >= limits.min_damping_db:
        res.failures.append(f"damping {damping:.3g} dB < {limits.min_damping_db:g} dB")
    if res.resent < res.lost:
        res.failures.append(f"{res.lost - res.resent} lost measurements not sent again")
    return res


def node_figures(check, config: str) -> dict | None:
    """e_rms and e_max (% of range) of a `check-controller NODE` run on a scenario (``config``
    injects something), and the lost measurements it resent; None on a nominal plant or a run
    that did not get through a scan period."""
    cfg = InstrumentConfig.load(config)
    if not cfg.injecting:
        return None
    n = len(check.desired_dx)
    if any(k not in check.d_x or k not in check.drives for k in range(n)):
        return None
    spec = ScanSpec(duration_s=n / cfg.rate_hz, y_amplitude=5.0)
    u = np.array([check.drives[k] for k in range(n)])
    m = metrics_of(
        np.array([check.d_x[k] for k in range(n)]),
        np.asarray(check.desired_dx),
        u,
        cfg.rate_hz,
        spec.frequency_hz,
        settle_time_s(cfg, spec),
        0,
        spec.waveform,
        LinearDx(cfg),
    )
    tr = m.get("tracking") or {}
    return {
        "e_rms_pct": tr.get("rms_central80_pct", math.nan),
        "e_max_pct": tr.get("peak_pct", math.nan),
        "lost_resent": len(check.lost),
    }


def format_result(r: ScenarioResult) -> str:
    """One line: PASS or FAIL, the scenario, its figures, and why it failed."""
    faults = (f"{r.lost} lost measurements resent" if r.lost else "no lost measurement") + (
        f", {r.zero_driven} samples driven zero" if r.zero_driven else ""
    )
    figures = (
        f"{'stable' if r.stable else 'UNSTABLE'}, e_rms {r.e_rms_pct:.3g} %, e_max "
        f"{r.e_max_pct:.3g} % of range, damping "
        + (f"{r.damping_db:.1f} dB" if math.isfinite(r.damping_db) else "-")
        + f"; faults handled: {faults}"
    )
    head = f"  {'PASS' if r.passed else 'FAIL'}  {r.name}: {figures}"
    return head + ("" if r.passed else f"\n        {r.name} fails: " + "; ".join(r.failures))
