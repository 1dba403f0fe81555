"""System identification from an emulated experiment (Section II, Figs. 4-5; Section VI-C, Figs.
22-23).

A recording of a sweep or multisine (``run --waveform sweep --out FILE.mcap``, or ``simulate``)
goes through :mod:`piezo_scanner.ident.frf` (H1 with coherence) and :mod:`piezo_scanner.ident.fit`:

* **open loop** (controller off): the input is the electrode drive. The recording holds the
  drive *command*; the known electronics are divided out as a user of the rig would (the voltage
  amplifier's gain and bandwidth, and on the d channels the sensor's gain and bandwidth, m -> um),
  from the recording's own parameters. Fits: Table I (or II) for each excited axis, plus the cross
  terms' level against the direct ones;
* **closed loop** (PVPF on): the input is the reference r of eq. (12). The closed-loop ``G_dx``
  of eq. (54) is fitted as a rational model at the loop rate (fourth order: plant and
  controller), which the generator can shape with (``--ff-fit``). Only the sensor is divided out.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.discretize import lag_response
from piezo_scanner.core.errors import PiezoScannerError, not_a_file_text
from piezo_scanner.core.plant import CHANNEL_NAMES
from piezo_scanner.ident.fit import DV_KEYS, VV_KEYS, fit_axis, fit_rational_z
from piezo_scanner.ident.frf import FRF, PeriodicH1, WelchH1
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.sensors import UM
from piezo_scanner.recordings.bagset import is_split
from piezo_scanner.recordings.read import load, recorded_setup
from piezo_scanner.scan.paths import settle_time_s
from piezo_scanner.scan.spec import ScanSpec

AXES = ("x", "y")


@dataclass
class Experiment:
    """The record of an experiment: in arrays, or (``chunks``, a recording read chunk by chunk)
    handed on in order by :meth:`feed` without being held."""

    r: np.ndarray | None  # (N, 2) reference (= drive command in open loop), the drive's unit
    V: np.ndarray | None  # (N, 2) V_x-, V_y-
    d_m: np.ndarray | None  # (N, 2) d_x, d_y, m
    cfg: InstrumentConfig
    scan: dict  # scan.* parameters of the run
    closed_loop: bool
    source: str = ""
    samples: int | None = None  # N (None: the arrays' length)
    chunks: object = None  # chunks(take): take(r, V, d_m) of consecutive samples, in order

    @property
    def n(self) -> int:
        return len(self.r) if self.samples is None else self.samples

    def feed(self, take) -> None:
        """``take(u, y)`` of the record in order: u the input r (m, 2); y V_x-, V_y-, d_x, d_y
        (m, 4; d in um)."""

        def pass_on(r, V, d_m):
            take(r, np.column_stack([V, d_m / UM]))

        if self.chunks is not None:
            self.chunks(pass_on)
        else:
            pass_on(self.r, self.V, self.d_m)


def experiment_from_arrays(r, V, d_m, cfg: InstrumentConfig, spec, source: str = "") -> Experiment:
    """An experiment from a simulator or graph run (``RunResult`` arrays and its ``ScanSpec``)."""
    scan = {
        f"scan.{k}": getattr(spec, k)
        for k in (
            "waveform",
            "amplitude",
            "band_low_hz",
            "band_high_hz",
            "excite",
            "period_samples",
        )
    }
    scan["controller.type"], scan["controller.shift_rad_s"] = spec.controller, spec.shift_rad_s
    scan.update({f"law.{k}": v for k, v in spec.law_params.items()})
    return Experiment(
        np.asarray(r), np.asarray(V), np.asarray(d_m), cfg, scan, spec.controller != "off", source
    )


def load_experiment(path: str, whole: bool = False) -> Experiment:
    """An experiment from a recording (graph or offline), with the instrument parameters it was
    made with: read chunk by chunk as :func:`estimate` takes it (:func:`stream_experiment`), in
    memory that does not grow with the recording; ``whole`` (or a file the chunked reader does not
    take): read whole into arrays (:func:`.read.load`). Both give the same samples."""

    if not os.path.isfile(path) and not is_split(path):
        raise PiezoScannerError(
            not_a_file_text(path, "FILE", "an .mcap recording of a sweep or multisine", ".mcap")
        )
    if not whole:
        from piezo_scanner.recordings.stream_read import Fallback

        try:
            exp = stream_experiment(path)
        except Fallback:
            exp = None
        if exp is not None:
            return exp
    rec = load(path)
    cfg, ov = _setup(rec, path)
    n = min(len(rec.drive), len(rec.measurement))
    if n == 0:
        raise PiezoScannerError(f"parameter 'FILE': {path} holds no drive and measurement samples")
    if rec.reference:
        r = np.column_stack(
            [np.concatenate([rec.reference[k][i] for k in sorted(rec.reference)]) for i in (0, 1)]
        )
    else:
        r = rec.drive[:, 1:3]
    n = min(n, len(r))
    for name, arr in (("drive", rec.drive), ("measurement", rec.measurement)):
        if not np.array_equal(arr[:n, 0], np.arange(n)):
            raise _missing(path, name, rec.damaged)
    closed, scan = _loop_of(ov)
    return Experiment(
        r[:n], rec.measurement[:n, 1:3], rec.measurement[:n, 3:5], cfg, scan, closed, path
    )


def _setup(rec, path: str):
    """(cfg, overrides) the recording was made with; refused when it holds none."""
    cfg, ov, where = recorded_setup(rec, path)
    if where.startswith("none recorded"):
        cut = (
            ": it is cut short (read up to its last complete chunk), and they were in the part "
            "that is missing"
            if getattr(rec, "recovered", False)
            else ""
        )
        raise PiezoScannerError(
            f"parameter 'FILE': {path} holds no instrument parameters{cut} (accepted: a "
            "recording made by `piezo-scanner run --out` or `simulate --out`, whole)"
        )
    return cfg, ov


def _missing(path: str, name: str, damaged) -> PiezoScannerError:
    """The refusal of a recording that misses samples of ``name``, naming the damaged chunks
    skipped (what they held is among the missing samples)."""
    from piezo_scanner.recordings.mcap_reader import chunk_text

    why = "".join(f"; {chunk_text(d)}" for d in list(damaged or [])[:3])
    return PiezoScannerError(
        f"parameter 'FILE': {path} misses {name} samples (gaps): an FRF needs every sample{why}"
    )


def _loop_of(ov: dict) -> tuple[bool, dict]:
    """(closed loop, the scan's and the controller's parameters) of a recording's overrides."""
    closed = bool(ov.get("controller.enabled", ov.get("controller.type", "off") != "off"))
    scan = {k: v for k, v in ov.items() if k.startswith(("scan.", "controller.", "law"))}
    if scan.get("law"):  # a law in place of controller.type
        scan["controller.type"] = scan["law"]
    if not closed:
        scan["controller.type"] = "off"
    return closed, scan


class _Take:
    """The chunked reader's tap (stream_read.Census.feed) of an experiment: every field of each
    sample, handed to ``take(r, V, d_m)``."""

    takes_samples = True

    def __init__(self, take):
        self.take = take

    def feed_samples(self, r, V, d_m, u) -> None:
        self.take(r, V, d_m)


def stream_experiment(path: str):
    """:func:`load_experiment`'s experiment from the chunked reader
    (:mod:`piezo_scanner.recordings.stream_read`): a first pass that counts, then the samples
    handed on in order each time :meth:`Experiment.feed` is called. The same samples and the same
    refusals as the whole read; a :class:`~.stream_read.Fallback` for a recording without
    reference blocks (its input is then the drive) or one the reader does not take."""
    from piezo_scanner.recordings.stream_read import Fallback, census

    c = census(path)
    cfg, ov = _setup(c.recording(), path)
    if not len(c.reference):
        raise Fallback("no reference blocks")
    n = c.n
    ref = c.gaps["reference"]
    if ref and ref[-1][1] == n - 1:  # the reference ends before the samples do
        n = ref[-1][0]
        ref = ref[:-1]
    if n <= 0:
        raise PiezoScannerError(f"parameter 'FILE': {path} holds no drive and measurement samples")
    for name in ("drive", "measurement", "reference"):
        gaps = ref if name == "reference" else [g for g in c.gaps[name] if g[0] < n]
        if gaps:
            raise _missing(path, name, c.damaged)
    closed, scan = _loop_of(ov)

    def chunks(take):
        c.feed(0, n, [(0, n, _Take(take), True)])

    return Experiment(None, None, None, cfg, scan, closed, path, n, chunks)


def estimate(exp: Experiment, settle_s: float | None = None) -> FRF:
    """The FRF matrix H[f, (V_x-, V_y-, d_x um, d_y um), (x, y)], with the known electronics
    divided out."""

    cfg, scan = exp.cfg, exp.scan
    waveform = scan.get("scan.waveform", "")
    n = exp.n
    if settle_s is None:
        ctrl = scan.get("controller.type", "off") if exp.closed_loop else "off"
        known = ctrl in ("pvpf", "ppf", "irc") or ":" in str(ctrl)
        settle_s = settle_time_s(
            cfg,
            ScanSpec(
                controller=ctrl if known else "off",
                shift_rad_s=float(scan.get("controller.shift_rad_s", 2000.0)),
                law_params={k[4:]: v for k, v in scan.items() if k.startswith("law.")}
                if known and ctrl not in ("pvpf", "ppf")
                else {},
            ),
        )
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise PiezoScannerError(f"parameter '--settle': {settle_s} (accepted: >= 0 s)")
    if waveform in ("sweep", "multisine"):
        from piezo_scanner.scan.excitation import Excitation

        ex = Excitation(
            waveform,
            float(scan.get("scan.amplitude", 1.0)),
            float(scan["scan.band_low_hz"]),
            float(scan["scan.band_high_hz"]),
            int(scan["scan.period_samples"]),
            scan.get("scan.excite", "x"),
            cfg.rate_hz,
        )
        P = ex.period_samples
        settle = max(P, int(math.ceil(settle_s * cfg.rate_hz / P)) * P)
        warnings = []
        if n < settle + P:
            want = settle + P
            settle = P if n >= 2 * P else 0
            warnings.append(
                f"the record ({n} samples) is shorter than the settling time plus one period "
                f"({want} samples): the start transient is not over where the FRF is taken, so the "
                "fits are biased; record longer"
            )
        h1 = PeriodicH1(cfg.rate_hz, P, settle, ex.lines())
        exp.feed(h1.feed)
        frf = h1.result()
        frf.warnings = warnings
    else:
        h1 = WelchH1(cfg.rate_hz, skip=int(settle_s * cfg.rate_hz))
        exp.feed(h1.feed)
        frf = h1.result()
    w = frf.w
    sensor = cfg.sensor_gain * lag_response(cfg.sensor_bandwidth_hz, w, cfg.dt)
    frf.H[:, 2:4, :] /= sensor[:, None, None]
    if not exp.closed_loop and cfg.drive == "voltage":
        amp = cfg.amp_gain * lag_response(cfg.amp_bandwidth_hz, w, cfg.dt)
        frf.H /= amp[:, None, None]
    return frf


@dataclass
class Identification:
    frf: FRF
    closed_loop: bool
    drive: str
    dt: float  # s, the loop's sample time (the fits are ZOH models at this rate)
    fits: dict = field(default_factory=dict)  # axis -> AxisFit (open loop)
    # axis -> AxisFit, one second-order mode (the paper's)
    paper_fits: dict = field(default_factory=dict)
    closed: dict = field(default_factory=dict)  # closed-loop models and peaks
    cross: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        out: dict = {
            "loop": "closed" if self.closed_loop else "open",
            "drive": self.drive,
            "lines": int(len(self.frf.f_hz)),
            "records_averaged": int(self.frf.records),
            "band_hz": [float(self.frf.f_hz[0]), float(self.frf.f_hz[-1])],
            "warnings": self.frf.warnings,
        }
        if self.fits:
            first = next(iter(self.fits))
            out.update(self.fits[first].as_dict())  # the top-level keys: the first axis excited
            out["axes"] = {a: f.as_dict() for a, f in self.fits.items()}
            out["second_order"] = {a: f.as_dict() for a, f in self.paper_fits.items()}
            out["cross_terms"] = self.cross
        out.update(self.closed)
        return out


def _cross_summary(frf: FRF, i: int) -> dict:
    """Level of the cross terms (input i to the other axis) against the direct ones, dB."""
    o = 1 - i
    out = {}
    for name, (direct, cross) in (("V", (i, o)), ("d", (2 + i, 2 + o))):
        f, hd, _ = frf.term(direct, i)
        _, hc, _ = frf.term(cross, i)
        ratio = 20 * np.log10(np.abs(hc) / np.abs(hd))
        low = f < 500.0
        k = int(np.argmax(np.abs(hd)))
        out[name] = {
            "max_below_500Hz_db": float(ratio[low].max()) if low.any() else None,
            "at_resonance_db": float(ratio[k]),
            "resonance_hz": float(f[k]),
        }
    return out


def identify(
    exp: Experiment, modes: int = 2, settle_s: float | None = None, order: int = 4
) -> Identification:
    frf = estimate(exp, settle_s)
    ident = Identification(frf, exp.closed_loop, exp.cfg.drive, exp.cfg.dt)
    excited = [i for i in (0, 1) if np.isfinite(frf.H[:, i, i]).any()]
    if not excited:
        raise PiezoScannerError(
            "identify: no input carries power in the band (accepted: a sweep or multisine "
            "recording, or a record with a broadband drive)"
        )
    dt = exp.cfg.dt
    for i in excited:
        f, Gv, cv = frf.term(i, i)
        _, Gd, cd = frf.term(2 + i, i)
        w = 2 * np.pi * f
        peaks = {
            "G_v": float(20 * np.log10(np.abs(Gv).max())),
            "G_d": float(20 * np.log10(np.abs(Gd).max())),
        }
        if exp.closed_loop:
            gdx = fit_rational_z(w, Gd, dt, order, cd)
            gvx = fit_rational_z(w, Gv, dt, order, cv)
            ident.closed[f"closed_loop_G_d{AXES[i]}"] = gdx.as_dict() | {"dc_gain_um": gdx.dc_gain}
            ident.closed[f"closed_loop_G_v{AXES[i]}"] = gvx.as_dict()
            ident.closed[f"peaks_db_{AXES[i]}"] = peaks | {
                "G_v_hz": float(f[np.argmax(np.abs(Gv))]),
                "G_d_hz": float(f[np.argmax(np.abs(Gd))]),
            }
        else:
            fit = fit_axis(w, Gv, Gd, dt, exp.cfg.drive, cv, cd, modes=modes)
            ident.fits[AXES[i]] = fit
            ident.paper_fits[AXES[i]] = fit if modes == 1 else fit.one_mode
            fit.extra["peak_db"] = peaks
        ident.cross[AXES[i]] = _cross_summary(frf, i)
    return ident


def format_identification(ident: Identification, truth=None) -> str:
    """A readable summary; with ``truth`` (an AxisModel), the error of each parameter in %."""
    lines = [
        f"{ident.drive} drive, {'closed' if ident.closed_loop else 'open'} loop: "
        f"{len(ident.frf.f_hz)} lines {ident.frf.f_hz[0]:.1f}-{ident.frf.f_hz[-1]:.1f} Hz, "
        f"{ident.frf.records} record(s) averaged"
    ]
    lines += [f"  WARNING: {w}" for w in ident.frf.warnings]
    vv, dv = CHANNEL_NAMES[ident.drive]
    for axis, fit in ident.fits.items():
        for label, f in (
            ("fit", fit),
            ("one second-order mode (the paper's fit)", ident.paper_fits[axis]),
        ):
            m = f.model
            lines.append(f"  {axis}: {label}: {f.method}")
            for name, keys in ((vv, VV_KEYS), (dv, DV_KEYS)):
                parts = []
                for k in keys:
                    v = getattr(m, k)
                    err = (
                        f" ({100 * (v / getattr(truth, k) - 1):+.2f} %)"
                        if truth is not None and getattr(truth, k)
                        else ""
                    )
                    parts.append(f"{k} {v:.5g}{err}")
                lines.append(f"    {name}: " + ", ".join(parts))
            if f.split is not None:
                lines.append(f"    two modes: split {f.split:.4g}, weight of mode 1 {f.weight:.3f}")
            q = f.quality
            lines.append(
                f"    fit: NRMSE {q['G_v']['nrmse_pct']:.3f} % / {q['G_d']['nrmse_pct']:.3f} %, "
                f"mean coherence {q['G_v']['mean_coherence']:.4f} / "
                f"{q['G_d']['mean_coherence']:.4f}"
            )
            if f is fit and fit is ident.paper_fits[axis]:
                break
    for axis, c in ident.cross.items():
        lines.append(
            f"  cross terms from {axis}: V {c['V']['max_below_500Hz_db']:+.1f} dB below 500 Hz, "
            f"{c['V']['at_resonance_db']:+.1f} dB at {c['V']['resonance_hz']:.0f} Hz; d "
            f"{c['d']['max_below_500Hz_db']:+.1f} dB / {c['d']['at_resonance_db']:+.1f} dB "
            "(against direct)"
        )
    for k, v in ident.closed.items():
        if k.startswith("closed_loop_G_d"):
            q = v["quality"]
            lines.append(
                f"  {k}: order {q['order']} at the loop rate, NRMSE {q['nrmse_pct']:.3f} %, DC "
                f"gain {v['dc_gain_um']:.5g} um per drive unit, stable {q['stable']}"
            )
        elif k.startswith("peaks_db"):
            lines.append(
                f"  {k}: G_v peak {v['G_v']:+.1f} dB at {v['G_v_hz']:.0f} Hz, G_d peak "
                f"{v['G_d']:+.1f} dB"
            )
    return "\n".join(lines)
