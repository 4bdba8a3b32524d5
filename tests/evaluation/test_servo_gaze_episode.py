"""A fixed gaze selection in a seeded episode (ground-truth boxes): the servo captures the
organism the pilot looked at, among several in view, not the one it would take by itself."""

from __future__ import annotations

from evaluation.servo.episodes import EpisodeSettings, run_episode
from services.fuzzy_servo.controller import FuzzyPolicy
from services.fuzzy_servo.rules import RuleSet
from services.simulator.world import World, WorldConfig

SEED, OWN_PICK, SELECTED = 34, 56, 78


def test_the_servo_captures_the_selected_organism_not_its_own_pick():
    """Seed 34 starts with nine organisms in view; with target "any" the servo captures organism
    56 in 4.7 s of simulated time; told to take organism 78 (a fixed gaze selection on its truth
    box), it captures 78 first, in 11.1 s."""
    settings = EpisodeSettings(max_time_s=40.0)
    world = World(WorldConfig(seed=SEED, currents=settings.currents, pushes=settings.pushes, camera=False,
                              start_altitude_m=settings.start_altitude_m, dvl=settings.dvl))
    in_view = {b.object_id for b in world.truth_boxes()}
    assert len(in_view) >= 3 and {OWN_PICK, SELECTED} <= in_view

    own = run_episode(SEED, FuzzyPolicy(RuleSet.load_or_default(None)), settings)
    assert own.success and own.captured_ids == [OWN_PICK] and own.selected_id is None

    told = run_episode(SEED, FuzzyPolicy(RuleSet.load_or_default(None)), settings, select=SELECTED)
    assert told.success and told.captured_ids == [SELECTED] and told.selected_id == SELECTED
    assert told.as_dict()["captured_ids"] == [SELECTED]
    assert told.phases.get("absorb", 0) > 0
