"""Rate-independent hysteresis of the voltage-driven tube: a Prandtl-Ishlinskii (PI) model in the electrical domain.

Section VI: hysteresis shows when the tube is driven with large voltages, and a charge
source removes most of it. We model it, as in the electromechanical model of Goldfarb and
Celanovic, as a voltage across a hysteretic element in series with the tube's
capacitance: the linear dynamics of Table I see

    v_eff = v + H[v],   H[v](t) = sum_j w_j P_{r_j}[v](t)

where ``P_r`` is the play (backlash) operator of threshold ``r`` (V). Why PI:

* rate-independent, as asked, and exact per sample: one max/min per operator;
* purely linear below the smallest threshold (the play output stays at 0), which gives
  the paper's observation that 30 V shows no hysteresis and 32 V does (Figs. 6-17 vs 18);
* negative weights at higher thresholds bring the incremental gain back to 1 at large
  amplitude, so the loop does not make the tube ever more sensitive;
* it has a closed-form inverse (a PI model again), ready for compensation work.

Loop-width metric (:func:`loop_width_pct`): the largest gap between the rising and the
falling branch of displacement against input, in % of the peak-to-peak displacement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import ConfigError


@dataclass
class PlayHysteresis:
    """H[v] = sum_j w_j P_{r_j}[v]; thresholds in V, dimensionless weights. State: the play outputs."""

    thresholds_V: tuple[float, ...]
    weights: tuple[float, ...]

    def __post_init__(self):
        if len(self.thresholds_V) != len(self.weights):
            raise ConfigError("hysteresis.weights", f"{len(self.weights)} weights for {len(self.thresholds_V)} "
                              "thresholds", "one weight per threshold")
        for r in self.thresholds_V:
            if not (math.isfinite(r) and r > 0):
                raise ConfigError("hysteresis.thresholds_V", f"threshold {r}", "finite numbers > 0 V")
        for w in self.weights:
            if not math.isfinite(w):
                raise ConfigError("hysteresis.weights", f"weight {w}", "finite numbers")
        self._r = [float(r) for r in self.thresholds_V]
        self._w = [float(w) for w in self.weights]
        self.reset()

    def reset(self) -> None:
        self._p = [0.0] * len(self._r)

    def step(self, v: float) -> float:
        """H[v] for the next sample of the input v (V); updates the play states."""
        h = 0.0
        p = self._p
        for j, r in enumerate(self._r):
            pj = p[j]
            lo = v - r
            if pj < lo:
                pj = lo
            else:
                hi = v + r
                if pj > hi:
                    pj = hi
            p[j] = pj
            h += self._w[j] * pj
        return h

    def run(self, v: np.ndarray) -> np.ndarray:
        """H[v] over a whole input array (same result as repeated :meth:`step`)."""
        out = np.empty(len(v))
        step = self.step
        for k, x in enumerate(np.asarray(v, float).tolist()):
            out[k] = step(x)
        return out

    def state(self) -> list[float]:
        return list(self._p)


def loop_width_pct(u: np.ndarray, d: np.ndarray, grid_points: int = 400) -> float:
    """Largest gap between the rising and falling branches of d(u), % of the peak-to-peak of d.

    ``u`` is the input over whole periods (monotone pieces up and down), ``d`` the displacement.
    The branches are interpolated on a common grid spanning the central 96 % of the input range,
    so the turning points (where both branches meet) do not count.
    """
    u = np.asarray(u, float)
    d = np.asarray(d, float)
    du = np.gradient(u)
    rise, fall = du > 0, du < 0
    if rise.sum() < 4 or fall.sum() < 4:
        return 0.0
    lo, hi = u.min(), u.max()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    grid = np.linspace(mid - 0.96 * half, mid + 0.96 * half, grid_points)
    ir, jf = np.argsort(u[rise]), np.argsort(u[fall])
    d_rise = np.interp(grid, u[rise][ir], d[rise][ir])
    d_fall = np.interp(grid, u[fall][jf], d[fall][jf])
    span = d.max() - d.min()
    return float(100.0 * np.max(np.abs(d_rise - d_fall)) / span) if span > 0 else 0.0


def hysteresis_from_params(params, prefix: str = "hysteresis.") -> PlayHysteresis | None:
    """The PI model of a parameter map, or None when ``hysteresis.enabled`` is false."""
    if not params.get(prefix + "enabled", False):
        return None
    th = params.get(prefix + "thresholds_V")
    w = params.get(prefix + "weights")
    for name, val in ((prefix + "thresholds_V", th), (prefix + "weights", w)):
        if not isinstance(val, Sequence) or isinstance(val, str) or not val:
            raise ConfigError(name, f"{val!r}", "a non-empty list of numbers")
        for x in val:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ConfigError(name, f"element {x!r} is not a number", "a non-empty list of numbers")
    return PlayHysteresis(tuple(float(x) for x in th), tuple(float(x) for x in w))
