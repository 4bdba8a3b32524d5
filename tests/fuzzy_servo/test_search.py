"""The search's plain parts (services/fuzzy_servo/search.py) and the controller's use of them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.fuzzy_servo.controller import CaptureController, Frame, FuzzyPolicy, ServoConfig, VehicleView
from services.fuzzy_servo.rules import fixed_rules
from services.fuzzy_servo.search import (CameraGeometry, CoverageGrid, DeadReckoner, SearchConfig, SearchPlanner,
                                         SightingMemory, WorkArea, steer_to)
from services.simulator.world import World, WorldConfig


def test_work_area_keeps_its_margin_and_clamps_inside():
    area = WorkArea.cage(15.0, margin_m=1.0)
    assert area.contains((0.0, 0.0)) and area.contains((6.4, -6.4))
    assert not area.contains((7.0, 0.0))          # inside the net, but within the margin
    assert not area.contains((9.0, 0.0))
    assert area.clamp((10.0, 0.0)) == pytest.approx((6.5, 0.0), abs=1e-3)
    inner = np.array(sorted(area.inner_vertices()))
    assert inner == pytest.approx(np.array([(-6.5, -6.5), (-6.5, 6.5), (6.5, -6.5), (6.5, 6.5)]))
    clockwise = WorkArea(tuple(reversed(area.vertices)), 1.0)   # either winding
    assert clockwise.contains((0.0, 0.0)) and not clockwise.contains((7.0, 0.0))
    triangle = WorkArea(((0.0, 0.0), (10.0, 0.0), (0.0, 10.0)), 0.5)
    assert triangle.contains((2.0, 2.0)) and not triangle.contains((5.0, 5.0))
    for bad in (((0.0, 0.0), (1.0, 0.0)), ((0.0, 0.0), (1.0, float("nan")), (0.0, 1.0))):
        with pytest.raises(ValueError):
            WorkArea(bad)
    with pytest.raises(ValueError):
        WorkArea.cage(1.5, margin_m=1.0)           # nothing left inside the margin


def test_a_box_projects_to_where_the_simulator_put_the_organism():
    """An independent check of the projection against the simulator's own camera: every truth
    box's centre, projected with the true pose and height, lands on its organism."""
    camera = CameraGeometry()
    checked = 0
    for seed, altitude in ((3, 1.2), (4, 1.8), (5, 0.9)):
        world = World(WorldConfig(seed=seed, camera=False, currents=False, start_altitude_m=altitude,
                                  start_heading_deg=30.0 * seed))
        org = world.scene.organisms
        pose = world.pose
        for b in world.truth_boxes():
            if b.x_min <= 0 or b.y_min <= 0 or b.x_max >= 640 or b.y_max >= 480:
                continue   # clipped: its centre is not the organism's
            u, v = 0.5 * (b.x_min + b.x_max), 0.5 * (b.y_min + b.y_max)
            n, e, slant = camera.seabed_point(u, v, pose.north, pose.east, math.degrees(pose.yaw),
                                              world.altitude_m + camera.mount_up_m, pose.roll, pose.pitch)
            i = int(np.flatnonzero(org.object_id == b.object_id)[0])
            assert math.hypot(n - org.position[i, 0], e - org.position[i, 1]) < 0.05 + 0.06 * slant
            checked += 1
    assert checked >= 5


def test_the_swath_grows_with_height_and_range():
    camera = CameraGeometry()
    assert 1.5 < camera.swath_m(1.25, 2.0) < 3.5
    assert camera.swath_m(1.25, 3.0) > camera.swath_m(1.25, 2.0)
    assert camera.swath_m(3.0, 2.0) == 0.0          # too high: nothing within the detector's range
    fp = camera.footprint_body(1.25, 2.0)
    assert (fp[:, 0] > 0.4).all() and (np.hypot(np.hypot(fp[:, 0] - 0.2, fp[:, 1]), 1.25) <= 2.0 + 1e-6).all()


def test_repeated_sightings_merge_and_a_capture_marks_them():
    memory = SightingMemory(merge_m=0.3)
    a = memory.add(1.0, 1.0, "scallop", 0.6, 0.0, range_m=1.0)
    assert memory.add(1.2, 1.1, "sea_urchin", 0.7, 0.5, range_m=1.0) is a    # same organism, class flipped
    assert a.count == 2 and a.label == "sea_urchin" and 1.0 < a.north < 1.2
    b = memory.add(3.0, 1.0, "sea_cucumber", 0.9, 1.0)
    assert len(memory.sightings) == 2
    assert memory.nearest(2.9, 1.0) is b
    assert memory.mark_captured(a.north + 0.1, a.east) == 1 and a.captured and b.pending
    assert memory.pending() == [b] and memory.captured() == [a]
    c = memory.add(a.north, a.east, "scallop", 0.8, 2.0)                      # a new one where one was taken
    assert c is not a and c.pending


def test_coverage_cells_in_lawn_mower_order_and_marked_by_the_footprint():
    grid = CoverageGrid(WorkArea.cage(15.0, 1.0), 2.0)
    rows = sorted(set(np.round(grid.centres[:, 0], 6)))
    assert len(rows) == 7 and len(grid.centres) == 49          # 13 m wide, 2 m cells, centred
    assert rows[0] == pytest.approx(-6.0) and rows[-1] == pytest.approx(6.0)
    first, second = grid.centres[:7], grid.centres[7:14]
    assert (np.diff(first[:, 1]) > 0).all() and (np.diff(second[:, 1]) < 0).all()   # boustrophedon
    assert grid.mark_seen(np.array([[first[0, 0], first[0, 1] + 0.5]])) == 1 and grid.searched[0]
    assert grid.next_in_order(0) == 1
    assert grid.nearest_unsearched(*first[0]) == 1
    grid.searched[:] = True
    assert grid.nearest_unsearched(0.0, 0.0) is None and grid.fraction_searched == 1.0


def test_goal_is_the_nearest_sighting_not_captured_else_the_nearest_unsearched_cell():
    planner = SearchPlanner(SearchConfig())
    pos = planner.locate(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert planner.frame == "estimate"
    once = planner.memory.add(1.0, 0.0, "scallop", 0.9, 0.0)      # seen in one frame only: not yet a goal
    planner.choose_goal(0.0, pos)
    assert planner.goal[0] == "cell"
    once.given_up = True
    planner.config.min_sighting_count = 1
    far = planner.memory.add(4.0, 0.0, "scallop", 0.9, 0.0)
    near = planner.memory.add(-2.0, 1.0, "scallop", 0.9, 0.0)
    outside = planner.memory.add(0.0, 7.9, "scallop", 0.9, 0.0)   # beyond the net
    assert planner.choose_goal(0.1, pos) == pytest.approx((near.north, near.east))
    planner.captured_at(near.north, near.east, target=near)
    planner.new_search()
    assert planner.choose_goal(0.2, pos) == pytest.approx((far.north, far.east))
    planner.captured_at(far.north, far.east, target=far)
    planner.new_search()
    assert outside.pending
    goal = planner.choose_goal(0.3, pos)                           # nothing left seen: the nearest cell
    j = planner.coverage.nearest_unsearched(*pos)
    assert planner.goal[0] == "cell" and goal == pytest.approx(tuple(planner.coverage.centres[j]))
    assert planner.area.contains(goal)


def test_a_sighting_goal_is_given_up_after_its_timeout():
    planner = SearchPlanner(SearchConfig(sighting_timeout_s=5.0, min_sighting_count=1))
    planner.locate(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    s = planner.memory.add(2.0, 0.0, "scallop", 0.9, 0.0)
    planner.choose_goal(0.0, (0.0, 0.0))
    planner.choose_goal(6.0, (0.0, 0.0))
    assert s.given_up and planner.goal[0] == "cell"


def test_dead_reckoning_from_heading_and_commanded_surge():
    dr = DeadReckoner(speed_per_stick_mps=0.5)
    dr.update(0.0, 90.0, 1.0, 0.0)
    for k in range(1, 11):
        n, e = dr.update(0.1 * k, 90.0, 1.0, 0.0)      # 1 s east at 0.5 m/s
    assert (n, e) == pytest.approx((0.0, 0.5), abs=1e-9)
    n, e = dr.update(1.1, 0.0, 0.0, 1.0)                # sway right while facing north: east
    assert (n, e) == pytest.approx((0.0, 0.55), abs=1e-9)
    n2, e2 = dr.update(100.0, 0.0, 1.0, 0.0)            # a gap of 99 s counts as 0.5 s at most
    assert n2 - n == pytest.approx(0.25) and dr.update(100.1, None, 1.0, 0.0) == (n2, e2)


def test_steering_yaws_towards_the_goal_and_surges_only_when_pointed():
    surge, yaw, dist = steer_to(0.0, 0.0, 0.0, (0.0, 5.0), 0.6, 0.6)    # goal due east, facing north
    assert surge == 0.0 and yaw > 0 and dist == pytest.approx(5.0)
    surge, yaw, _ = steer_to(0.0, 0.0, 90.0, (0.0, 5.0), 0.6, 0.6)
    assert surge == pytest.approx(0.6) and yaw == pytest.approx(0.0)
    surge, yaw, _ = steer_to(0.0, 0.0, 10.0, (-5.0, 0.0), 0.6, 0.6)     # behind, a little to the left
    assert surge == 0.0 and yaw == pytest.approx(0.6)
    surge, _, _ = steer_to(0.0, 0.0, 0.0, (1.0, 0.0), 0.6, 0.6, stop_m=0.9, slow_m=1.0)
    assert 0.0 < surge < 0.1


def searching(**search):
    c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig(search=SearchConfig(**search)))
    c.enable(0.0, VehicleView(5.0, 0.0, 0.0))
    return c


def test_missing_or_bad_position_means_dead_reckoning_and_never_a_bad_command():
    c = searching()
    t = 0.0
    for north in (None, float("nan"), float("inf")):
        t += 0.1
        out = c.step(t, Frame([], 640, 480, t, int(t * 10)), VehicleView(5.0, 0.0, 0.0, north_m=north, east_m=1.0,
                                                                        altitude_m=1.0))
        assert np.all(np.isfinite(out.axes)) and out.phase == "search"
        assert c.planner.frame == "dead-reckoned"
    t += 0.1
    c.step(t, Frame([], 640, 480, t, 99), VehicleView(5.0, 0.0, 0.0, north_m=2.0, east_m=1.0, altitude_m=1.0))
    assert c.planner.frame == "estimate" and c.position == pytest.approx((2.0, 1.0))
    t += 0.1
    out = c.step(t, Frame([], 640, 480, t, 100), VehicleView(5.0, None, 0.0, north_m=2.0, east_m=1.0))
    assert np.all(np.isfinite(out.axes)) and out.axes[0] == 0.0   # no heading: turn and look, no surge


def test_a_gap_in_the_estimate_is_bridged_and_the_position_stays_continuous():
    """The autopilot holds its estimate while the DVL has no lock: the planning position
    dead-reckons through the gap and does not jump back when the estimate returns."""
    planner = SearchPlanner(SearchConfig(speed_per_stick_mps=0.5))
    planner.locate(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    for k in range(1, 21):                               # 2 s north at 0.5 m/s, no estimate
        pos = planner.locate(0.1 * k, None, None, 0.0, 1.0, 0.0)
    assert planner.frame == "estimate" and planner.bridging and pos == pytest.approx((1.0, 0.0))
    pos = planner.locate(2.1, 0.0, 0.0, 0.0, 1.0, 0.0)   # the estimate is back where the gap began
    assert pos == pytest.approx((1.05, 0.0)) and not planner.bridging
    pos = planner.locate(2.2, 0.3, 0.0, 0.0, 1.0, 0.0)   # and its changes are followed from there
    assert pos == pytest.approx((1.35, 0.0))


def test_the_servo_remembers_what_it_saw_and_goes_back_to_it():
    """A box seen, with position and altitude, becomes a sighting on the seabed; once the target is
    lost from view the search steers back to it."""
    c = searching()
    view = VehicleView(5.0, 0.0, 0.0, 0.0, north_m=0.0, east_m=0.0, altitude_m=1.0)
    box = dict(x_min=300, y_min=330, x_max=340, y_max=370, label="scallop", score=0.9)
    from shared.schemas import BoundingBox
    c.step(0.1, Frame([BoundingBox(**box)], 640, 480, 0.1, 1), view)
    c.step(0.15, Frame([BoundingBox(**box)], 640, 480, 0.15, 2), view)
    assert len(c.planner.memory.sightings) == 1 and c.planner.memory.sightings[0].count == 2
    s = c.planner.memory.sightings[0]
    assert 0.9 < s.north < 1.6 and abs(s.east) < 0.1      # ahead of the camera, on the seabed
    turned = VehicleView(5.0, 90.0, 0.0, 0.0, north_m=0.0, east_m=0.0, altitude_m=1.0)
    assert c.phase == "approach"
    t = 0.15
    while c.phase != "search":                        # a push turns the vehicle away: target lost
        t += 0.1
        out = c.step(t, Frame([], 640, 480, t, int(t * 100)), turned)
    assert c.planner.goal[0] == "sighting" and out.axes[3] < 0 and out.axes[0] == 0.0   # turn back left to it


def test_the_net_filling_the_view_turns_the_search_away_once_per_encounter():
    c = searching()
    view = dict(depth_m=5.0, heading_deg=0.0, roll_rad=0.0, altitude_m=1.0)
    c.step(0.1, Frame([], 640, 480, 0.1, 1), VehicleView(**view))
    goal = c.planner.goal
    searched = int(c.planner.coverage.searched.sum())
    outs = [c.step(0.1 * k, Frame([], 640, 480, 0.1 * k, k), VehicleView(**view, net_fraction=0.6)) for k in range(2, 8)]
    assert all(o.axes[0] < 0 and o.axes[3] > 0 for o in outs)           # back off and turn
    assert c.planner.goal is None or c.planner.goal != goal
    assert int(c.planner.coverage.searched.sum()) <= searched + 1        # one cell skipped, not one a step
    out = c.step(1.0, Frame([], 640, 480, 1.0, 9), VehicleView(**view, net_fraction=0.05))
    assert out.axes[0] >= 0.0                                            # net out of view: back to the pattern


def test_cells_are_marked_exactly_where_a_seen_point_lies_within_half_a_cell():
    """The lattice lookup against the brute-force distance test, on a square and a triangle."""
    rng = np.random.default_rng(0)
    for area in (WorkArea.cage(15.0, 1.0), WorkArea(((0.0, 0.0), (10.0, 0.0), (0.0, 10.0)), 0.5)):
        grid = CoverageGrid(area, 1.96)
        for _ in range(50):
            pts = rng.uniform(-9.0, 9.0, (40, 2))
            near = np.abs(grid.centres[:, None, :] - pts[None]).max(axis=2).min(axis=1) <= grid.cell_m / 2
            grid.reset()
            assert grid.mark_seen(pts) == int(near.sum()) and (grid.searched == near).all()
