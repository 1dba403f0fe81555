"""Rate-independent hysteresis of the voltage-driven tube, in the electrical domain: a Preisach
model (the package's default) or a Prandtl-Ishlinskii (PI) model.

Section VI: hysteresis shows when the tube is driven with large voltages, and a charge
source removes most of it. It is modelled, as in the electromechanical model of Goldfarb and
Celanovic, as a voltage across a hysteretic element in series with the tube's
capacitance: the linear dynamics of Table I see

    v_eff = v + H[v]

Both models are rate-independent (the loop of a quasi-static drive), exact per sample, and exactly
linear (H == 0) while |v| stays below a threshold from the start, which gives the paper's
observation that 30 V shows no hysteresis and 32 V does (Figs. 6-17 vs 18).

Preisach (``form: preisach``, :class:`PreisachHysteresis`). ``H = mu(relays up) - mu(relays up at
the start)``, the relays ``(alpha, beta)`` switching up at alpha and down at beta, with a
nonnegative density on two mirror strips: relays that switch up at alpha in ``(v0, v1]`` (37-42 V)
and down anywhere in ``[-alpha, alpha]``, the wide ones (low beta) weighing more (the profile ``(1 -
beta / v1)^lens``), and their mirror images ``(-beta, -alpha)``. The start is the demagnetized
state: nothing switches while ``|v| <= v0``. On a loop of amplitude A (v0 < A) the relays switch up
over the last ``A - v0`` of each sweep and back down all along the other: each flank bends all the
way (the slope of the falling branch grows towards the bottom), the loop opens widest in the middle,
like a lens (Fig. 18), with rounded tips. The gap between the branches is the density's mass in a
rectangle of the Preisach plane, so it is never negative: the rising branch stays below the falling
one at any amplitude, the incremental gain never drops below 1, and |H| never exceeds the mass of
one strip. The output comes from the memory sequence of dominant extrema (the wiping-out property)
and the closed-form Everett function (polynomials of the density); each turning point is stored with
H at it, so a sample costs O(1) plus the extrema it wipes out.

PI (``form: bump`` or ``list``, :class:`PlayHysteresis`): ``H[v](t) = sum_j w_j P_{r_j}[v](t)``,
``P_r`` the play (backlash) operator of threshold ``r`` (V). Linear below the smallest threshold
(the play output stays at 0); many operators with weights from a smooth density
(:func:`bump_operators`) give loops with rounded tips and no corner; it has a closed-form inverse (a
PI model again).

The PI loop's shape. On the first loading from rest the incremental gain is ``dv_eff/dv = 1 +
W(v)``, with ``W(r) = sum_{r_j < r} w_j`` the cumulative weight; on a branch that starts at a
turning point v_t it is ``1 + W(|v - v_t| / 2)``. The bump density makes W a half sine over
[threshold_min_V, threshold_max_V] and 0 outside: the slope of every branch is continuous. As with
any PI model that is exactly linear below r_0, a loop of amplitude A only bends in the last ``2 (A -
r_0)`` of each sweep; the flanks between are parallel straight lines (the Preisach model's are not).
Above an amplitude of ``2 threshold_max_V`` every operator saturates and the gap between the
branches, ``2 sum_j w_j r_j``, is negative: the rising branch runs above the falling one.

PI per-sample cost (:meth:`PlayHysteresis.step`): with the thresholds sorted, the operators that
move on a monotone input step are a contiguous run from the smallest threshold (the play outputs of
a PI model started at rest satisfy ``|p_j+1 - p_j| <= r_j+1 - r_j``). The state is kept as the
memory curve: the run attached to the input (``p_j = v -+ r_j``) and a stack of frozen segments
(``p_j = e + s r_j``, s in {-1, 0, +1}, e a past turning point, or 0 at rest), whose sums over the
weights come from prefix sums. A sample costs O(1) plus a bisection in the segment being entered
plus the segments wiped out (each was made once), whatever the number of operators.

Both classes give ``linear_below_V`` (the smallest input amplitude at which H can become nonzero),
``fresh()`` (a model of the same parameters at rest) and ``h_bound_V(amplitude_V)`` (a bound of |H|
for any input within +-amplitude_V).

Loop-width metric (:func:`loop_width_pct`): the largest gap between the rising and the
falling branch of displacement against input, in % of the peak-to-peak displacement.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from piezo_scanner.core.errors import ConfigError

FORMS = ("preisach", "bump", "list")
OPERATORS_RANGE = (2, 500)
PREISACH_GAIN_RANGE = (0.0, 100.0)
LENS_RANGE = (0, 8)


class _Stepped:
    """What both models give beyond ``step``: a whole array at once."""

    def run(self, v: np.ndarray) -> np.ndarray:
        """H[v] over a whole input array (same result as repeated :meth:`step`)."""
        out = np.empty(len(v))
        step = self.step
        for k, x in enumerate(np.asarray(v, float).tolist()):
            out[k] = step(x)
        return out


@dataclass
class PlayHysteresis(_Stepped):
    """H[v] = sum_j w_j P_{r_j}[v]; thresholds in V, dimensionless weights. State: the play outputs.

    The result equals the plain play-operator update ``p_j <- min(max(p_j, v - r_j), v + r_j)``,
    ``H = sum_j w_j p_j``, to round-off (see the module docstring for how it is computed).
    """

    thresholds_V: tuple[float, ...]
    weights: tuple[float, ...]

    @property
    def linear_below_V(self) -> float:
        """The smallest input amplitude at which H can become nonzero, V: the smallest threshold."""
        return min(self.thresholds_V)

    def fresh(self) -> "PlayHysteresis":
        """A model of the same operators, at rest."""
        return PlayHysteresis(self.thresholds_V, self.weights)

    def h_bound_V(self, amplitude_V: float) -> float:
        """A bound of |H| for any input within +-amplitude_V: sum_j |w_j| (amplitude_V + r_j)."""
        return sum(abs(w) * (amplitude_V + r) for w, r in zip(self.weights, self.thresholds_V))

    def __post_init__(self):
        if len(self.thresholds_V) != len(self.weights):
            raise ConfigError(
                "hysteresis.weights",
                f"{len(self.weights)} weights for {len(self.thresholds_V)} thresholds",
                "one weight per threshold",
            )
        if not self.thresholds_V:
            raise ConfigError("hysteresis.thresholds_V", "no threshold", "at least one threshold")
        for r in self.thresholds_V:
            if not (math.isfinite(r) and r > 0):
                raise ConfigError(
                    "hysteresis.thresholds_V", f"threshold {r}", "finite numbers > 0 V"
                )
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
        # +1: the last move was up (attached run p_j = v - r_j); -1: down (p_j = v + r_j)
        self._dir = 1
        self._m = 0  # operators 0 .. m-1 are attached to the input
        # frozen segments, the one next to the attached run last: (end index, e, s, H of the
        # segments below it); segment k holds p_j = e + s r_j for j from the end of segment k+1 (or
        # m) up to its own end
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
                # parallel to the attached run: wiped out as a whole once the input passes its
                # turning point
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
        order = sorted(
            range(len(self.thresholds_V)),
            key=lambda j: (float(self.thresholds_V[j]), float(self.weights[j])),
        )
        out = [0.0] * len(p)
        for pos, j in enumerate(order):
            out[j] = p[pos]
        return out


def _poly_mul(p: list[float], q: list[float]) -> list[float]:
    out = [0.0] * (len(p) + len(q) - 1)
    for i, a in enumerate(p):
        for j, b in enumerate(q):
            out[i + j] += a * b
    return out


def _poly_pow(p: list[float], n: int) -> list[float]:
    out = [1.0]
    for _ in range(n):
        out = _poly_mul(out, p)
    return out


class PreisachHysteresis(_Stepped):
    """H[v] of a Preisach model with a continuous, nonnegative density of relays; voltages and H in
    V.

    A relay ``(alpha, beta)``, ``alpha >= beta``, switches up when the input reaches alpha and down
    when it falls to beta. The density lives on two strips, mirror images under ``(alpha, beta) ->
    (-beta, -alpha)``:

    * ``alpha`` in ``(v0, v1]``, ``beta`` in ``[-alpha, alpha]``: ``mu(alpha, beta) = s(alpha) K (1
      - beta / v1)^k``, with ``s(alpha) = 4 g x (1 - x)``, ``x = (alpha - v0) / (v1 - v0)`` (the
      switch-up density, peak g), ``k = lens`` and ``K = (k + 1) / (v1 2^(k + 1))`` (the profile
      integrates to 1 over ``[-v1, v1]``); these relays start down;
    * their mirror images, which start up.

    That start is the AC-demagnetized state (the boundary between the relays up and down is the line
    ``alpha = -beta``), and ``H = mu(relays up) - mu(relays up at the start)``. While ``|v| <= v0``
    no relay of the density switches: H is 0 exactly. The output is the standard Preisach formula
    over the memory sequence of dominant extrema (wiping-out property) with the closed-form Everett
    function :meth:`everett` (polynomials); each turning point is kept with H at it, so a sample
    costs O(1) plus the extrema it wipes out (each was stored once). ``v0, v1, g, k`` are
    ``threshold_min_V``, ``threshold_max_V``, ``gain`` and ``lens``.
    """

    def __init__(self, threshold_min_V: float, threshold_max_V: float, gain: float, lens: int):
        v0, v1, g = map(float, (threshold_min_V, threshold_max_V, gain))
        if not (math.isfinite(v0) and v0 > 0):
            raise ConfigError("hysteresis.threshold_min_V", f"{v0!r}", "a number in (0, 10000] V")
        if not (math.isfinite(v1) and v1 > v0):
            raise ConfigError(
                "hysteresis.threshold_max_V", f"{v1!r}", f"a number in ({v0:g}, 10000] V"
            )
        if not (math.isfinite(g) and g >= 0):
            raise ConfigError("hysteresis.preisach_gain", f"{g!r}", "a number in [0, 100]")
        if (
            isinstance(lens, bool)
            or not isinstance(lens, (int, float))
            or not float(lens).is_integer()
            or not LENS_RANGE[0] <= lens <= LENS_RANGE[1]
        ):
            raise ConfigError(
                "hysteresis.lens", f"{lens!r}", f"an integer in [{LENS_RANGE[0]}, {LENS_RANGE[1]}]"
            )
        k = int(lens)
        self.threshold_min_V, self.threshold_max_V, self.gain, self.lens = v0, v1, g, k
        span = v1 - v0
        self._span = span
        c = 0.5 ** (k + 1)  # K v1 / (k + 1)
        self._cw = c
        self._k1 = k + 1
        # polynomials in u = (alpha - v0) / span, of the integrands times d alpha / du = span
        s = [0.0, 4.0 * g * span, -4.0 * g * span]
        plus = _poly_pow([1.0 + v0 / v1, span / v1], k + 1)  # (1 + alpha / v1)^(k+1)
        minus = _poly_pow([1.0 - v0 / v1, -span / v1], k + 1)  # (1 - alpha / v1)^(k+1)

        def integral(p):  # coefficients of int_0^u p, highest first (for Horner)
            return tuple(reversed([0.0] + [a / (i + 1) for i, a in enumerate(p)]))

        # P0 = int s; PW = int s c (1 - alpha/v1)^(k+1); PA = int s c ((1 + alpha/v1)^(k+1) - (1 -
        # alpha/v1)^(k+1))
        self._p0 = integral(s)
        self._pw = integral([c * a for a in _poly_mul(s, minus)])
        self._pa = integral([c * (a - b) for a, b in zip(_poly_mul(s, plus), _poly_mul(s, minus))])
        self._p0pw = tuple(zip((0.0,) * (len(self._pw) - len(self._p0)) + self._p0, self._pw))
        self._total = self._poly(self._pa, v1)  # mu of one strip: the largest |H|
        self.reset()

    # --- the interface shared with PlayHysteresis
    # -----------------------------------------------------------
    def h_bound_V(self, amplitude_V: float) -> float:
        """A bound of |H| for any input: the mass of one strip of the density
        (:attr:`max_abs_H_V`)."""
        return self._total

    @property
    def linear_below_V(self) -> float:
        """The smallest input amplitude at which H can become nonzero, V (H == 0 while |v| stays
        below it)."""
        return self.threshold_min_V

    @property
    def max_abs_H_V(self) -> float:
        """The largest |H| any input can give, V (the mass of one strip of the density)."""
        return self._total

    def params(self) -> tuple[float, float, float, int]:
        return self.threshold_min_V, self.threshold_max_V, self.gain, self.lens

    def fresh(self) -> "PreisachHysteresis":
        """A model of the same parameters, at rest."""
        return PreisachHysteresis(*self.params())

    def __repr__(self) -> str:
        return (
            f"PreisachHysteresis(threshold_min_V={self.threshold_min_V!r}, threshold_max_V="
            f"{self.threshold_max_V!r}, gain={self.gain!r}, lens={self.lens!r})"
        )

    def __eq__(self, other) -> bool:
        return isinstance(other, PreisachHysteresis) and self.params() == other.params()

    def __hash__(self):
        return hash(self.params())

    def __reduce__(self):
        return PreisachHysteresis, self.params()

    # --- the density and its Everett function
    # ---------------------------------------------------------------
    def density(self, alpha: float, beta: float) -> float:
        """mu(alpha, beta), 1/V (0 off the support)."""
        v0, v1, k = self.threshold_min_V, self.threshold_max_V, self.lens
        if v0 < alpha <= v1 and -alpha <= beta <= alpha:
            a, b = alpha, beta
        elif -v1 <= beta < -v0 and beta <= alpha <= -beta:
            a, b = -beta, -alpha
        else:
            return 0.0
        x = (a - v0) / (v1 - v0)
        return (
            4.0 * self.gain * x * (1.0 - x) * (k + 1) / (v1 * 2.0 ** (k + 1)) * (1.0 - b / v1) ** k
        )

    def _poly(self, coef: tuple[float, ...], alpha: float) -> float:
        u = (alpha - self.threshold_min_V) / self._span
        out = 0.0
        for c in coef:
            out = out * u + c
        return out

    def _p0w(self, alpha: float) -> tuple[float, float]:
        """(P0, PW)(alpha): int_v0^alpha s, int_v0^alpha s c (1 - a / v1)^(k+1), in one Horner
        pass."""
        u = (alpha - self.threshold_min_V) / self._span
        p0 = pw = 0.0
        for c0, cw in self._p0pw:
            p0 = p0 * u + c0
            pw = pw * u + cw
        return p0, pw

    def _e1(self, a: float, b: float) -> float:
        """mu of {b <= beta <= alpha <= a} within the first strip (a >= b)."""
        v0, v1 = self.threshold_min_V, self.threshold_max_V
        hi = a if a < v1 else v1
        lo = b if b > v0 else v0
        if hi <= lo:
            return 0.0
        m = -b
        if m < lo:
            m = lo
        elif m > hi:
            m = hi
        out = 0.0
        if m > lo:  # whole columns, beta over [-alpha, alpha]
            out = self._poly(self._pa, m)
            if lo > v0:
                out -= self._poly(self._pa, lo)
        if hi > m:  # beta over [b, alpha]: int s c ((1 - b/v1)^(k+1) - (1 - alpha/v1)^(k+1))
            p0, pw = self._p0w(hi)
            if m > v0:
                q0, qw = self._p0w(m)
                p0 -= q0
                pw -= qw
            out += self._cw * (1.0 - b / v1) ** self._k1 * p0 - pw
        return out

    def everett(self, a: float, b: float) -> float:
        """The Everett function: mu of the triangle {b <= beta <= alpha <= a} (a >= b), V."""
        v0 = self.threshold_min_V
        # the first strip needs a > v0, its mirror image -b > v0
        return (self._e1(a, b) if a > v0 else 0.0) + (self._e1(-b, -a) if b < -v0 else 0.0)

    # --- the memory sequence
    # --------------------------------------------------------------------------------
    def reset(self) -> None:
        """At rest: the demagnetized state, H = 0."""
        self._v = 0.0
        self._dir = 0
        self._T: list[
            float
        ] = []  # the turning points still in memory (dominant extrema), outermost first
        self._C: list[float] = []  # H at each of them
        self._h = 0.0

    def memory(self) -> list[float]:
        """The dominant extrema in memory, outermost first, then the last input (V)."""
        return [*self._T, self._v]

    def step(self, v: float) -> float:
        """H[v] for the next sample of the input v (V)."""
        vp = self._v
        if v == vp:
            return self._h
        d = 1 if v > vp else -1
        T, C = self._T, self._C
        if d != self._dir:
            if self._dir:
                T.append(vp)
                C.append(self._h)
            self._dir = d
        self._v = v
        # wiping-out: passing the extremum before the last turning point removes both; the outermost
        # turning point x_1 is paired with -x_1 (the line alpha = -beta of the demagnetized state)
        while T:
            prev = T[-2] if len(T) > 1 else -T[0]
            if d * (v - prev) < 0:
                break
            if len(T) > 1:
                del T[-2:], C[-2:]
            else:
                T.pop()
                C.pop()
        if T:
            x = T[-1]
            h = C[-1] + (self.everett(v, x) if d > 0 else -self.everett(x, v))
        else:  # monotone from the demagnetized state: H = E(|v|, -|v|) / 2
            a = v if v > 0 else -v
            if a <= self.threshold_min_V:
                h = 0.0
            else:
                h = self._poly(self._pa, a if a < self.threshold_max_V else self.threshold_max_V)
                if v < 0:
                    h = -h
        self._h = h
        return h


def bump_operators(
    operators: int, threshold_min_V: float, threshold_max_V: float, peak_gain: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Thresholds and weights of a smooth PI density: ``operators`` thresholds evenly spaced from
    threshold_min_V up, ``r_j = r_0 + j (r_max - r_0) / n``, and weights that make the cumulative
    weight ``W(r) = peak_gain sin(pi (r - r_0) / (r_max - r_0))`` on [r_0, r_max] (module
    docstring): ``w_j = W(r_j+1) - W(r_j)``, positive below the middle, negative above, summing to
    0.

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


def _number(
    params, name: str, low: float, high: float, integer: bool = False, unit: str = ""
) -> float:
    val = params.get(name)
    kind = "an integer" if integer else "a number"
    rng = f"{kind} in [{low:g}, {high:g}]" + (f" {unit}" if unit else "")
    if val is None:
        raise ConfigError(name, "missing", rng)
    if (
        isinstance(val, bool)
        or not isinstance(val, (int, float))
        or (integer and not float(val).is_integer())
    ):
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


def hysteresis_from_params(
    params, prefix: str = "hysteresis."
) -> PlayHysteresis | PreisachHysteresis | None:
    """The hysteresis model of a parameter map, or None when ``hysteresis.enabled`` is false.

    ``hysteresis.form``: ``preisach`` (:class:`PreisachHysteresis`) from ``threshold_min_V``,
    ``threshold_max_V``, ``preisach_gain`` and ``lens``; ``bump`` (the default without ``form`` and
    without ``thresholds_V``) generates play operators from ``operators``, ``threshold_min_V``,
    ``threshold_max_V`` and ``peak_gain`` (:func:`bump_operators`); ``list`` takes ``thresholds_V``
    and ``weights`` as given (one weight per threshold)."""
    if not params.get(prefix + "enabled", False):
        return None
    form = params.get(prefix + "form", "list" if prefix + "thresholds_V" in params else "bump")
    if form not in FORMS:
        raise ConfigError(prefix + "form", f"{form!r}", " | ".join(FORMS))
    if form == "list":
        return PlayHysteresis(
            _number_list(params, prefix + "thresholds_V"), _number_list(params, prefix + "weights")
        )
    if form == "bump":
        n = _number(params, prefix + "operators", *OPERATORS_RANGE, integer=True)
    r0 = _number(params, prefix + "threshold_min_V", 0.0, 1.0e4, unit="V")
    if r0 <= 0.0:
        raise ConfigError(prefix + "threshold_min_V", f"{r0!r}", "a number in (0, 10000] V")
    r1 = _number(params, prefix + "threshold_max_V", r0, 1.0e4, unit="V")
    if r1 <= r0:
        raise ConfigError(
            prefix + "threshold_max_V",
            f"{r1!r}",
            f"a number in ({r0:g}, 10000] V (above {prefix}threshold_min_V)",
        )
    if form == "preisach":
        g = _number(params, prefix + "preisach_gain", *PREISACH_GAIN_RANGE)
        lens = _number(params, prefix + "lens", *LENS_RANGE, integer=True)
        return PreisachHysteresis(r0, r1, g, lens)
    g = _number(params, prefix + "peak_gain", 0.0, 100.0)
    return PlayHysteresis(*bump_operators(n, r0, r1, g))
