"""Capture episodes in the in-process simulator (ground-truth boxes, no rendering)."""

from __future__ import annotations

import numpy as np

from services.fuzzy_servo.controller import FuzzyPolicy, ProportionalPolicy
from evaluation.servo.episodes import EpisodeSettings, episode_fitness, run_episode, summarise
from services.fuzzy_servo.rules import RuleSet, fixed_rules


def test_fixed_rules_capture_an_organism_with_currents_and_pushes():
    result = run_episode(8, FuzzyPolicy(fixed_rules()), EpisodeSettings())
    assert result.success and result.time_to_capture_s < 60.0
    assert result.detections == "truth" and result.attempts >= 1
    assert result.phases.get("approach", 0) > 0 and result.rms_px is not None
    assert episode_fitness(result) > 2.0


def test_an_episode_of_three_captures_searches_between_them():
    """--captures 3: after each capture the servo climbs, searches and acquires the next one;
    success and the time refer to the third."""
    result = run_episode(0, FuzzyPolicy(fixed_rules()), EpisodeSettings(max_time_s=120.0, captures=3,
                                                                        start_altitude_m=3.5))
    assert result.success and result.captures == 3 and len(result.capture_times_s) == 3
    assert result.time_to_capture_s == result.capture_times_s[-1]
    assert result.capture_times_s == sorted(result.capture_times_s)
    assert result.phases.get("search", 0) > 0


def test_same_seed_same_episode():
    a = run_episode(1, FuzzyPolicy(fixed_rules()), EpisodeSettings(max_time_s=15.0))
    b = run_episode(1, FuzzyPolicy(fixed_rules()), EpisodeSettings(max_time_s=15.0))
    assert (a.success, a.time_to_capture_s, a.rms_px) == (b.success, b.time_to_capture_s, b.rms_px)


def test_no_capture_without_a_working_controller():
    class Still:
        name = "still"

        def act(self, ex, ey):
            return np.zeros(4)

        def feedback(self, *a):
            pass

        def reset_episode(self):
            pass

    result = run_episode(8, Still(), EpisodeSettings(max_time_s=20.0))
    assert not result.success and episode_fitness(result) < 1.0
    summary = summarise([result, run_episode(8, ProportionalPolicy(), EpisodeSettings(max_time_s=30.0))])
    assert summary["episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0


def test_online_q_learning_changes_the_rules_during_an_episode():
    policy = FuzzyPolicy(fixed_rules(), learning=True, explore=0.2, seed=0)
    run_episode(2, policy, EpisodeSettings(max_time_s=20.0))
    assert policy.learner.updates > 20
    learned = policy.learned_rules("t")
    assert isinstance(learned, RuleSet) and learned.consequents != fixed_rules().consequents


def test_the_shipped_rule_set_loads_and_is_a_25_rule_base():
    rules = RuleSet.default()
    fls = rules.build()
    assert fls.n_rules == 25 and fls.n_outputs == 4
