"""Physics and autopilot behaviour through the in-process World API."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.simulator.environment import PushConfig
from services.simulator.vehicle import BlueROV2
from services.simulator.world import World, WorldConfig


def make_world(**kwargs) -> World:
    kwargs.setdefault("camera", False)
    kwargs.setdefault("currents", False)
    kwargs.setdefault("seed", 5)
    return World(WorldConfig(**kwargs))


def test_idle_disarmed_vehicle_settles_level_and_rises_slowly():
    world = make_world()
    start = world.pose.depth
    world.step(20.0)
    pose = world.pose
    assert abs(pose.roll) < math.radians(1) and abs(pose.pitch) < math.radians(1)
    climb = -world.velocity_ned[2]
    assert 0.02 < climb < 0.10, "slightly positive buoyancy: a slow rise with no thrust"
    assert pose.depth < start - 0.4
    assert np.all(world.vehicle.commands == 0.0)


def test_idle_in_alt_hold_stays_put():
    world = make_world()
    world.arm()
    world.set_mode("ALT_HOLD")
    world.step(2.0)
    depth = world.pose.depth
    world.step(20.0)
    assert abs(world.pose.depth - depth) < 0.05
    assert np.linalg.norm(world.velocity_ned) < 0.03


@pytest.mark.parametrize("frame", ["heavy", "standard"])
def test_surge_reaches_the_steady_speed_of_the_frame(frame):
    world = make_world(frame=frame)
    world.arm()
    world.set_mode("ALT_HOLD")
    world.set_pilot_input(1.0, 0.0, 0.0, 0.0)
    world.step(15.0)
    expected = world.vehicle.steady_surge_speed(world.autopilot.config.joystick_gain)
    surge = world.vehicle.state.velocity[0]
    assert 0.4 < expected < 0.9
    assert surge == pytest.approx(expected, rel=0.05)
    # full gain: faster, bounded by the T200's 30 N
    assert BlueROV2(frame).steady_surge_speed(1.0) > expected


def test_alt_hold_holds_depth_and_recovers_from_a_push_within_3_s():
    world = make_world(currents=True)
    world.arm()
    world.set_mode("ALT_HOLD")
    world.step(3.0)
    target = world.autopilot.target_depth
    errors = []
    for _ in range(100):
        world.step(0.1)
        errors.append(world.pose.depth - target)
    assert max(abs(e) for e in errors) < 0.05
    world.push((0.0, 0.0, 150.0), duration_s=0.4)     # a hard downward shove: 60 N s
    peak = 0.0
    for _ in range(30):
        world.step(0.1)
        peak = max(peak, world.pose.depth - target)
    assert peak > 0.08, "the push must actually displace the vehicle"
    assert abs(world.pose.depth - target) < 0.05, "back within 5 cm 3 s after the push"
    for _ in range(20):
        world.step(0.1)
        assert abs(world.pose.depth - target) < 0.05


def test_stabilize_holds_heading_within_2_deg_in_a_current():
    world = make_world(currents=True, seed=9)
    world.arm()
    world.set_mode("STABILIZE")
    world.step(2.0)
    heading = math.degrees(world.pose.yaw)
    worst = 0.0
    for _ in range(150):
        world.step(0.1)
        error = (math.degrees(world.pose.yaw) - heading + 180) % 360 - 180
        worst = max(worst, abs(error))
    assert worst < 2.0
    assert abs(world.pose.roll) < math.radians(2) and abs(world.pose.pitch) < math.radians(2)


def test_manual_and_stabilize_rise_with_neutral_throttle_only_alt_hold_holds():
    for mode, rises in (("MANUAL", True), ("STABILIZE", True), ("ALT_HOLD", False)):
        world = make_world()
        world.arm()
        world.set_mode(mode)
        world.set_pilot_input(0, 0, 0, 0)
        world.step(2.0)
        depth = world.pose.depth
        world.step(10.0)
        if rises:
            assert depth - world.pose.depth > 0.3, mode
        else:
            assert abs(depth - world.pose.depth) < 0.05, mode


def test_pilot_axes_move_the_vehicle_the_right_way():
    for axis, check in ((0, lambda w, v: v[0] > 0.2), (1, lambda w, v: v[1] > 0.15)):
        world = make_world()
        world.arm()
        world.set_mode("ALT_HOLD")
        command = [0.0, 0.0, 0.0, 0.0]
        command[axis] = 1.0
        world.set_pilot_input(*command)
        world.step(5.0)
        assert check(world, world.vehicle.state.velocity), axis
    world = make_world()
    world.arm()
    world.set_mode("ALT_HOLD")
    depth = world.pose.depth
    world.set_pilot_input(0, 0, -1.0, 0)
    world.step(3.0)
    assert world.pose.depth > depth + 0.5
    world.set_pilot_input(0, 0, 1.0, 0)
    world.step(4.0)
    assert world.pose.depth < depth
    heading = world.pose.yaw
    world.set_pilot_input(0, 0, 0, 0.5)
    world.step(1.0)
    assert 0.3 < (world.pose.yaw - heading) % (2 * math.pi) < math.pi, "positive yaw turns clockwise"


def test_same_seed_and_inputs_give_the_same_trajectory_bit_for_bit():
    def run(camera: bool):
        world = World(WorldConfig(seed=11, currents=True, pushes=True, camera=camera,
                                  push=PushConfig(rate_per_min=30.0)))
        world.arm()
        world.set_mode("STABILIZE")
        trace = []
        for k in range(300):
            world.set_pilot_input(math.sin(k / 30), 0.3, math.cos(k / 50) * 0.5, 0.2)
            world.set_pump(k % 50 < 25)
            world.step(0.05)
            if camera and k % 20 == 0:
                world.render()
            trace.append(np.concatenate([world.vehicle.state.position, world.vehicle.state.quaternion,
                                         world.vehicle.state.velocity]))
        return np.array(trace), world.pushes.count

    a, pushes_a = run(camera=False)
    b, pushes_b = run(camera=False)
    c, _ = run(camera=True)
    assert pushes_a == pushes_b and pushes_a > 0
    assert np.array_equal(a, b)
    assert np.array_equal(a, c), "rendering must not change the trajectory"
    other = World(WorldConfig(seed=12, camera=False))
    assert other.scene.floor_depth_m != World(WorldConfig(seed=11, camera=False)).scene.floor_depth_m


def test_scene_is_the_net_cage_with_organisms_at_real_sizes():
    world = make_world(seed=21)
    scene = world.scene
    assert 4.0 <= scene.floor_depth_m <= 8.0
    org = scene.organisms
    assert len(org) > 30
    assert np.all(np.abs(org.position) <= 7.5)
    for index, (lo, hi) in enumerate(((0.10, 0.25), (0.05, 0.10), (0.06, 0.12))):
        lengths = org.length[org.label_index == index]
        assert lengths.size > 0 and lengths.min() >= lo - 1e-9 and lengths.max() <= hi + 1e-9
    assert (org.buried > 0).any() and len(scene.distractors.kind) > 100
    same = make_world(seed=21).scene
    assert np.array_equal(same.organisms.position, org.position)


def _place_over_first_organism(world: World) -> int:
    org = world.scene.organisms
    i = 0
    mouth = np.array(world.config.capture_mouth_body)
    world.vehicle.state.position = np.array([org.position[i, 0] - mouth[0], org.position[i, 1] - mouth[1],
                                             world.scene.floor_depth_m - 0.30])
    world.vehicle.state.quaternion = np.array([1.0, 0.0, 0.0, 0.0])
    world.vehicle.state.velocity = np.zeros(6)
    return int(org.object_id[i])


def test_capture_pump_on_over_an_organism_gives_exactly_one_event():
    world = make_world(seed=4)
    object_id = _place_over_first_organism(world)
    before = world.remaining
    world.arm()
    world.set_mode("ALT_HOLD")
    world.set_pump(True)
    world.step(2.0)
    events = world.pop_captures()
    ids = [e.object_id for e in events]
    assert ids.count(object_id) == 1
    assert len(events) == before - world.remaining
    assert events[0].label in ("sea_cucumber", "sea_urchin", "scallop") and events[0].by == "simulator"
    world.step(2.0)
    assert object_id not in [e.object_id for e in world.pop_captures()]
    assert object_id not in [b.object_id for b in world.truth_boxes()]


def test_capture_pump_off_gives_none():
    world = make_world(seed=4)
    _place_over_first_organism(world)
    before = world.remaining
    world.arm()
    world.set_mode("ALT_HOLD")
    world.step(3.0)
    assert world.pop_captures() == []
    assert world.remaining == before


def test_bad_input_is_refused_clearly_and_the_vehicle_stays_controllable():
    world = make_world()
    world.arm()
    world.set_mode("ALT_HOLD")
    for bad in ((float("nan"), 0, 0, 0), (0, float("inf"), 0, 0), ("fast", 0, 0, 0)):
        with pytest.raises(ValueError):
            world.set_pilot_input(*bad)
    with pytest.raises(ValueError):
        world.step(float("nan"))
    with pytest.raises(ValueError):
        world.set_mode("AUTO")
    with pytest.raises(ValueError):
        world.set_mode("WARP")
    world.set_pilot_input(5.0, -7.0, 0, 0)          # out of range: clamped to full stick
    assert world.autopilot.pilot.surge == 1.0 and world.autopilot.pilot.sway == -1.0
    world.step(3.0)
    assert world.vehicle.state.velocity[0] > 0.2
    assert world.mode == "ALT_HOLD" and world.armed
