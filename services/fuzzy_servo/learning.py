"""Rule learning of paper 002, section IV.B.2: improved PSO (eq. 15-16), the
sigmoid fitness (eq. 17-18) and the Q-learning refinement of rule consequents
(eq. 20-23). Plain numpy, no bus, no simulator.

Interpretations where the paper is ambiguous (each repeated where it is used):

* **Eq. 15** uses one symbol ``r(t)`` for three random factors; we draw an
  independent uniform [0, 1) number per term, per particle and per dimension (as
  in standard PSO). The personal-worst term ``c2 r (x - P_worst)`` pushes a
  particle *away* from where it did worst. Velocities are clamped to
  ``v_max_fraction`` of each dimension's range and positions to the bounds
  (the paper gives neither; unclamped PSO diverges). The paper gives no
  coefficients: ``c1 = c3 = 1.5`` (the usual values) and a small ``c2 = 0.05``
  — a larger repulsion from the personal worst keeps pushing converged
  particles apart (on a 4-D sphere, ``c2 = 0.5`` stalls 10x farther from the
  optimum than ``c2 = 0.05``).
* **Maximisation**: the paper selects "the maximum" fitness as P_best, so
  fitness is maximised. To minimise a cost, pass its negative.
* **Eq. 18** divides by ``k_u sigmoid(...) - a_i``, which is zero exactly when
  the action equals the sigmoid reference (the best case) — we take the
  magnitude of the denominator plus ``eps`` so the fitness is finite and
  largest there.
* **Eq. 20** names ``alpha`` the discount and ``gamma`` the learning rate but
  then requires ``gamma in [0, 1]`` as a discount; we use ``gamma`` as the
  discount and realise the update of ``Q`` through the rule q-values with
  learning rate ``epsilon`` (eq. 22-23), which is what the paper implements.
* **Eq. 22-23** give one q per rule; to *refine the consequents* each rule keeps
  a q per candidate consequent (its current action plus/minus steps), per DOF,
  as in fuzzy Q-learning (Glorennec & Jouffe 1997). The rule's chosen
  candidate's q is the ``q_i`` of eq. 22; ``Q*`` uses each rule's best q.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__all__ = ["ImprovedPSO", "PSOResult", "inertia", "sigmoid_action", "sigmoid_fitness", "FuzzyQLearner",
           "normalised_firing"]


def inertia(iteration: int, n_max: int, w_max: float = 0.9, w_min: float = 0.4) -> float:
    """Eq. 16: ``w = w_max - (w_max - w_min) / N_max * N_c``, falling linearly."""
    return w_max - (w_max - w_min) / max(n_max, 1) * min(iteration, n_max)


@dataclass
class PSOResult:
    best_position: np.ndarray
    best_fitness: float
    history: list[float] = field(default_factory=list)   # global best fitness after each iteration
    evaluations: int = 0


class ImprovedPSO:
    """The improved PSO of eq. 15-16: personal best, personal worst, global best,
    inertia falling linearly from ``w_max`` to ``w_min`` over ``iterations``.

    Paper defaults: population 15, dimension 4 (one per DOF: surge, sway, heave,
    yaw). Use :meth:`run` with a fitness function of a whole population, or the
    ask/tell pair (:meth:`ask`, :meth:`tell`) when evaluations are expensive.
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray, population: int = 15, iterations: int = 20,
                 w_max: float = 0.9, w_min: float = 0.4, c1: float = 1.5, c2: float = 0.05, c3: float = 1.5,
                 v_max_fraction: float = 0.25, seed: int | None = None, initial: np.ndarray | None = None) -> None:
        self.lower = np.asarray(lower, float)
        self.upper = np.asarray(upper, float)
        if self.lower.shape != self.upper.shape or self.lower.ndim != 1 or np.any(self.lower >= self.upper):
            raise ValueError("lower and upper must be 1-D of the same length with lower < upper")
        if population < 2:
            raise ValueError("population must be at least 2")
        self.dim = len(self.lower)
        self.population, self.iterations = population, iterations
        self.w_max, self.w_min, self.c1, self.c2, self.c3 = w_max, w_min, c1, c2, c3
        self.v_max = v_max_fraction * (self.upper - self.lower)
        self.rng = np.random.default_rng(seed)
        # I. Initialisation: random particles (the paper's randomly generated rules);
        # an optional known-good particle (e.g. the fixed rules) may seed the swarm.
        self.x = self.rng.uniform(self.lower, self.upper, (population, self.dim))
        if initial is not None:
            self.x[0] = np.clip(np.asarray(initial, float), self.lower, self.upper)
        self.v = self.rng.uniform(-self.v_max, self.v_max, (population, self.dim))
        self.p_best = self.x.copy()
        self.p_best_fit = np.full(population, -np.inf)
        self.p_worst = self.x.copy()
        self.p_worst_fit = np.full(population, np.inf)
        self.g_best = self.x[0].copy()
        self.g_best_fit = -np.inf
        self.iteration = 0
        self.evaluations = 0
        self.history: list[float] = []

    def ask(self) -> np.ndarray:
        """The positions to evaluate now, (population, dim)."""
        return self.x.copy()

    def tell(self, fitness: np.ndarray) -> None:
        """III. memorisation and selection, then one eq. 15 move with eq. 16 inertia."""
        fit = np.asarray(fitness, float)
        if fit.shape != (self.population,):
            raise ValueError(f"need one fitness per particle ({self.population}), got {fit.shape}")
        fit = np.where(np.isfinite(fit), fit, -np.inf)  # a failed evaluation is the worst
        self.evaluations += self.population
        better = fit > self.p_best_fit
        self.p_best[better], self.p_best_fit[better] = self.x[better], fit[better]
        worse = fit < self.p_worst_fit
        self.p_worst[worse], self.p_worst_fit[worse] = self.x[worse], fit[worse]
        k = int(np.argmax(self.p_best_fit))
        if self.p_best_fit[k] > self.g_best_fit:
            self.g_best, self.g_best_fit = self.p_best[k].copy(), float(self.p_best_fit[k])
        self.history.append(self.g_best_fit)

        w = inertia(self.iteration, self.iterations, self.w_max, self.w_min)
        r1, r2, r3 = self.rng.random((3, self.population, self.dim))
        self.v = (w * self.v + self.c1 * r1 * (self.p_best - self.x) + self.c2 * r2 * (self.x - self.p_worst)
                  + self.c3 * r3 * (self.g_best - self.x))
        np.clip(self.v, -self.v_max, self.v_max, out=self.v)
        self.x = np.clip(self.x + self.v, self.lower, self.upper)
        self.iteration += 1

    def run(self, fitness: Callable[[np.ndarray], np.ndarray], progress: bool = False) -> PSOResult:
        """Run ``iterations`` rounds; ``fitness(positions (P, dim)) -> (P,)`` (maximised)."""
        rounds = range(self.iterations)
        if progress:
            from tqdm import tqdm

            rounds = tqdm(rounds, desc="PSO", unit="iter")
        for _ in rounds:
            self.tell(fitness(self.ask()))
            if progress:
                rounds.set_postfix(best=f"{self.g_best_fit:.4g}")
        return PSOResult(self.g_best.copy(), self.g_best_fit, list(self.history), self.evaluations)


def sigmoid_action(e: np.ndarray, e_dot: np.ndarray, kp: float, kd: float) -> np.ndarray:
    """Eq. 17: ``u = 2 / (1 + exp(-kp e - kd e_dot)) - 1``, in (-1, 1): large actions
    for large deviations, small ones near the goal."""
    z = -kp * np.asarray(e, float) - kd * np.asarray(e_dot, float)
    return 2.0 / (1.0 + np.exp(np.clip(z, -500.0, 500.0))) - 1.0


def sigmoid_fitness(e: np.ndarray, e_dot: np.ndarray, actions: np.ndarray, kp: float = 3.0, kd: float = 0.5,
                    ke: float = 1.0, ku: float = 1.0, eps: float = 0.05) -> np.ndarray:
    """Eq. 18: ``FIT = sum_i | ke (|e_i| + |e_dot_i|) / (ku sigmoid(e_i, e_dot_i) - a_i) |`` over the
    m DOFs (last axis). ``eps`` is added to the denominator's magnitude (see module
    docstring): the fitness is largest when each action matches the sigmoid
    reference, and weighs the DOFs with large errors most."""
    e, e_dot, a = (np.asarray(v, float) for v in (e, e_dot, actions))
    reference = ku * sigmoid_action(e, e_dot, kp, kd)
    return np.sum(ke * (np.abs(e) + np.abs(e_dot)) / (np.abs(reference - a) + eps), axis=-1)


def normalised_firing(f_lower: np.ndarray, f_upper: np.ndarray) -> np.ndarray:
    """The rule weights of eq. 22-23: ``(f_i / sum f + f̄_i / sum f̄) / 2``."""
    lo = np.asarray(f_lower, float)
    up = np.asarray(f_upper, float)
    s_lo, s_up = lo.sum(), up.sum()
    w = np.zeros_like(up)
    if s_lo > 0:
        w += lo / s_lo
    if s_up > 0:
        w += up / s_up
    return 0.5 * w if (s_lo > 0 and s_up > 0) else w


class FuzzyQLearner:
    """Q-learning refinement of rule consequents (eq. 20-23).

    Each rule ``i`` and DOF ``d`` has candidate consequents ``base[i, d] + offsets``
    with q-values ``q[i, d, c]``. At each control step each rule uses its chosen
    candidate (greedy, or random with probability ``explore``); the global
    ``Q(pe) = sum_i phi_i q_i`` (eq. 22, ``phi`` = :func:`normalised_firing`);
    after the step, with reward ``r`` per DOF,
    ``dQ = r + gamma Q*(pe') - Q(pe)`` (eq. 21) and each chosen candidate's
    ``q_i += epsilon * dQ * phi_i`` (eq. 23: ``dq_i = dQ phi_i``).
    :meth:`consequents` returns the refined rules: each rule's best candidate.
    """

    def __init__(self, base: np.ndarray, offsets: tuple[float, ...] = (-0.1, 0.0, 0.1), gamma: float = 0.8,
                 epsilon: float = 0.2, explore: float = 0.1, seed: int | None = None) -> None:
        self.base = np.array(base, float)
        if self.base.ndim != 2:
            raise ValueError("base consequents must be (rules, outputs)")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError("gamma (the discount) must be in [0, 1]")
        self.offsets = np.asarray(offsets, float)
        if 0.0 not in self.offsets:
            raise ValueError("offsets must include 0 (the current consequent)")
        self.gamma, self.epsilon, self.explore = gamma, epsilon, explore
        self.rng = np.random.default_rng(seed)
        n_rules, n_out = self.base.shape
        self.q = np.zeros((n_rules, n_out, len(self.offsets)))
        # Ties go to the unchanged consequent: learning starts from the given rules.
        self._zero = int(np.flatnonzero(self.offsets == 0.0)[0])
        self.q[:, :, self._zero] = 1e-9
        self.updates = 0

    def greedy(self) -> np.ndarray:
        return np.argmax(self.q, axis=2)

    def choose(self) -> np.ndarray:
        """Candidate index per (rule, DOF) for this step (greedy with exploration)."""
        choice = self.greedy()
        if self.explore > 0:
            mask = self.rng.random(choice.shape) < self.explore
            choice = np.where(mask, self.rng.integers(0, len(self.offsets), choice.shape), choice)
        return choice

    def candidate_consequents(self, choice: np.ndarray) -> np.ndarray:
        return np.clip(self.base + self.offsets[choice], -1.0, 1.0)

    def consequents(self) -> np.ndarray:
        """The refined rule base: every rule's best candidate."""
        return self.candidate_consequents(self.greedy())

    def q_value(self, phi: np.ndarray, choice: np.ndarray) -> np.ndarray:
        """Eq. 22 with the chosen candidates: ``Q_d = sum_i phi_i q[i, d, choice]`` per DOF."""
        chosen = np.take_along_axis(self.q, choice[:, :, None], axis=2)[:, :, 0]
        return phi @ chosen

    def best_value(self, phi: np.ndarray) -> np.ndarray:
        """``Q*(pe)``: eq. 22 with every rule's best candidate."""
        return phi @ self.q.max(axis=2)

    def update(self, phi: np.ndarray, choice: np.ndarray, reward: np.ndarray, phi_next: np.ndarray) -> np.ndarray:
        """One eq. 20-23 update; returns ``dQ`` per DOF."""
        reward = np.asarray(reward, float)
        if not np.all(np.isfinite(reward)):
            raise ValueError("reward must be finite")
        d_q = reward + self.gamma * self.best_value(phi_next) - self.q_value(phi, choice)   # eq. 21
        delta = d_q[None, :] * np.asarray(phi, float)[:, None]                           # eq. 23, (rules, DOF)
        rows, cols = np.indices(choice.shape)
        self.q[rows, cols, choice] += self.epsilon * delta
        self.updates += 1
        return d_q
