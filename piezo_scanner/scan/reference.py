"""The reference of a scan, sample by absolute index (:class:`ReferenceGenerator`): the x triangle
or sine, shaped by the inverse of the path model (eqs. 7, 54, 68), and the slow y ramp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.sensors import UM
from piezo_scanner.scan.paths import PathModel, load_fitted_model, path_models
from piezo_scanner.scan.raster import ramp, shaped_triangle, sine, triangle
from piezo_scanner.scan.spec import ScanSpec


@dataclass
class References:
    t: np.ndarray  # s
    r: np.ndarray  # (N, 2) reference drive, the drive's unit
    raw_x: np.ndarray  # the unshaped x waveform
    desired_dx_m: np.ndarray  # desired d_x, m
    path_dc_gain: float  # um per drive unit


def memo_response(response):
    """``response(w)`` computed once per frequency vector: every block of a scan asks for the same
    harmonics (the same values, so blocks stay bit for bit the whole-run arrays)."""
    cache: dict[bytes, np.ndarray] = {}

    def memo(w):
        w = np.asarray(w, float)
        key = w.tobytes()
        got = cache.get(key)
        if got is None:
            got = cache[key] = np.asarray(response(w))
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return got

    return memo


class ReferenceGenerator:
    """The reference of a scan, sample by absolute index: any block [start, start + n) on demand.

    Values depend only on the sample index, so blocks and whole-run arrays agree bit for bit.
    """

    def __init__(self, cfg: InstrumentConfig, spec: ScanSpec, path: PathModel | None = None):
        """``path``: the path the shaping inverts, of the run's plan
        (:attr:`piezo_scanner.scan.plan.RunPlan.path`); None: designed here from ``spec``."""
        self.cfg, self.spec = cfg, spec
        self.wave = sine if spec.waveform == "sine" else triangle
        # the path the shaping inverts: the open loop for 'open-loop', else the loop's own (with
        # 'none' the loop's, whose DC gain the desired d_x scales with)
        if path is None:
            ff_ctrl = "off" if spec.feedforward == "open-loop" else spec.controller
            path = path_models(cfg, ff_ctrl, spec.shift_rad_s, spec.law_params)
        cont, samp, dc = path
        self.model = samp if spec.ff_model == "sampled" else cont
        if spec.ff_model == "fitted" and spec.feedforward != "none":
            fitted = load_fitted_model(spec.ff_fit_file, cfg.dt)
            self.model, dc = fitted.response, fitted.dc_gain
        elif spec.feedforward != "none" and self.model is None:
            raise PiezoScannerError(
                f"parameter 'feedforward': {spec.feedforward!r} with the law {spec.controller} "
                f"needs its {'linear' if samp is None else 'continuous'} form, which it does not "
                "give (accepted: 'none', 'open-loop', or ff_model 'fitted'; 'closed-loop' with a "
                "law that has one: pvpf, ppf, irc)"
            )
        self.model = memo_response(self.model) if self.model is not None else None
        self.dc = dc
        self.frame_s = spec.frame_s or spec.duration_s
        self.excitation = spec.excitation(cfg.rate_hz) if spec.is_excitation else None

    # a scan period of at most this many samples is computed once, as a table (at 20 kHz, a scan
    # of 0.4 Hz and faster)
    PERIOD_TABLE_MAX = 50_000

    def _shaped(self, start: int, n: int) -> np.ndarray:
        """The shaped input (7) of samples start .. start + n - 1. When a scan period is a whole
        number P of samples, sample k is computed at the time (k mod P) / rate: the sum of sines
        is periodic in P, and its phases stay small however long the scan runs. Its value depends
        on the sample alone, whatever the block: a period of up to PERIOD_TABLE_MAX samples is
        computed once and looked up (a block of the main job: 125 sines a sample otherwise)."""
        spec, cfg = self.spec, self.cfg
        k = np.arange(start, start + n)
        period = cfg.rate_hz / spec.frequency_hz
        whole = abs(period - round(period)) < 1e-9 * period
        if whole:
            k = k % int(round(period))

        def shaped(samples: np.ndarray) -> np.ndarray:
            return shaped_triangle(
                samples / cfg.rate_hz,
                spec.amplitude,
                spec.frequency_hz,
                self.model,
                self.dc,
                cfg.rate_hz / 2.0,
                spec.harmonics,
            )

        if not whole or round(period) > self.PERIOD_TABLE_MAX:
            return shaped(k)
        if self._table is None:
            self._table = shaped(np.arange(int(round(period))))
        return self._table[k]

    _table = None  # the shaped input over one period, when tabulated

    def block(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(r_x, r_y, raw x waveform, desired d_x in m) of samples start .. start + n - 1."""
        spec, cfg = self.spec, self.cfg
        t = np.arange(start, start + n) / cfg.rate_hz
        if self.excitation is not None:
            rx, ry = self.excitation.block(start, n)
            return rx, ry, rx, np.zeros(n)
        raw = self.wave(t, spec.amplitude, spec.frequency_hz)
        rx = raw if spec.feedforward == "none" else self._shaped(start, n)
        ry = ramp(t, spec.y_amplitude, self.frame_s)
        return rx, ry, raw, self.dc * raw * UM


def make_references(
    cfg: InstrumentConfig, spec: ScanSpec, path: PathModel | None = None
) -> References:
    """The whole reference of ``spec`` (``path``: as :class:`ReferenceGenerator` takes it)."""
    n = int(round(spec.duration_s * cfg.rate_hz))
    gen = ReferenceGenerator(cfg, spec, path)
    rx, ry, raw, desired = gen.block(0, n)
    return References(np.arange(n) / cfg.rate_hz, np.column_stack([rx, ry]), raw, desired, gen.dc)
