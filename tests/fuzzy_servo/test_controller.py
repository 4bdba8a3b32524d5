"""The capture controller's state machine, input hygiene and failsafe behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.fuzzy_servo.controller import (CaptureController, Frame, FuzzyPolicy, ProportionalPolicy, ServoConfig,
                                             VehicleView)
from services.fuzzy_servo.image_grid import ImageGrid
from services.fuzzy_servo.rules import fixed_rules
from shared.schemas import BoundingBox


def box(u, v, size=40.0, label="sea_urchin", score=0.9):
    return BoundingBox(x_min=u - size / 2, y_min=v - size / 2, x_max=u + size / 2, y_max=v + size / 2,
                       label=label, score=score)


class Clock:
    def __init__(self, controller):
        self.c, self.t, self.seq = controller, 0.0, 0

    def frame(self, boxes, dt=0.1, vehicle=None, width=640, height=480):
        self.t += dt
        self.seq += 1
        return self.c.step(self.t, Frame(boxes, width, height, self.t, self.seq), vehicle or VehicleView(5.0, 90.0, 0.0))

    def tick(self, dt=0.05, frame=None, vehicle=None):
        self.t += dt
        return self.c.step(self.t, frame, vehicle or VehicleView(5.0, 90.0, 0.0))


def controller(**overrides):
    c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig(**overrides))
    c.enable(0.0, VehicleView(5.0, 90.0, 0.0))
    return c


def test_idle_is_neutral_until_enabled():
    c = CaptureController(FuzzyPolicy(fixed_rules()))
    out = c.step(1.0, Frame([box(320, 300)], 640, 480, 1.0, 1), VehicleView(5.0, 0.0, 0.0))
    assert out.phase == "idle" and not out.axes.any() and not out.pump


def test_search_acquire_approach_and_steer_towards_the_target():
    c = controller(sticks=None)   # demands as computed (no output stage)
    clock = Clock(c)
    assert clock.frame([]).phase == "search"
    assert clock.frame([box(500, 200)]).phase == "search"       # one frame is not enough
    out = clock.frame([box(505, 202)])
    assert out.phase == "approach" and out.target is not None
    surge, sway, heave, yaw = out.axes
    assert yaw > 0.1 and sway > 0 and surge > 0.1              # target ahead and to the right
    assert out.error_px[0] > 0 and out.error_px[1] < 0
    assert out.area in ("safe", "approaching", "dangerous")
    before = out.axes
    out = clock.frame([box(120, 200)])                          # outside the tracking gate: not the target
    np.testing.assert_allclose(out.axes, 0.5 * before)          # a missed frame: half the last command ...
    out = clock.frame([box(120, 200)], dt=0.3)
    assert out.axes.tolist() == [0.0, 0.0, 0.0, 0.0]            # ... for at most miss_hold_s, then neutral
    out = clock.frame([box(140, 200), box(512, 204)])           # the tracked target wins over a new one
    assert out.target.center[0] == pytest.approx(512)


def test_lost_target_gives_neutral_then_search_never_an_old_command():
    c = controller(lost_timeout_s=1.0, sticks=None)   # demands as computed (no output stage)
    clock = Clock(c)
    clock.frame([box(500, 200)])
    out = clock.frame([box(500, 200)])
    assert out.phase == "approach" and np.abs(out.axes).max() > 0.1
    # Between frames the latest fresh frame's command stands ...
    assert np.array_equal(clock.tick(0.02, Frame([box(500, 200)], 640, 480, clock.t - 0.02, clock.seq)).axes, out.axes)
    # ... a frame without the target halves it, and past miss_hold_s (0.35 s) it is neutral
    out2 = clock.frame([])
    np.testing.assert_allclose(out2.axes, 0.5 * out.axes)
    out = clock.frame([], dt=0.3)
    assert out.phase == "approach" and not out.axes.any()
    # detections stop arriving: neutral, and after the lost timeout, search
    frame = Frame([], 640, 480, clock.t, clock.seq)
    for _ in range(10):
        out = clock.tick(0.05, frame)
        assert not out.axes.any() or out.phase == "search"
    out = clock.tick(1.0, None)
    assert out.phase == "search"
    assert ("approach", "search") in [(a, b) for _, a, b, _ in c.transitions]


def test_stale_detections_are_no_detections():
    c = controller(stale_s=0.5)
    clock = Clock(c)
    clock.frame([box(500, 200)])
    clock.frame([box(500, 200)])
    old = Frame([box(500, 200)], 640, 480, clock.t, 999)
    out = c.step(clock.t + 0.8, old, VehicleView(5.0, 90.0, 0.0))       # a new seq but an old stamp
    assert not out.axes.any()


@pytest.mark.parametrize("bad, reason", [
    (dict(x_min=math.nan, y_min=10, x_max=50, y_max=60), "non-finite box"),
    (dict(x_min=10, y_min=10, x_max=math.inf, y_max=60), "non-finite box"),
    (dict(x_min=50, y_min=10, x_max=20, y_max=60), "empty or inverted box"),
    (dict(x_min=-5000, y_min=10, x_max=20, y_max=60), "box outside the image"),
    (dict(x_min=0, y_min=0, x_max=640, y_max=480), "box covers the whole image"),
    (dict(x_min=10, y_min=10, x_max=50, y_max=60, score=3.0), "score outside [0, 1]"),
])
def test_nan_and_absurd_detections_are_ignored_and_counted(bad, reason):
    class Raw:  # what a buggy in-process detector could hand over (pydantic would refuse it on the wire)
        def __init__(self, **kw):
            self.label, self.score, self.object_id = "scallop", 0.9, None
            self.__dict__.update(kw)

    c = controller()
    clock = Clock(c)
    for _ in range(5):
        out = clock.frame([Raw(**bad)])
        assert out.phase == "search"
    assert c.rejected[reason] == 5
    # a good box next to the bad ones is still used
    clock.frame([Raw(**bad), box(400, 250)])
    assert clock.frame([Raw(**bad), box(400, 250)]).phase == "approach"


def test_detections_for_a_different_image_size_are_rescaled():
    c = controller()
    clock = Clock(c)
    clock.frame([box(1000, 400, 80)], width=1280, height=960)
    out = clock.frame([box(1000, 400, 80)], width=1280, height=960)
    assert out.target.center == pytest.approx((500, 200))


def test_align_absorb_confirm_and_next_target():
    cfg = ServoConfig(seabed_min_samples=3)
    c = CaptureController(FuzzyPolicy(fixed_rules()), cfg)
    c.enable(0.0, VehicleView(5.0, 90.0, 0.0))
    clock = Clock(c)
    du, dv = cfg.grid.desired_px
    # Seabed 5.0 + camera offset + range * sin(depression) below: put the vehicle at capture depth.
    target = box(du, dv - 10, 90, label="sea_urchin")
    probe = CaptureController(FuzzyPolicy(fixed_rules()), cfg)
    theta = probe.depression(dv - 10, VehicleView())
    rng = probe.range_estimate(probe.sanitize(Frame([target], 640, 480, 0, 0))[0])
    floor = 5.0 - cfg.camera_above_center_m + rng * math.sin(theta)
    capture_depth = floor - cfg.mouth_clearance_m - cfg.mouth_below_center_m
    at_depth = VehicleView(capture_depth, 90.0, 0.0)
    phases = [clock.frame([target], vehicle=at_depth) for _ in range(9)]
    names = [p.phase for p in phases]
    order = [n for i, n in enumerate(names) if i == 0 or names[i - 1] != n]
    assert order == ["search", "approach", "align", "absorb"], names
    absorb = phases[-1]
    assert absorb.pump and absorb.axes[0] > 0 and absorb.axes[2] == 0.0
    # The target leaves the view under the bow: that is expected, the run goes on.
    outs = [clock.frame([], vehicle=at_depth) for _ in range(3)]
    assert all(o.phase == "absorb" and o.pump for o in outs)
    c.notify_capture()
    out = clock.frame([], vehicle=at_depth)
    out = clock.frame([], vehicle=at_depth)
    assert out.phase == "search" and out.captured == 1 and not out.pump
    # Searching climbs back up and looks for the next one.
    assert out.axes[2] > 0
    clock.frame([box(200, 150)], vehicle=at_depth)
    assert clock.frame([box(202, 150)], vehicle=at_depth).phase == "approach"
    reasons = [why for *_, why in c.transitions]
    assert "capture confirmed" in reasons


def test_failed_absorption_goes_back_to_search():
    c = controller()
    c.phase, c.phase_since, c.absorb_run_s = "absorb", 0.0, 1.0
    assert c.step(0.5, None, VehicleView(5.0, 90.0, 0.0)).pump
    assert c.step(1.1, None, VehicleView(5.0, 90.0, 0.0)).phase == "confirm"
    out = c.step(2.5, None, VehicleView(5.0, 90.0, 0.0))
    assert out.phase == "search" and not out.pump and c.captured == 0


def test_after_a_capture_the_search_holds_its_altitude_over_the_seabed_not_the_cruise_depth():
    """Cruise 2 m over a 5.5 m seabed: the organisms are too small to detect from 3.5 m up, so
    the search holds search_altitude_m over the seabed once it knows it, climbing or sinking there."""
    c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig())
    c.enable(0.0, VehicleView(2.0, 90.0, 0.0))
    assert c.search_depth(c.seabed.estimate(8)) == pytest.approx(2.0)     # no seabed yet: the cruise depth
    c.seabed.touch(5.5)
    cfg = c.config
    search_depth = 5.5 - cfg.search.search_altitude_m
    assert c.search_depth(c.seabed.estimate(8)) == pytest.approx(search_depth)
    capture_depth = cfg.capture_depth(5.5)
    clock = Clock(c)
    assert clock.frame([], vehicle=VehicleView(capture_depth, 90.0, 0.0)).axes[2] > 0.3     # climbs
    assert clock.frame([], vehicle=VehicleView(search_depth, 90.0, 0.0)).axes[2] == 0.0      # holds
    assert clock.frame([], vehicle=VehicleView(2.5, 90.0, 0.0)).axes[2] < 0                  # sinks back


def test_a_measured_altitude_gives_the_seabed_at_once():
    """With a DVL the floor is the depth plus the transducer's offset and its altitude, as soon as
    the depth is seen to hold (a quarter second)."""
    c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig())
    c.enable(0.0, VehicleView(2.0, 90.0, 0.0))
    clock = Clock(c)
    for _ in range(4):
        clock.frame([], vehicle=VehicleView(2.0, 90.0, 0.0, altitude_m=3.0))
    assert c.seabed.estimate(8) == pytest.approx(2.0 + c.config.altitude_sensor_below_center_m + 3.0)
    for bad in (float("nan"), -1.0, None):
        clock.frame([], vehicle=VehicleView(2.0, 90.0, 0.0, altitude_m=bad))
    assert c.seabed.estimate(8) == pytest.approx(5.127)              # kept: no bad altitude taken


def test_grid_areas():
    g = ImageGrid()
    du, dv = g.desired_px
    assert g.area(du, dv) == "desirable"
    assert g.area(5, 5) == "dangerous" and g.area(635, 240) == "dangerous"
    assert g.area(du, 100) == "approaching"
    assert g.area(80, 200) == "safe"
    assert g.normalised_error(0, 0) == (-1.0, -1.0) and g.normalised_error(640, 480) == (1.0, 1.0)
    assert g.cell(639, 479) == (31, 23)


def test_proportional_baseline_steers_the_same_way():
    p = ProportionalPolicy()
    surge, sway, heave, yaw = p.act(0.5, -0.5)
    assert surge > 0 and sway > 0 and yaw > 0 and heave < 0


def test_a_repeated_message_is_not_a_new_frame():
    c = controller()
    f1 = Frame([box(500, 200)], 640, 480, 0.1, 7, key=("det-a", 7))
    f1_again = Frame([box(500, 200)], 640, 480, 0.1000000001, 7, key=("det-a", 7))
    assert c.step(0.1, f1, VehicleView(5.0, 90.0, 0.0)).phase == "search"
    for t in (0.15, 0.2, 0.25):  # the same message read again at 20 Hz does not acquire the target
        assert c.step(t, f1_again, VehicleView(5.0, 90.0, 0.0)).phase == "search"
    f2 = Frame([box(500, 200)], 640, 480, 0.3, 8, key=("det-a", 8))
    assert c.step(0.3, f2, VehicleView(5.0, 90.0, 0.0)).phase == "approach"


def test_score_hysteresis_acquire_strong_track_weaker():
    c = controller(min_score=0.3, track_score=0.15)
    clock = Clock(c)
    for _ in range(3):  # a weak box never starts an approach
        assert clock.frame([box(500, 200, score=0.2)]).phase == "search"
    clock.frame([box(500, 200, score=0.4)])
    assert clock.frame([box(500, 200, score=0.4)]).phase == "approach"
    out = clock.frame([box(505, 205, score=0.2)])               # the tracked target may dip below 0.3
    assert out.fresh and out.target.score == pytest.approx(0.2)
    out = clock.frame([box(505, 205, score=0.1)])               # but not below the tracking score
    assert not out.fresh


def test_a_weak_box_of_another_class_does_not_take_over_the_track():
    c = controller(min_score=0.5, track_score=0.25)
    clock = Clock(c)
    clock.frame([box(500, 200, label="scallop", score=0.6)])
    assert clock.frame([box(500, 200, label="scallop", score=0.6)]).phase == "approach"
    out = clock.frame([box(420, 150, label="sea_cucumber", score=0.35)])   # a rock 94 px away, scored 0.35
    assert not out.fresh and out.target.label == "scallop"
    out = clock.frame([box(510, 205, label="sea_cucumber", score=0.3)])    # the scallop, its class flipped
    assert out.fresh and out.target.center[0] == pytest.approx(510)
    clock.frame([box(500, 200, label="scallop", score=0.6)])
    out = clock.frame([box(420, 150, label="sea_cucumber", score=0.35), box(510, 205, label="scallop", score=0.3)])
    assert out.fresh and out.target.label == "scallop" and out.target.score == pytest.approx(0.3)
    out = clock.frame([box(420, 150, label="sea_cucumber", score=0.7)])    # strong enough to acquire
    assert out.fresh and out.target.label == "sea_cucumber"


def test_resting_on_the_seabed_measures_the_floor_and_the_vehicle_climbs():
    """Searching with nothing in view the servo sinks; a hull that stops sinking while it
    pushes down rests on the sand, which gives the floor (and the search depth above it)."""
    c = controller()
    clock = Clock(c)
    on_the_sand = VehicleView(5.0, 90.0, 0.0)
    heaves = [clock.tick(0.1, vehicle=on_the_sand).axes[2] for _ in range(50)]   # 5 s
    assert min(heaves) <= -0.5 and c.touchdowns == 0 and c.seabed.estimate(8) is None
    for _ in range(20):                                                          # 2 s more, still 5.0 m
        out = clock.tick(0.1, vehicle=on_the_sand)
    assert c.touchdowns == 1
    assert c.seabed.estimate(8) == pytest.approx(5.0 + c.config.hull_bottom_below_center_m)
    assert out.axes[2] > 0.3                                                     # climbs to search depth


def test_a_vehicle_still_sinking_is_not_on_the_seabed():
    c = controller()
    clock = Clock(c)
    depth = 5.0
    for _ in range(100):
        out = clock.tick(0.1, vehicle=VehicleView(depth, 90.0, 0.0))
        depth += 0.05 * 0.1 if out.axes[2] < 0 else 0.0                          # 5 cm/s down
    assert c.touchdowns == 0


def test_a_touchdown_bounds_a_too_deep_range_estimate():
    from services.fuzzy_servo.controller import SeabedEstimator

    est = SeabedEstimator()
    for _ in range(10):
        est.add(5.0, 1.0, math.radians(30))          # the cue says 5.5 m
    assert est.estimate(8) == pytest.approx(5.5)
    est.touch(5.2)                                     # but the hull rested at 5.2 m
    assert est.estimate(8) == pytest.approx(5.2)
    est.touch(5.8)                                     # a deeper touch does not deepen a shallower cue
    assert est.estimate(8) == pytest.approx(5.5)


def test_a_touchdown_is_forgotten_once_the_hull_goes_below_that_floor():
    c = controller()
    c.seabed.touch(5.1)
    clock = Clock(c)
    clock.tick(0.1, vehicle=VehicleView(4.9, 90.0, 0.0))
    assert c.seabed.contact == pytest.approx(5.1)
    clock.tick(0.1, vehicle=VehicleView(5.1, 90.0, 0.0))     # the hull's bottom at 5.23 m: no floor at 5.1
    assert c.seabed.contact is None


def test_a_target_that_comes_no_nearer_gets_more_surge_and_a_closing_one_does_not():
    """A head current as strong as the rules' surge near the target holds the vehicle still:
    the servo adds surge while the target's image error does not shrink (integral action)."""
    c = controller()
    c.seabed.touch(5.0 + c.config.mouth_clearance_m + c.config.mouth_below_center_m)   # at capture depth
    clock = Clock(c)
    clock.frame([box(320, 200)])
    first = clock.frame([box(320, 200)])
    assert first.phase == "approach" and first.axes[0] > 0
    for _ in range(35):                                   # 3.5 s, the target stays put in the image
        out = clock.frame([box(320, 200)])
    assert c.surge_boost == pytest.approx(c.config.stall_step)
    assert out.axes[0] == pytest.approx(min(1.0, first.axes[0] + c.config.stall_step), abs=0.02)
    for _ in range(60):
        out = clock.frame([box(320, 200)])
    assert c.surge_boost == pytest.approx(3 * c.config.stall_step)

    closing = controller()
    closing.seabed.touch(5.0 + closing.config.mouth_clearance_m + closing.config.mouth_below_center_m)
    clock = Clock(closing)
    for i in range(60):                                   # the target slides down the image: progress
        clock.frame([box(320, 120 + 2 * i)])
    assert closing.surge_boost == 0.0


def test_the_surge_boost_is_earned_only_at_capture_depth_and_ends_with_the_target():
    descending = controller()
    clock = Clock(descending)
    depth = 5.0
    for _ in range(40):                                   # a far target, the vehicle sinking slowly
        out = clock.frame([box(320, 200, size=20.0)], vehicle=VehicleView(depth, 90.0, 0.0))
        depth -= 0.005 * out.axes[2]                        # heave < 0 is down
    assert out.e_d > 0.2 and descending.touchdowns == 0 and descending.surge_boost == 0.0

    c = controller(lost_timeout_s=1.0)
    c.seabed.touch(5.0 + c.config.mouth_clearance_m + c.config.mouth_below_center_m)
    clock = Clock(c)
    for _ in range(40):
        clock.frame([box(320, 200)])
    assert c.surge_boost > 0
    for _ in range(12):
        out = clock.frame([])
    assert out.phase == "search" and c.surge_boost == 0.0


def test_a_target_tracked_only_by_weak_boxes_is_approached_sinking_not_hovering():
    """Boxes under min_score keep the track but give no seabed estimate; the depth was held
    and the vehicle hovered over the target. After approach_descend_after_s it sinks slowly."""
    c = controller(min_score=0.5, track_score=0.25, sticks=None)
    clock = Clock(c)
    clock.frame([box(330, 420, score=0.6)])
    assert clock.frame([box(330, 420, score=0.6)]).phase == "approach"
    depth, heaves = 2.0, []
    for _ in range(50):                                                               # 5 s of weak boxes
        heaves.append(clock.frame([box(330, 420, score=0.35)], vehicle=VehicleView(depth, 90.0, 0.0)).axes[2])
        depth += 0.01 if heaves[-1] < 0 else 0.0                                      # 10 cm/s down
    assert c.seabed.estimate(c.config.seabed_min_samples) is None and c.touchdowns == 0
    assert heaves[:25] == [0.0] * 25                                                  # held for the first 2.5 s
    assert heaves[-1] == pytest.approx(-c.config.approach_descend)                    # then sinking, not hovering
    for _ in range(10):                                                               # strong boxes: an estimate
        out = clock.frame([box(330, 420, score=0.8)], vehicle=VehicleView(depth, 90.0, 0.0))
    assert c.seabed.estimate(c.config.seabed_min_samples) is not None
    assert out.axes[2] != pytest.approx(-c.config.approach_descend)                   # eq. 8 drives the heave again


def test_a_touchdown_bounds_a_measured_floor_that_is_too_deep():
    """An altitude gone stale near the seabed gives a floor below the resting hull: the touch wins."""
    from services.fuzzy_servo.controller import SeabedEstimator

    seabed = SeabedEstimator()
    seabed.measure(7.82)
    assert seabed.estimate(8) == 7.82
    seabed.touch(7.51)
    assert seabed.estimate(8) == 7.51
    seabed.measure(7.40)                  # a shallower measured floor still stands
    assert seabed.estimate(8) == 7.40


def test_a_hull_pressed_on_the_sand_by_the_approachs_small_corrections_finds_the_floor():
    """Over sand that rises towards the target the DVL's last floor (it loses lock within 0.3 m
    of the sand) lies deeper than the sand: eq. 8 then asks for a few centimetres more depth,
    a small downward demand that ALT_HOLD turns into a saturated push and friction into a
    stop. A hull that does not sink under such a demand rests on the seabed: the floor is
    measured there and the push ends."""
    c = controller()
    c.seabed.measure(6.60)                           # 0.2 m below the sand under the hull
    resting = VehicleView(6.27, 90.0, 0.0)            # the hull's bottom at 6.40 m: on the sand
    clock = Clock(c)
    heaves = []
    for _ in range(30):                              # 3 s of frames, the target ahead
        out = clock.frame([box(325, 60, size=24)], vehicle=resting)
        heaves.append(c._commanded_heave)
    assert out.phase == "approach"
    assert min(heaves[:10]) < c.config.contact_heave < 0.0 and max(heaves[:10]) > -0.24   # small pushes
    assert c.touchdowns == 1
    assert c.seabed.estimate(8) == pytest.approx(6.27 + c.config.hull_bottom_below_center_m)
    assert heaves[-1] >= 0.0                          # no longer pushing into the sand
