"""Rule tuning on the simulator: improved PSO (eq. 15-16) over the per-DOF gains
of the rule template, then Q-learning (eq. 20-23) of every rule's consequents.

Our reading of the paper's "population 15, dimension 4, corresponding to the 4
DOFs of the ROV": a particle is one candidate rule base, parametrised by four
gains (surge, sway, heave, yaw) that scale the columns of the rule template
(``rules.template_consequents``), so the swarm searches four dimensions as the
paper's does. The swarm starts random (the paper's randomly generated rules)
with one particle at the hand-written gains. Fitness of a particle: the mean
:func:`~evaluation.servo.episodes.episode_fitness` over a fixed set of
training seeds (the same seeds for every particle and iteration, so P_best and
P_worst compare like with like).

The Q-learning stage then runs episodes with online learning on (one learner
carried across episodes) and keeps each rule's best candidate consequent —
the per-rule refinement PSO's four gains cannot express. The refined rules are
kept only if they do not lose fitness on the PSO training seeds; the report
says which was kept.
"""

from __future__ import annotations

import time

import numpy as np

from services.fuzzy_servo.controller import FuzzyPolicy
from evaluation.servo.episodes import EpisodeSettings, episode_fitness, run_episode
from services.fuzzy_servo.learning import ImprovedPSO
from services.fuzzy_servo.rules import TEMPLATE_GAINS, RuleSet, fixed_rules, template_consequents


def rules_for_gains(base: RuleSet, gains: np.ndarray, name: str = "pso") -> RuleSet:
    return base.with_consequents(template_consequents(gains), name, method="PSO gains",
                                 gains=[round(float(g), 4) for g in gains])


def mean_fitness(rules: RuleSet, seeds: list[int], settings: EpisodeSettings, learning: bool = False) -> float:
    return float(np.mean([episode_fitness(run_episode(s, FuzzyPolicy(rules, learning=learning), settings),
                                          settings.max_time_s) for s in seeds]))


def tune(population: int = 15, iterations: int = 6, episodes_per_particle: int = 2, q_episodes: int = 12,
         first_seed: int = 1000, max_time_s: float = 60.0, progress: bool = False,
         gain_bounds: tuple[float, float] = (0.15, 1.0)) -> tuple[RuleSet, dict]:
    t0 = time.perf_counter()
    settings = EpisodeSettings(max_time_s=max_time_s, truth=True)
    base = fixed_rules()
    seeds = [first_seed + i for i in range(episodes_per_particle)]

    def fitness(positions: np.ndarray) -> np.ndarray:
        return np.array([mean_fitness(rules_for_gains(base, g), seeds, settings) for g in positions])

    pso = ImprovedPSO(np.full(4, gain_bounds[0]), np.full(4, gain_bounds[1]), population=population,
                      iterations=iterations, seed=first_seed, initial=TEMPLATE_GAINS)
    result = pso.run(fitness, progress=progress)
    pso_rules = rules_for_gains(base, result.best_position, "pso")
    fixed_fit = mean_fitness(base, seeds, settings)

    # Q-learning refinement: one learner across the episodes (eq. 20-23 at every control step).
    policy = FuzzyPolicy(pso_rules, learning=True, explore=0.1, seed=first_seed)
    q_seeds = [first_seed + 100 + i for i in range(q_episodes)]
    rounds = q_seeds
    if progress:
        from tqdm import tqdm

        rounds = tqdm(q_seeds, desc="Q-learning", unit="episode")
    q_success = 0
    for s in rounds:
        policy.reset_episode()
        q_success += run_episode(s, policy, settings).success
    refined = policy.learned_rules("learned", method="improved PSO (eq. 15-16) + Q-learning (eq. 20-23)",
                                   gains=[round(float(g), 4) for g in result.best_position],
                                   q_updates=policy.learner.updates)
    refined_fit = mean_fitness(refined, seeds, settings)
    keep_refined = refined_fit >= result.best_fitness - 0.05
    chosen = refined if keep_refined else pso_rules.with_consequents(
        pso_rules.consequent_array(), "learned", method="improved PSO (eq. 15-16); Q refinement lost fitness",
        gains=[round(float(g), 4) for g in result.best_position])
    report = {
        "population": population, "iterations": iterations, "training_seeds": seeds, "q_seeds": q_seeds,
        "fixed_gains": TEMPLATE_GAINS.tolist(), "best_gains": [round(float(g), 4) for g in result.best_position],
        "fitness_fixed": round(fixed_fit, 4), "fitness_pso": round(result.best_fitness, 4),
        "fitness_pso_plus_q": round(refined_fit, 4), "kept": "pso+q" if keep_refined else "pso",
        "pso_history": [round(h, 4) for h in result.history], "q_updates": policy.learner.updates,
        "q_episode_success": q_success, "evaluations": result.evaluations,
        "wall_s": round(time.perf_counter() - t0, 1), "detections": "truth",
    }
    chosen.provenance.update({k: report[k] for k in ("fitness_fixed", "fitness_pso", "fitness_pso_plus_q", "kept",
                                                     "training_seeds", "population", "iterations", "detections")})
    return chosen, report
