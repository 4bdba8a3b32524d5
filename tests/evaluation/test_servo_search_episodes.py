"""The search in seeded episodes of the in-process simulator (ground-truth boxes, no rendering):
with the DVL's position estimate it covers the work area and stays in it, it goes back to an
organism it saw before; without one its dead-reckoned pattern stays bounded."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from services.fuzzy_servo.controller import FuzzyPolicy
from evaluation.servo.episodes import EpisodeSettings, run_episode
from services.fuzzy_servo.rules import RuleSet
from services.fuzzy_servo.search import SearchConfig, WorkArea
from services.fuzzy_servo.controller import ServoConfig
from services.simulator.scene import SceneConfig
from services.simulator.world import World


def empty_cage(config):
    """The seeded world with no organisms: the search never ends in an approach."""
    return World(dataclasses.replace(config, scene=SceneConfig(organism_density_per_m2=0.0)))


def learned():
    return FuzzyPolicy(RuleSet.load_or_default(None))


def test_the_coverage_pattern_stays_inside_the_work_area_with_currents_and_pushes():
    result = run_episode(4, learned(), EpisodeSettings(max_time_s=80.0, start_altitude_m=1.5),
                         world_factory=empty_cage, trace=True)
    trace = result.trace
    area = WorkArea.cage(15.0, 1.0)
    assert trace["frame"] == "estimate" and result.phases == {"search": result.phases["search"]}
    planned = np.array([p[1:3] for p in trace["planned_track"]], float)
    # where the servo believed it was: inside the area, its margin kept (a few cm of steering slack)
    assert min(area.signed_distance(tuple(p)) for p in planned) > area.margin_m - 0.25
    true = np.array([p[1:3] for p in trace["true_track"]], float)
    assert np.abs(true).max() < 7.5                     # and really inside the net
    assert trace["cells_searched"] > 0.2                 # it covers ground: a fifth of the cage in 80 s
    kinds = {g[1] for g in trace["goals"]}
    assert kinds == {"cell"}
    travelled = np.hypot(*np.diff(true, axis=0).T).sum()
    assert travelled > 18.0


def test_an_organism_seen_before_a_capture_is_the_next_goal_and_is_captured():
    """Seed 38: while approaching the first organism the camera sees another; after the first
    capture the search goes to the remembered one and captures it."""
    result = run_episode(38, learned(), EpisodeSettings(max_time_s=40.0, captures=2), trace=True)
    trace = result.trace
    assert result.success and len(trace["captures"]) == 2
    t1, second = trace["captures"][0][0], trace["captures"][1]
    after = [g for g in trace["goals"] if g[0] >= t1]
    assert after and after[0][1] == "sighting"
    goal = after[0]
    assert math.hypot(goal[2] - second[1], goal[3] - second[2]) < 0.5      # it was that organism
    remembered = [s for s in trace["sightings"] if math.hypot(s["north"] - goal[2], s["east"] - goal[3]) < 0.3]
    assert remembered and min(s["first_s"] for s in remembered) < t1        # seen before the first capture
    first = trace["captures"][0]
    assert any(s["captured"] and math.hypot(s["north"] - first[1], s["east"] - first[2]) < 0.5
               for s in trace["sightings"])                                  # and the first marked captured


def test_without_a_dvl_the_dead_reckoned_pattern_is_bounded():
    half = 3.0
    cfg = ServoConfig(search=SearchConfig(dead_reckoned_half_m=half))
    result = run_episode(6, learned(), EpisodeSettings(max_time_s=90.0, start_altitude_m=1.5, dvl=False,
                                                       currents=False, pushes=False),
                         servo_config=cfg, world_factory=empty_cage, trace=True)
    trace = result.trace
    assert trace["frame"] == "dead-reckoned"
    true = np.array([p[1:3] for p in trace["true_track"]], float)
    start = true[0]
    # the true track keeps to the bound around the start (dead-reckoning error and steering slack)
    assert np.abs(true - start).max() < half + 0.6
    travelled = np.hypot(*np.diff(true, axis=0).T).sum()
    assert travelled > 15.0 and trace["cells_searched"] > 0.35
