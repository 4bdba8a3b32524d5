"""Improved PSO (eq. 15-16), sigmoid fitness (eq. 17-18), Q-learning update (eq. 20-23)."""

from __future__ import annotations

import numpy as np
import pytest

from services.fuzzy_servo.learning import (FuzzyQLearner, ImprovedPSO, inertia, normalised_firing,
                                           sigmoid_action, sigmoid_fitness)


def rastrigin(x: np.ndarray) -> np.ndarray:
    return 10 * x.shape[-1] + np.sum(x * x - 10 * np.cos(2 * np.pi * x), axis=-1)


def test_inertia_falls_linearly_from_w_max_to_w_min():
    ws = [inertia(n, 10, 0.9, 0.4) for n in range(11)]
    assert ws[0] == pytest.approx(0.9) and ws[-1] == pytest.approx(0.4)
    assert np.allclose(np.diff(ws), -0.05)


def test_pso_finds_the_minimum_of_a_shifted_sphere_in_4_dimensions():
    target = np.array([0.3, -1.2, 2.0, 0.7])
    pso = ImprovedPSO(lower=np.full(4, -5.0), upper=np.full(4, 5.0), population=15, iterations=80, seed=0)
    result = pso.run(lambda x: -np.sum((x - target) ** 2, axis=1))
    assert np.linalg.norm(result.best_position - target) < 0.06
    assert result.evaluations == 15 * 80
    assert all(b >= a for a, b in zip(result.history, result.history[1:]))  # global best never gets worse


def test_pso_beats_random_search_on_rastrigin():
    # Same evaluation budget: the swarm should get far closer to the global minimum (0 at the origin).
    rng = np.random.default_rng(1)
    swarm, rand = [], []
    for seed in range(5):
        pso = ImprovedPSO(np.full(4, -5.12), np.full(4, 5.12), population=15, iterations=100, seed=seed)
        swarm.append(-pso.run(lambda x: -rastrigin(x)).best_fitness)
        rand.append(rastrigin(rng.uniform(-5.12, 5.12, (1500, 4))).min())
    assert np.median(swarm) < 0.5 * np.median(rand)
    assert min(swarm) < 2.5


def test_pso_personal_worst_term_pushes_away():
    # With only the personal-worst term active, a particle moves away from its worst position.
    pso = ImprovedPSO(np.full(1, -10.0), np.full(1, 10.0), population=2, iterations=5, w_max=0.0, w_min=0.0,
                      c1=0.0, c2=1.0, c3=0.0, v_max_fraction=1.0, seed=3)
    pso.x = np.array([[1.0], [-1.0]])
    pso.tell(np.array([0.0, 0.0]))           # first evaluation: best == worst == x, no move
    pso.x = np.array([[2.0], [-2.0]])
    pso.tell(np.array([-1.0, -1.0]))         # worse than before: P_worst is now 2 / -2 ... x equals it
    before = pso.x.copy()
    pso.tell(np.array([-5.0, -5.0]))
    assert np.all(np.abs(pso.x) >= np.abs(before))


def test_pso_refuses_bad_input():
    with pytest.raises(ValueError):
        ImprovedPSO(np.zeros(2), np.zeros(2))
    pso = ImprovedPSO(np.zeros(2), np.ones(2), population=3)
    with pytest.raises(ValueError):
        pso.tell(np.zeros(4))
    pso.tell(np.array([np.nan, 1.0, 0.5]))   # a failed evaluation counts as the worst, not a crash
    assert np.isfinite(pso.g_best_fit)


def test_sigmoid_action_and_fitness():
    assert sigmoid_action(0.0, 0.0, 3.0, 0.5) == pytest.approx(0.0)
    assert sigmoid_action(10.0, 0.0, 3.0, 0.5) == pytest.approx(1.0, abs=1e-9)
    assert sigmoid_action(-0.2, 0.0, 3.0, 0.0) == pytest.approx(2 / (1 + np.exp(0.6)) - 1)
    e, de = np.array([0.5, -0.2, 0.0, 0.8]), np.zeros(4)
    ref = sigmoid_action(e, de, 3.0, 0.5)
    good = sigmoid_fitness(e, de, ref)
    bad = sigmoid_fitness(e, de, -ref)
    assert good > bad > 0
    # by hand, one DOF: ke (|e| + |de|) / (|ku sig - a| + eps)
    one = sigmoid_fitness(np.array([0.5]), np.array([0.1]), np.array([0.2]), kp=2.0, kd=1.0, ke=2.0, ku=0.5, eps=0.05)
    sig = 2 / (1 + np.exp(-2.0 * 0.5 - 1.0 * 0.1)) - 1
    assert one == pytest.approx(2.0 * 0.6 / (abs(0.5 * sig - 0.2) + 0.05))


def test_normalised_firing_is_eq22_weighting():
    lo, up = np.array([0.1, 0.3, 0.0]), np.array([0.2, 0.4, 0.2])
    phi = normalised_firing(lo, up)
    np.testing.assert_allclose(phi, 0.5 * (lo / 0.4 + up / 0.8))
    assert phi.sum() == pytest.approx(1.0)


def test_one_q_learning_update_by_hand():
    base = np.array([[0.2, -0.1], [0.5, 0.0]])          # 2 rules, 2 DOFs
    learner = FuzzyQLearner(base, offsets=(-0.1, 0.0, 0.1), gamma=0.5, epsilon=0.4, explore=0.0, seed=0)
    learner.q[:] = 0.0
    learner.q[0, 0] = [0.0, 1.0, 2.0]
    learner.q[1, 0] = [0.5, 0.0, 0.0]
    learner.q[0, 1] = [0.0, 0.0, 0.0]
    learner.q[1, 1] = [0.0, 3.0, 1.0]
    choice = np.array([[1, 0], [0, 2]])                  # rule 0: (0, -), rule 1: (-, +)
    phi = np.array([0.25, 0.75])
    phi_next = np.array([0.5, 0.5])
    reward = np.array([1.0, -1.0])
    # eq. 22: Q_d = sum_i phi_i q_i(chosen)
    q_now = np.array([0.25 * 1.0 + 0.75 * 0.5, 0.25 * 0.0 + 0.75 * 1.0])
    # Q* with each rule's best candidate at pe(t+1)
    q_best_next = np.array([0.5 * 2.0 + 0.5 * 0.5, 0.5 * 0.0 + 0.5 * 3.0])
    d_q = reward + 0.5 * q_best_next - q_now                             # eq. 21
    got = learner.update(phi, choice, reward, phi_next)
    np.testing.assert_allclose(got, d_q)
    # eq. 23: q_i += epsilon * dQ * phi_i, only for the chosen candidates
    assert learner.q[0, 0, 1] == pytest.approx(1.0 + 0.4 * d_q[0] * 0.25)
    assert learner.q[1, 0, 0] == pytest.approx(0.5 + 0.4 * d_q[0] * 0.75)
    assert learner.q[0, 1, 0] == pytest.approx(0.0 + 0.4 * d_q[1] * 0.25)
    assert learner.q[1, 1, 2] == pytest.approx(1.0 + 0.4 * d_q[1] * 0.75)
    assert learner.q[0, 0, 0] == 0.0 and learner.q[0, 0, 2] == 2.0 and learner.q[1, 1, 1] == 3.0
    # the refined rule base takes each rule's best candidate
    refined = learner.consequents()
    assert refined[0, 0] == pytest.approx(0.3) and refined[1, 1] == pytest.approx(0.0)


def test_q_learning_moves_a_consequent_toward_reward():
    # One rule, one DOF: reward is higher the closer the action is to 0.6; learning finds +0.1 steps pay.
    learner = FuzzyQLearner(np.array([[0.3]]), offsets=(-0.1, 0.0, 0.1), gamma=0.0, epsilon=0.5, explore=0.3, seed=1)
    phi = np.array([1.0])
    for _ in range(300):
        choice = learner.choose()
        action = learner.candidate_consequents(choice)[0, 0]
        learner.update(phi, choice, np.array([-abs(action - 0.6)]), phi)
    assert learner.consequents()[0, 0] == pytest.approx(0.4)
