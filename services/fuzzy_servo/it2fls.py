"""Interval type-2 fuzzy logic system of paper 002, section IV.B.1 (eq. 10-14).

Plain numpy, no bus. The hot path (:meth:`IT2FLS.infer`) is a fixed sequence of
vectorised numpy operations whatever the number of rules or outputs: there is
no per-rule Python loop.

* **Antecedents** (eq. 10-11): Gaussian primary membership functions with an
  uncertain mean ``m in [m1, m2]`` and a fixed ``sigma``. The upper bound is 1
  between the two means and the nearer Gaussian outside; the lower bound is the
  Gaussian of the *farther* mean, i.e. ``min(g(m1), g(m2))`` (eq. 11 switches at
  the midpoint ``(m1 + m2) / 2``, which is the same thing).
* **Firing intervals** (eq. 12): algebraic product t-norm of the lower bounds
  and of the upper bounds over the antecedents of a rule.
* **Type reduction** (eq. 13): Karnik-Mendel centre of sets with singleton
  consequents ``a_i``. ``u_L`` is the smallest weighted average reachable with
  weights in ``[f_i, f̄_i]``: rules sorted by ``a_i`` ascending take the upper
  firing up to the left switch point ``L`` and the lower firing after it;
  ``u_R`` is the largest: lower firing up to ``R``, upper after.
* **Output** (eq. 14): ``u = (u_L + u_R) / 2``.

How the switch points are found: KM's iterations converge to the switch point
that minimises (``L``) or maximises (``R``) the eq. 13 quotient over all
``mr + 1`` possible switch positions (Mendel & Liu, IEEE TFS 2007). With the
consequent order fixed by the rule set (it is sorted once, when the rules are
set), every candidate quotient comes from four cumulative sums, so the exact
optimum is an ``argmin``/``argmax`` over ``mr + 1`` values — no iteration, no
convergence tolerance, no rounding of the switch point. :func:`km_iterative`
is the textbook iteration, kept as a second, independent implementation the
tests hold this one to; both are checked against a brute force over every
vertex of the firing box.

Interpretations where the paper is vague:

* eq. 13 indexes switch points from 1 to ``mr``; we also allow 0 (every rule
  at its lower firing for ``u_L``) and ``mr`` (every rule at its upper firing):
  both are feasible weightings and KM can end there.
* A rule whose lower firing underflows to 0 is fine; if every upper firing is 0
  (the input is outside every set) there is no defined output: ``infer`` returns
  0 for that output (neutral) and flags it in ``InferenceResult.defined``.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

__all__ = [
    "gaussian", "it2_gaussian_bounds", "firing_intervals", "km_type_reduce", "km_iterative",
    "km_brute_force", "IT2FLS", "InferenceResult", "grid_rule_indices",
]


def gaussian(x: np.ndarray | float, mean: np.ndarray | float, sigma: np.ndarray | float) -> np.ndarray:
    """Eq. 10: the type-1 Gaussian primary membership ``exp(-((x - m) / sigma)^2 / 2)``."""
    d = (np.asarray(x, float) - mean) / sigma
    return np.exp(-0.5 * d * d)


def it2_gaussian_bounds(x: np.ndarray | float, m1: np.ndarray | float, m2: np.ndarray | float,
                        sigma: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 11: (lower, upper) membership of ``x`` in a Gaussian set with uncertain
    mean ``[m1, m2]`` (``m1 <= m2``) and fixed ``sigma``. Broadcasts.

    Upper: distance from ``x`` to the interval ``[m1, m2]`` (0 inside it, so 1);
    lower: distance to the farther mean, which is ``m2`` left of the midpoint and
    ``m1`` right of it, exactly as eq. 11 writes it.
    """
    x = np.asarray(x, float)
    d_upper = (x - np.clip(x, m1, m2)) / sigma
    d1 = (x - m1) / sigma
    d2 = (x - m2) / sigma
    d_lower_sq = np.maximum(d1 * d1, d2 * d2)
    return np.exp(-0.5 * d_lower_sq), np.exp(-0.5 * d_upper * d_upper)


def firing_intervals(lower: np.ndarray, upper: np.ndarray, rule_mf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 12: product t-norm. ``lower``/``upper`` are the memberships of every
    antecedent set (flat, one per set); ``rule_mf[i, j]`` is the set index of
    rule ``i``'s ``j``-th antecedent. Returns (f_lower, f_upper), one per rule."""
    return lower[rule_mf].prod(axis=1), upper[rule_mf].prod(axis=1)


def _switch_candidates(f_lower: np.ndarray, f_upper: np.ndarray, a_sorted: np.ndarray):
    """Numerators and denominators of eq. 13 for every switch point k = 0..mr.

    Shapes: ``f_*`` and ``a_sorted`` are (D, mr), rules in ascending order of
    ``a`` per output. Returns ``(num_L, den_L, num_R, den_R)`` each (D, mr + 1),
    where candidate ``k`` gives the first ``k`` rules the upper (for ``u_L``) or
    lower (for ``u_R``) firing."""
    stacked = np.stack((f_upper * a_sorted, f_lower * a_sorted, f_upper, f_lower))  # (4, D, mr)
    cum = np.zeros(stacked.shape[:2] + (stacked.shape[2] + 1,))
    np.cumsum(stacked, axis=2, out=cum[:, :, 1:])
    tot = cum[:, :, -1:]
    rest = tot - cum  # sums over i >= k
    cu_a, cl_a, cu, cl = cum
    ru_a, rl_a, ru, rl = rest
    return cu_a + rl_a, cu + rl, cl_a + ru_a, cl + ru


def km_type_reduce(f_lower: np.ndarray, f_upper: np.ndarray, a_sorted: np.ndarray):
    """Exact KM type reduction (eq. 13) for D outputs at once.

    ``f_lower``, ``f_upper``, ``a_sorted``: (D, mr) arrays, each row's rules in
    ascending order of that output's consequent. Returns
    ``(u_L, u_R, L, R, defined)``: the interval ends (D,), the switch points
    (D,: how many of the sorted rules take their upper firing in ``u_L``, their
    lower firing in ``u_R``) and whether the output is defined (some upper firing
    is positive). Undefined outputs have ``u_L = u_R = 0``.
    """
    num_l, den_l, num_r, den_r = _switch_candidates(f_lower, f_upper, a_sorted)
    with np.errstate(divide="ignore", invalid="ignore"):
        q_l = np.where(den_l > 0.0, num_l / den_l, np.inf)
        q_r = np.where(den_r > 0.0, num_r / den_r, -np.inf)
    switch_l = np.argmin(q_l, axis=1)
    switch_r = np.argmax(q_r, axis=1)
    rows = np.arange(q_l.shape[0])
    u_l = q_l[rows, switch_l]
    u_r = q_r[rows, switch_r]
    defined = np.isfinite(u_l) & np.isfinite(u_r)
    u_l = np.where(defined, u_l, 0.0)
    u_r = np.where(defined, u_r, 0.0)
    return u_l, u_r, switch_l, switch_r, defined


def km_iterative(f_lower: np.ndarray, f_upper: np.ndarray, a: np.ndarray, max_iter: int = 100) -> tuple[float, float]:
    """The textbook Karnik-Mendel iteration for one output (reference implementation).

    ``a`` need not be sorted. Start from the mean firing, locate the switch point
    ``k`` with ``a_k <= y <= a_{k+1}``, recompute ``y`` with upper weights left of
    it (``u_L``) or right of it (``u_R``); stop when the switch point repeats.
    """
    order = np.argsort(a, kind="stable")
    a, fl, fu = np.asarray(a, float)[order], np.asarray(f_lower, float)[order], np.asarray(f_upper, float)[order]
    if not np.any(fu > 0):
        return 0.0, 0.0
    n = len(a)
    idx = np.arange(n)
    out = []
    for left in (True, False):
        theta = 0.5 * (fl + fu)
        y = float(np.dot(a, theta) / theta.sum())
        k_prev = -1
        for _ in range(max_iter):
            k = int(np.searchsorted(a, y, side="right"))  # rules 0..k-1 have a_i <= y
            if left:
                theta = np.where(idx < k, fu, fl)
            else:
                theta = np.where(idx < k, fl, fu)
            den = theta.sum()
            y_new = float(np.dot(a, theta) / den) if den > 0 else y
            if k == k_prev:
                y = y_new
                break
            k_prev, y = k, y_new
        out.append(y)
    return out[0], out[1]


def km_brute_force(f_lower: np.ndarray, f_upper: np.ndarray, a: np.ndarray) -> tuple[float, float]:
    """Independent reference: min and max of ``sum(theta a) / sum(theta)`` over
    every vertex ``theta_i in {f_i, f̄_i}`` of the firing box (the extremes of a
    linear-fractional function over a box lie on vertices). Exponential: tests only."""
    fl, fu, a = (np.asarray(v, float) for v in (f_lower, f_upper, a))
    n = len(a)
    choices = np.array(list(product((0, 1), repeat=n)), dtype=bool)  # (2^n, n)
    theta = np.where(choices, fu, fl)
    den = theta.sum(axis=1)
    ok = den > 0
    if not ok.any():
        return 0.0, 0.0
    y = (theta[ok] @ a) / den[ok]
    return float(y.min()), float(y.max())


def grid_rule_indices(sets_per_input: list[int]) -> np.ndarray:
    """Antecedent set indices (into the flat list of sets) of the full grid rule
    base: one rule per combination of one set of each input, last input fastest."""
    offsets = np.concatenate(([0], np.cumsum(sets_per_input)[:-1]))
    combos = np.array(list(product(*[range(n) for n in sets_per_input])), dtype=np.intp)
    return combos + offsets


@dataclass
class InferenceResult:
    """Everything one inference produced (kept for learning and for the console)."""

    output: np.ndarray        # (D,) eq. 14
    u_left: np.ndarray        # (D,) eq. 13 u_L
    u_right: np.ndarray       # (D,) eq. 13 u_R
    switch_left: np.ndarray | None   # (D,) L, in the output's sorted rule order (None unless asked)
    switch_right: np.ndarray | None  # (D,) R
    f_lower: np.ndarray       # (mr,) eq. 12
    f_upper: np.ndarray       # (mr,)
    defined: np.ndarray       # (D,) bool


class IT2FLS:
    """A multi-input, multi-output IT2 FLS with a full-grid rule base.

    ``centers[j]``: the centre of each set of input ``j``; ``spreads[j]``: the width
    ``m2 - m1`` of its uncertain mean (``m1, m2 = c -/+ spread / 2``);
    ``sigmas[j]``: its fixed standard deviation. ``consequents``: (mr, D), the
    singleton action of each rule for each output (``mr = prod(len(centers[j]))``).
    ``universe[j] = (lo, hi)``: the range of input ``j``; inputs are clipped to it
    (a pixel error cannot leave the image, a normalised range cue is bounded).

    Each output's rule order (ascending consequent) is sorted once in
    :meth:`set_consequents`, not on every step: it only changes when the rules do.

    Hot path: eq. 13 evaluated at every switch point by one matrix product.
    Writing ``r_d(i)`` for rule ``i``'s rank in output ``d``'s ascending order,
    ``num_L[d, k] = Σ_i f̄_i a_id [r_d(i) < k] + Σ_i f_i a_id [r_d(i) >= k]`` and
    likewise for ``den_L`` (without ``a``), ``num_R`` and ``den_R`` (lower and
    upper swapped). Each is linear in the firing vector ``[f, f̄]``, so one
    constant matrix ``G`` (built in :meth:`set_consequents`, size
    ``2 mr x 4 D (mr + 1)``) gives all of them: ``[f, f̄] @ G``. ``u_L`` is then
    the minimum of ``num_L / den_L`` over ``k`` and ``u_R`` the maximum of
    ``num_R / den_R`` (stored negated so one ``min`` finds both). Cost is
    quadratic in ``mr``; for the 25..100-rule bases used here that is a few
    microseconds, and :func:`km_type_reduce` (cumulative sums) serves larger ones.
    The constructor checks that no lower membership can underflow to 0 inside
    the universe, so every denominator is positive and no division is guarded.
    Instances keep scratch buffers: one instance per thread.
    """

    MAX_RULES = 400

    def __init__(self, centers: list[list[float]], spreads: list[list[float]], sigmas: list[list[float]],
                 consequents: np.ndarray, universe: list[tuple[float, float]] | None = None) -> None:
        if not (len(centers) == len(spreads) == len(sigmas)) or not centers:
            raise ValueError("centers, spreads and sigmas need one list per input")
        self.n_inputs = len(centers)
        self.sets_per_input = [len(c) for c in centers]
        for j, (c, s, g) in enumerate(zip(centers, spreads, sigmas)):
            if not (len(c) == len(s) == len(g)) or not c:
                raise ValueError(f"input {j}: centers, spreads and sigmas must have the same non-zero length")
        c = np.concatenate([np.asarray(v, float) for v in centers])
        s = np.concatenate([np.asarray(v, float) for v in spreads])
        g = np.concatenate([np.asarray(v, float) for v in sigmas])
        if np.any(s < 0) or np.any(g <= 0) or not np.all(np.isfinite(np.concatenate((c, s, g)))):
            raise ValueError("spreads must be >= 0 and sigmas > 0, all finite")
        universe = universe or [(-1.0, 1.0)] * self.n_inputs
        if len(universe) != self.n_inputs or any(not lo < hi for lo, hi in universe):
            raise ValueError("universe needs one (lo, hi) with lo < hi per input")
        self.universe = np.array(universe, dtype=float)
        self.m1 = c - 0.5 * s
        self.m2 = c + 0.5 * s
        self.sigma = g
        self.set_input = np.repeat(np.arange(self.n_inputs), self.sets_per_input)
        lo, hi = self.universe[self.set_input, 0], self.universe[self.set_input, 1]
        worst_sq = np.maximum(((hi - self.m1) / g) ** 2, ((self.m2 - lo) / g) ** 2)
        worst_per_input = np.array([worst_sq[self.set_input == j].max() for j in range(self.n_inputs)])
        if 0.5 * worst_per_input.sum() > 700.0:  # exp(-700) ~ 1e-304, still a normal double
            raise ValueError("a lower firing could underflow to 0 inside the universe: sigmas too small "
                             "for the input ranges")
        self.rule_mf = grid_rule_indices(self.sets_per_input)
        self.n_rules = len(self.rule_mf)
        if self.n_rules > self.MAX_RULES:
            raise ValueError(f"{self.n_rules} rules: the one-matmul KM is meant for at most {self.MAX_RULES}")
        self._rule_cols = [np.ascontiguousarray(self.rule_mf[:, j]) for j in range(self.n_inputs)]
        # W = x * scale - offset gives, per set, row 0 = (x - m1)/sigma and row 1 = (m2 - x)/sigma.
        self._scale = np.stack((1.0 / g, -1.0 / g))
        self._offset = np.stack((self.m1 / g, -self.m2 / g))
        self._lo, self._hi = self.universe[:, 0].copy(), self.universe[:, 1].copy()
        self.set_consequents(consequents)

    def set_consequents(self, consequents: np.ndarray) -> None:
        a = np.array(consequents, dtype=float)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[0] != self.n_rules or not np.all(np.isfinite(a)):
            raise ValueError(f"consequents must be finite, shape ({self.n_rules}, outputs); got {a.shape}")
        self.consequents = a
        mr, d = a.shape
        self.n_outputs = d
        self.order = np.argsort(a.T, axis=1, kind="stable")           # (D, mr)
        self.a_sorted = np.take_along_axis(a.T, self.order, axis=1)   # (D, mr)
        rank = np.empty_like(self.order)
        np.put_along_axis(rank, self.order, np.arange(mr)[None, :].repeat(d, 0), axis=1)  # rank[d, i]
        k = np.arange(mr + 1)
        before = (rank.T[:, :, None] < k[None, None, :]).astype(float)  # (mr, D, mr+1): [r_d(i) < k]
        after = 1.0 - before
        aw = a[:, :, None]
        # rows 0..mr-1 multiply the lower firing, rows mr..2mr-1 the upper firing;
        # column blocks: num_L, -num_R, den_L, den_R  (R negated so one min finds both)
        g_lower = np.concatenate((aw * after, -aw * before, after, before), axis=1)
        g_upper = np.concatenate((aw * before, -aw * after, before, after), axis=1)
        self._G = np.ascontiguousarray(np.concatenate((g_lower, g_upper), axis=0).reshape(2 * mr, -1))
        self._defined = np.ones(d, dtype=bool)
        self._defined.setflags(write=False)

    def clip(self, x: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(np.asarray(x, float), self._lo), self._hi)

    def _exponents(self, x: np.ndarray) -> np.ndarray:
        """Squared standardised distances (2, sets): row 0 for the lower bound
        (to the farther mean), row 1 for the upper bound (to the interval)."""
        w = x[self.set_input] * self._scale
        w -= self._offset
        e = np.empty_like(w)
        np.maximum(w[0], w[1], out=e[0])
        np.square(e[0], out=e[0])
        np.minimum(w, 0.0, out=w)   # at most one of the two rows is negative
        np.square(w, out=w)
        np.add(w[0], w[1], out=e[1])
        return e

    def memberships(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 11 for every set of every input: (lower, upper), flat."""
        mu = np.exp(-0.5 * self._exponents(self.clip(x)))
        return mu[0], mu[1]

    def _firing(self, x: np.ndarray) -> np.ndarray:
        # Product t-norm of Gaussians = exp of the summed exponents: one exp per rule.
        e = self._exponents(x)
        cols = self._rule_cols
        s = e[:, cols[0]]
        for col in cols[1:]:  # a loop over inputs (2 or 3), not over rules
            s += e[:, col]
        s *= -0.5
        return np.exp(s, out=s)  # (2, mr): row 0 lower, row 1 upper

    def firing(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 12: (f_lower, f_upper) of every rule."""
        f = self._firing(self.clip(x))
        return f[0], f[1]

    def infer(self, x: np.ndarray, switch_points: bool = False) -> InferenceResult:
        """One step: fuzzification (eq. 11), firing (eq. 12), KM (eq. 13), output (eq. 14).
        ``switch_points=True`` also reports L and R (one more argmin)."""
        f = self._firing(self.clip(x))
        d, k = self.n_outputs, self.n_rules + 1
        nd = (f.reshape(-1) @ self._G).reshape(2, 2 * d, k)
        q = nd[0] / nd[1]              # rows 0..D-1: u_L(k); rows D..2D-1: -u_R(k)
        if switch_points:
            switch = np.argmin(q, axis=1)
            best = q[np.arange(2 * d), switch]
            sw_l, sw_r = switch[:d], switch[d:]
        else:
            best = q.min(axis=1)
            sw_l = sw_r = None
        u_l, u_r = best[:d], -best[d:]
        return InferenceResult(0.5 * (u_l + u_r), u_l, u_r, sw_l, sw_r, f[0], f[1], self._defined)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.infer(x).output
