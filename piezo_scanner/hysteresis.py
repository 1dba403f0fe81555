"""Rate-independent hysteresis of the voltage-driven tube: a Prandtl-Ishlinskii (PI) model in the electrical domain.

Section VI: hysteresis shows when the tube is driven with large voltages, and a charge
source removes most of it. It is modelled, as in the electromechanical model of Goldfarb and
Celanovic, as a voltage across a hysteretic element in series with the tube's
capacitance: the linear dynamics of Table I see

    v_eff = v + H[v],   H[v](t) = sum_j w_j P_{r_j}[v](t)

where ``P_r`` is the play (backlash) operator of threshold ``r`` (V). Why PI:

* rate-independent (the loop of a quasi-static drive), and exact per sample;
* purely linear below the smallest threshold (the play output stays at 0), which gives
  the paper's observation that 30 V shows no hysteresis and 32 V does (Figs. 6-17 vs 18);
* many operators with weights from a smooth density (:func:`bump_operators`) give loops
  with rounded tips and no corner, as Fig. 18; the negative lobe of the density brings the
  incremental gain back to 1 at large amplitude, so the loop does not make the tube ever
  more sensitive;
* it has a closed-form inverse (a PI model again), ready for compensation work.

The loop's shape. On the first loading from rest the incremental gain is ``dv_eff/dv = 1 + W(v)``,
with ``W(r) = sum_{r_j < r} w_j`` the cumulative weight; on a branch that starts at a turning point
v_t it is ``1 + W(|v - v_t| / 2)``. The bump density makes W a half sine over
[threshold_min_V, threshold_max_V] and 0 outside: the slope of every branch is continuous. As
with any PI model that is exactly linear below r_0, a loop of amplitude A only bends in the last
``2 (A - r_0)`` of each sweep; the flanks between are parallel. Above an amplitude of
``2 threshold_max_V`` every operator saturates and the gap between the branches, ``2 sum_j w_j r_j``, is
negative: the rising branch runs above the falling one (as with the 8 operators this density replaced).

Per-sample cost (:meth:`PlayHysteresis.step`): with the thresholds sorted, the operators that move
on a monotone input step are a contiguous run from the smallest threshold (the play outputs of a
PI model started at rest satisfy ``|p_j+1 - p_j| <= r_j+1 - r_j``). The state is kept as the
memory curve: the run attached to the input (``p_j = v -+ r_j``) and a stack of frozen segments
(``p_j = e + s r_j``, s in {-1, 0, +1}, e a past turning point, or 0 at rest), whose sums over
the weights come from prefix sums. A sample costs O(1) plus a bisection in the segment being
entered plus the segments wiped out (each was made once), whatever the number of operators.

Loop-width metric (:func:`loop_width_pct`): the largest gap between the rising and the
falling branch of displacement against input, in % of the peak-to-peak displacement.
"""
from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import ConfigError

FORMS = ("bump", "list")
OPERATORS_RANGE = (2, 500)


@dataclass
class PlayHysteresis:
    """H[v] = sum_j w_j P_{r_j}[v]; thresholds in V, dimensionless weights. State: the play outputs.

    The result equals the plain play-operator update ``p_j <- min(max(p_j, v - r_j), v + r_j)``,
    ``H = sum_j w_j p_j``, to round-off (see the module docstring for how it is computed).
    """

    thresholds_V: tuple[float, ...]
    weights: tuple[float, ...]

    def __post_init__(self):
        if len(self.thresholds_V) != len(self.weights):
            raise ConfigError("hysteresis.weights", f"{len(self.weights)} weights for {len(self.thresholds_V)} "
                              "thresholds", "one weight per threshold")
        if not self.thresholds_V:
            raise ConfigError("hysteresis.thresholds_V", "no threshold", "at least one threshold")
        for r in self.thresholds_V:
            if not (math.isfinite(r) and r > 0):
                raise ConfigError("hysteresis.thresholds_V", f"threshold {r}", "finite numbers > 0 V")
        for w in self.weights:
            if not math.isfinite(w):
                raise ConfigError("hysteresis.weights", f"weight {w}", "finite numbers")
        # sorted by threshold: the moving operators are then a prefix (module docstring)
        pairs = sorted(zip(map(float, self.thresholds_V), map(float, self.weights)))
        self._r = [r for r, _ in pairs]
        self._w = [w for _, w in pairs]
        pw, pwr = [0.0], [0.0]
        for r, w in pairs:
            pw.append(pw[-1] + w)
            pwr.append(pwr[-1] + w * r)
        self._pw, self._pwr = pw, pwr  # prefix sums of w_j and of w_j r_j
        self.reset()

    def reset(self) -> None:
        """At rest: every play output 0."""
        n = len(self._r)
        self._v = 0.0  # the last input, V
        self._dir = 1  # +1: the last move was up (attached run p_j = v - r_j); -1: down (p_j = v + r_j)
        self._m = 0  # operators 0 .. m-1 are attached to the input
        # frozen segments, the one next to the attached run last: (end index, e, s, H of the segments below it);
        # segment k holds p_j = e + s r_j for j from the end of segment k+1 (or m) up to its own end
        self._stack = [(n, 0.0, 0, 0.0)]
        self._frozen = 0.0  # H of all frozen segments, for the current m
        self._h = 0.0

    def _frozen_sum(self) -> float:
        st = self._stack
        if not st:
            return 0.0
        b, e, s, below = st[-1]
        m = self._m
        return e * (self._pw[b] - self._pw[m]) + s * (self._pwr[b] - self._pwr[m]) + below

    def step(self, v: float) -> float:
        """H[v] for the next sample of the input v (V); updates the play states."""
        vp = self._v
        if v == vp:
            return self._h
        d = 1 if v > vp else -1
        st = self._stack
        m = self._m
        if d != self._dir:
            # a turning point at vp: the attached run freezes at p_j = vp - dir r_j
            if m:
                st.append((m, vp, -self._dir, self._frozen))
                m = 0
            self._dir = d
        self._v = v
        moved = False
        while st:
            b, e, s, _ = st[-1]
            x = d * (v - e)
            ds = d * s
            if ds < 0:
                # parallel to the attached run: wiped out as a whole once the input passes its turning point
                if x > 0:
                    m = b
                    st.pop()
                    moved = True
                    continue
                break
            lim = 0.5 * x if ds > 0 else x  # operator j is caught when r_j < lim
            if lim <= self._r[m]:
                break
            k = bisect_left(self._r, lim, m, b)
            m = k
            moved = True
            if k == b:
                st.pop()
                continue
            break
        if moved or self._m != m:
            self._m = m
            self._frozen = self._frozen_sum()
        h = v * self._pw[m] - d * self._pwr[m] + self._frozen
        self._h = h
        return h

    def run(self, v: np.ndarray) -> np.ndarray:
        """H[v] over a whole input array (same result as repeated :meth:`step`)."""
        out = np.empty(len(v))
        step = self.step
        for k, x in enumerate(np.asarray(v, float).tolist()):
            out[k] = step(x)
        return out

    def state(self) -> list[float]:
        """The play outputs p_j (V), in the order of the thresholds as given."""
        p = [0.0] * len(self._r)
        m, v, d = self._m, self._v, self._dir
        for j in range(m):
            p[j] = v - d * self._r[j]
        start = m
        for b, e, s, _ in reversed(self._stack):
            for j in range(start, b):
                p[j] = e + s * self._r[j]
            start = b
        order = sorted(range(len(self.thresholds_V)), key=lambda j: (float(self.thresholds_V[j]),
                                                                      float(self.weights[j])))
        out = [0.0] * len(p)
        for pos, j in enumerate(order):
            out[j] = p[pos]
        return out


def bump_operators(operators: int, threshold_min_V: float, threshold_max_V: float,
                   peak_gain: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Thresholds and weights of a smooth PI density: ``operators`` thresholds evenly spaced from
    threshold_min_V up, ``r_j = r_0 + j (r_max - r_0) / n``, and weights that make the cumulative weight
    ``W(r) = peak_gain sin(pi (r - r_0) / (r_max - r_0))`` on [r_0, r_max] (module docstring):
    ``w_j = W(r_j+1) - W(r_j)``, positive below the middle, negative above, summing to 0.

    On the first loading the incremental gain dv_eff/dv rises from 1 at r_0 to 1 + peak_gain at the
    middle of the band and is back to 1 from r_max up; its slope and the loop's have no corner."""
    n = int(operators)
    span = threshold_max_V - threshold_min_V
    W = [peak_gain * math.sin(math.pi * j / n) for j in range(n + 1)]
    W[n] = 0.0
    w = [W[j + 1] - W[j] for j in range(n)]
    w[-1] = -math.fsum(w[:-1])  # the incremental gain back to exactly 1 above r_max
    r = [threshold_min_V + span * j / n for j in range(n)]
    return tuple(r), tuple(w)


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


def _number(params, name: str, low: float, high: float, integer: bool = False, unit: str = "") -> float:
    val = params.get(name)
    kind = "an integer" if integer else "a number"
    rng = f"{kind} in [{low:g}, {high:g}]" + (f" {unit}" if unit else "")
    if val is None:
        raise ConfigError(name, "missing", rng)
    if isinstance(val, bool) or not isinstance(val, (int, float)) or (integer and not float(val).is_integer()):
        raise ConfigError(name, f"{val!r}", rng)
    if not (math.isfinite(val) and low <= val <= high):
        raise ConfigError(name, f"{val!r}", rng)
    return int(val) if integer else float(val)


def _number_list(params, name: str) -> tuple[float, ...]:
    val = params.get(name)
    if val is None:
        raise ConfigError(name, "missing", "a non-empty list of numbers")
    if not isinstance(val, Sequence) or isinstance(val, str) or not val:
        raise ConfigError(name, f"{val!r}", "a non-empty list of numbers")
    for x in val:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ConfigError(name, f"element {x!r} is not a number", "a non-empty list of numbers")
    return tuple(float(x) for x in val)


def hysteresis_from_params(params, prefix: str = "hysteresis.") -> PlayHysteresis | None:
    """The PI model of a parameter map, or None when ``hysteresis.enabled`` is false.

    ``hysteresis.form``: ``bump`` (the default without ``thresholds_V``) generates the operators from ``operators``,
    ``threshold_min_V``, ``threshold_max_V`` and ``peak_gain`` (:func:`bump_operators`); ``list``
    takes ``thresholds_V`` and ``weights`` as given (one weight per threshold)."""
    if not params.get(prefix + "enabled", False):
        return None
    form = params.get(prefix + "form", "list" if prefix + "thresholds_V" in params else "bump")
    if form not in FORMS:
        raise ConfigError(prefix + "form", f"{form!r}", " | ".join(FORMS))
    if form == "list":
        return PlayHysteresis(_number_list(params, prefix + "thresholds_V"), _number_list(params, prefix + "weights"))
    n = _number(params, prefix + "operators", *OPERATORS_RANGE, integer=True)
    r0 = _number(params, prefix + "threshold_min_V", 0.0, 1.0e4, unit="V")
    if r0 <= 0.0:
        raise ConfigError(prefix + "threshold_min_V", f"{r0!r}", "a number in (0, 10000] V")
    r1 = _number(params, prefix + "threshold_max_V", r0, 1.0e4, unit="V")
    if r1 <= r0:
        raise ConfigError(prefix + "threshold_max_V", f"{r1!r}", f"a number in ({r0:g}, 10000] V (above "
                          f"{prefix}threshold_min_V)")
    g = _number(params, prefix + "peak_gain", 0.0, 100.0)
    return PlayHysteresis(*bump_operators(n, r0, r1, g))
