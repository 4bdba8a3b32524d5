"""The scripted pilot of `trepang gaze demos` alone: its phases and sticks from boxes and depths."""

import math

import pytest

from missions.scripted_pilot import Phase, PilotConfig, ScriptedPilot, SeenBox, choose_target

SEABED = 5.4
SEARCH_DEPTH = 3.8


def box(u: float, v: float, size: float = 0.06, label: str = "sea_cucumber", object_id: int = 7) -> SeenBox:
    return SeenBox(u - size / 2, v - size / 2, u + size / 2, v + size / 2, label, object_id)


def test_the_target_is_a_sea_cucumber_first_then_the_biggest_box_and_tiny_boxes_are_not_seen():
    urchin = box(0.5, 0.5, 0.2, "sea_urchin", 1)
    cucumber = box(0.3, 0.5, 0.05, "sea_cucumber", 2)
    assert choose_target([urchin, cucumber], 0.0004) is cucumber
    assert choose_target([urchin, box(0.2, 0.2, 0.1, "scallop", 3)], 0.0004) is urchin
    assert choose_target([box(0.5, 0.5, 0.01)], 0.0004) is None


def test_search_turns_then_drives_until_an_organism_is_seen():
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    act = pilot.step(0.0, [], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.search and act.yaw == c.search_yaw and act.surge == 0 and act.target is None
    act = pilot.step(c.search_turn_s + 1.0, [], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.search and act.yaw == 0 and act.surge == c.search_surge
    act = pilot.step(c.search_turn_s + 1.1, [box(0.8, 0.4)], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.approach and act.yaw > 0 and act.surge == 0   # off centre: turn to it first
    assert act.target.object_id == 7 and not act.pump


def test_the_approach_centres_the_box_surges_and_lands_with_a_descent_to_the_capture_depth():
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    pilot.step(0.0, [box(0.3, 0.4)], SEARCH_DEPTH, SEABED)
    act = pilot.step(0.1, [box(0.3, 0.4)], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.approach and act.yaw < 0 and act.surge == 0
    act = pilot.step(0.2, [box(0.52, 0.5)], SEARCH_DEPTH, SEABED)
    assert act.surge == c.approach_surge and act.yaw == 0 and act.depth_setpoint_m is None
    act = pilot.step(0.3, [box(0.52, 0.9)], SEARCH_DEPTH, SEABED)
    capture_depth = SEABED - c.mouth_clearance_m - c.mouth_below_center_m
    assert act.phase is Phase.landing and act.depth_setpoint_m == pytest.approx(capture_depth)
    assert act.heave == c.descent_heave and not act.pump
    # descending: the box climbs the picture; creep while it is in view, pump on at depth
    act = pilot.step(2.0, [box(0.5, 0.6)], capture_depth - 0.5, SEABED)
    assert act.phase is Phase.landing and act.surge == c.creep_surge and act.heave < 0 and not act.pump
    act = pilot.step(4.0, [box(0.5, 0.3)], capture_depth, SEABED)
    assert act.surge == c.approach_surge and act.heave == 0 and act.pump


def test_absorb_runs_for_the_distance_to_the_organism_then_confirm_then_back_off_without_a_capture():
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    capture_depth = pilot.capture_depth(SEABED)
    pilot.step(0.0, [box(0.5, 0.9)], SEARCH_DEPTH, SEABED)
    pilot.step(0.1, [box(0.5, 0.9)], SEARCH_DEPTH, SEABED)
    act = pilot.step(5.0, [box(0.5, 0.9)], capture_depth, SEABED)
    assert act.phase is Phase.absorb and act.pump and act.surge == c.absorb_surge
    distance = pilot.distance_ahead_m(box(0.5, 0.9), capture_depth, SEABED)
    assert pilot.absorb_s == pytest.approx(c.absorb_lag_s + (distance + c.absorb_overrun_m) / c.absorb_speed_mps)
    assert pilot.step(5.0 + pilot.absorb_s + 0.01, [], capture_depth, SEABED).phase is Phase.confirm
    confirm_at = pilot.phase_since
    act = pilot.step(confirm_at + c.confirm_s + 0.01, [], capture_depth, SEABED)
    assert act.phase is Phase.backoff and act.surge < 0 and act.depth_setpoint_m == SEARCH_DEPTH and not act.pump
    assert pilot.step(confirm_at + c.confirm_s + c.backoff_s + 0.1, [], capture_depth, SEABED).phase is Phase.search


def test_a_capture_ends_the_landing_and_a_lost_target_ends_the_approach():
    pilot = ScriptedPilot()
    pilot.step(0.0, [box(0.5, 0.9)], SEARCH_DEPTH, SEABED)
    pilot.step(0.1, [box(0.5, 0.9)], SEARCH_DEPTH, SEABED)
    act = pilot.step(1.0, [], SEARCH_DEPTH + 0.5, SEABED, captured=True)
    assert act.phase is Phase.search and act.depth_setpoint_m == SEARCH_DEPTH and act.target is None
    pilot = ScriptedPilot()
    pilot.step(0.0, [box(0.3, 0.4)], SEARCH_DEPTH, SEABED)
    assert pilot.step(1.0, [box(0.3, 0.4, object_id=8)], SEARCH_DEPTH, SEABED).phase is Phase.approach  # not ours
    assert pilot.step(2.0, [], SEARCH_DEPTH, SEABED).phase is Phase.search


def test_the_distance_ahead_follows_the_camera_tilt():
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    depth = SEABED - 1.0
    height = 1.0 + c.camera_above_center_m
    assert pilot.distance_ahead_m(box(0.5, 0.5), depth, SEABED) == pytest.approx(height / math.tan(math.radians(35)))
    assert pilot.distance_ahead_m(box(0.5, 0.9), depth, SEABED) < pilot.distance_ahead_m(box(0.5, 0.5), depth, SEABED)


def approach_from_search(pilot: ScriptedPilot, at: float = 0.0) -> None:
    pilot.step(at, [box(0.5, 0.4)], SEARCH_DEPTH, SEABED)
    assert pilot.step(at + 0.1, [box(0.5, 0.4)], SEARCH_DEPTH, SEABED).phase is Phase.approach


def test_a_target_pushed_out_of_view_is_waited_for_then_searched_for_and_approached_again():
    """Paper 000's rod pushes: a push that takes the target out of the picture for less than the
    pilot's patience (lost_s) leaves it approaching, sticks still; a longer one sends it back to
    searching, the target forgotten; the organism back in the picture is approached again."""
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    approach_from_search(pilot)
    act = pilot.step(0.1 + c.lost_s - 0.2, [], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.approach and act.surge == 0 and act.yaw == 0
    act = pilot.step(0.1 + c.lost_s - 0.1, [box(0.65, 0.4)], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.approach and act.yaw > 0                     # back in view: centre it again
    seen_at = pilot.last_seen_s
    now = seen_at
    while now < seen_at + c.lost_s + 0.05:
        now += 0.1
        act = pilot.step(now, [], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.search and act.target is None and act.yaw == c.search_yaw
    assert pilot.target_id is None
    act = pilot.step(now + 0.5, [box(0.5, 0.5)], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.approach and act.target.object_id == 7 and act.surge == c.approach_surge


def test_a_target_pushed_out_of_view_while_landing_backs_off_climbs_and_searches_again():
    c = PilotConfig()
    pilot = ScriptedPilot(c)
    approach_from_search(pilot)
    act = pilot.step(0.2, [box(0.5, 0.9)], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.landing
    act = pilot.step(0.2 + c.lost_s + 0.1, [], SEARCH_DEPTH + 0.5, SEABED)
    assert act.phase is Phase.backoff and act.surge < 0 and act.depth_setpoint_m == SEARCH_DEPTH
    act = pilot.step(0.2 + c.lost_s + c.backoff_s + 0.2, [], SEARCH_DEPTH, SEABED)
    assert act.phase is Phase.search
    assert pilot.step(0.2 + c.lost_s + c.backoff_s + 0.3, [box(0.4, 0.4)], SEARCH_DEPTH, SEABED).phase is Phase.approach
