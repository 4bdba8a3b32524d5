"""Solid net walls and seabed: the hull cannot pass through them, and each new contact is one event."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.simulator.contact import Solids, Surface, cage_surfaces, hull_reach
from services.simulator.scene import SceneConfig
from services.simulator.vehicle import VehicleState
from services.simulator.world import World, WorldConfig


def hull_gaps(world: World) -> np.ndarray:
    """Gap between the hull box and each surface (net N, S, E, W, seabed), m."""
    return world._solids.gaps(world.vehicle.state.position, world.vehicle.rotation())


def fly(world: World, seconds: float, surge=0.0, sway=0.0, heave=0.0, yaw=0.0) -> float:
    """Hold the sticks for ``seconds`` of simulated time; the smallest hull gap seen."""
    smallest = math.inf
    for _ in range(round(seconds / 0.01)):
        world.set_pilot_input(surge, sway, heave, yaw)
        world.step(0.01)
        smallest = min(smallest, float(hull_gaps(world).min()))
    return smallest


def test_full_surge_into_the_net_for_20_s_stays_inside_the_cage_and_is_one_contact():
    # 30 deg off the wall's normal: it hits, then scrapes along the net for the rest of the 20 s
    # (from 4 m west of the centre line: at ~0.35 m/s along the net it does not reach the corner)
    world = World(WorldConfig(seed=4, camera=False, currents=True, start_position_ne=(4.0, -4.0),
                              start_heading_deg=30.0, joystick_gain=1.0))   # full stick is full thrust
    world.arm()
    world.set_mode("STABILIZE")
    half = world.scene.half_size
    smallest = fly(world, 20.0, surge=1.0)
    assert smallest > -1e-9                                     # never through a wall or the seabed
    assert abs(world.pose.north) < half and abs(world.pose.east) < half
    assert hull_gaps(world)[0] < 0.01                          # pressed on the north net, not stopped short
    contacts = world.pop_contacts()
    assert world.contacts == 1 and [c.surface for c in contacts] == ["net_north"]
    hit = contacts[0]
    assert 0.3 < hit.normal_speed_mps < 1.5 and hit.count == 1
    assert hit.position_m[0] == pytest.approx(half) and hit.stamp_ns > world.config.epoch_ns
    assert world.pop_contacts() == []


def test_scraping_along_the_net_is_slowed_by_friction_but_not_stopped():
    world = World(WorldConfig(seed=4, camera=False, currents=False, start_position_ne=(4.0, 0.0),
                              start_heading_deg=30.0))
    world.arm()
    world.set_mode("STABILIZE")
    fly(world, 8.0, surge=1.0)
    east0 = world.pose.east
    fly(world, 4.0, surge=1.0)
    along = (world.pose.east - east0) / 4.0
    free = world.vehicle.steady_surge_speed(world.autopilot.config.joystick_gain) * math.sin(math.radians(30))
    assert 0.02 < along < free, (along, free)


def test_a_push_away_from_the_net_still_moves_the_vehicle_away():
    world = World(WorldConfig(seed=4, camera=False, currents=False, start_position_ne=(6.0, 0.0),
                              start_heading_deg=0.0))
    world.arm()
    world.set_mode("STABILIZE")
    fly(world, 6.0, surge=1.0)
    pressed = world.pose.north
    world.push((-40.0, 0.0, 0.0), duration_s=0.3)
    fly(world, 1.0)
    assert world.pose.north < pressed - 0.1


def test_a_hard_descent_onto_the_seabed_never_goes_below_it_and_is_one_contact():
    world = World(WorldConfig(seed=2, camera=False, currents=True, start_altitude_m=2.0,
                              scene=SceneConfig(floor_depth_m=6.0)))
    world.arm()
    world.set_mode("MANUAL")
    smallest = fly(world, 15.0, heave=-1.0)            # full down: it lands at ~0.5 m/s and stays pressed
    assert smallest > -1e-9
    bottom = world.pose.depth + world.vehicle.hull_half_extents[2]
    assert bottom == pytest.approx(6.0, abs=0.02)      # resting on the sand
    contacts = world.pop_contacts()
    assert [c.surface for c in contacts] == ["seabed"] and world.contacts == 1
    assert contacts[0].normal_speed_mps > 0.3 and contacts[0].position_m[2] == pytest.approx(6.0)
    # lifting off 30 cm and landing again is a second contact
    fly(world, 2.0, heave=1.0)
    assert world.altitude_m > 0.127 + 0.05
    fly(world, 6.0, heave=-1.0)
    assert [c.surface for c in world.pop_contacts()] == ["seabed"] and world.contacts == 2


def corner_speeds_into(solids: Solids, state: VehicleState, normal) -> np.ndarray:
    v, w = state.velocity[:3], state.velocity[3:]
    return np.array([np.dot(normal, v + np.cross(w, r)) for r in solids.corners])


def test_an_inelastic_contact_removes_only_the_motion_into_the_surface():
    mass_inv = np.linalg.inv(np.diag([20.0, 20.0, 30.0, 0.4, 0.4, 0.6]))
    net = [Surface("net_north", (1.0, 0.0, 0.0), 1.0)]
    half = np.array([0.2, 0.3, 0.1])
    # square on, without friction: the motion into the net stops, the rest is untouched
    slippery = Solids(net, half, 0.0, mass_inv)
    state = VehicleState(position=np.array([0.85, 0.0, 3.0]), velocity=np.array([0.6, 1.0, 0.0, 0, 0, 0]))
    touches = slippery.resolve(state, np.eye(3), 0.01)
    assert len(touches) == 1 and touches[0].normal_speed_mps == pytest.approx(0.6)
    assert state.position[0] == pytest.approx(0.8)                      # back on the net
    assert state.velocity == pytest.approx([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], abs=1e-6)
    assert touches[0].point_ned == pytest.approx((1.0, 0.0, 3.0))
    # with friction the slide along the net loses friction x the normal impulse (Coulomb)
    rough = Solids(net, half, 0.5, mass_inv)
    state = VehicleState(position=np.array([0.85, 0.0, 3.0]), velocity=np.array([0.6, 1.0, 0.0, 0, 0, 0]))
    rough.resolve(state, np.eye(3), 0.01)
    assert state.velocity == pytest.approx([0.0, 1.0 - 0.5 * 0.6, 0.0, 0.0, 0.0, 0.0], abs=1e-6)
    # a yawing hull that meets the net with a corner: no corner moves into the net afterwards
    state = VehicleState(position=np.array([0.85, 0.0, 3.0]), velocity=np.array([0.3, 0.0, 0.0, 0, 0, 0.8]))
    rough.resolve(state, np.eye(3), 0.01)
    assert corner_speeds_into(rough, state, [1.0, 0.0, 0.0]).max() < 1e-6
    # moving away from the wall while touching it: nothing is taken
    state = VehicleState(position=np.array([0.81, 0.0, 3.0]), velocity=np.array([-0.3, 0.4, 0, 0, 0, 0]))
    rough.resolve(state, np.eye(3), 0.01)
    assert state.velocity[:2] == pytest.approx([-0.3, 0.4])


def test_the_hull_reaches_further_when_it_is_turned():
    half = np.array([0.2285, 0.2875, 0.127])
    north = np.array([1.0, 0.0, 0.0])
    assert hull_reach(np.eye(3), half, north) == pytest.approx(0.2285)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    yawed = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert hull_reach(yawed, half, north) == pytest.approx(0.2285 * c + 0.2875 * s)
    assert [s.name for s in cage_surfaces(15.0, 5.0)] == ["net_north", "net_south", "net_east", "net_west", "seabed"]


def test_the_geometry_is_settable_and_impossible_starts_are_refused():
    world = World(WorldConfig(seed=1, camera=False, start_depth_m=2.5,
                              scene=SceneConfig(floor_depth_m=9.0, cage_size_m=6.0)))
    assert world.scene.floor_depth_m == 9.0 and world.pose.depth == 2.5 and world.altitude_m == pytest.approx(6.5)
    assert world.surfaces[0].offset == 3.0
    high = World(WorldConfig(seed=1, camera=False, start_altitude_m=8.0, scene=SceneConfig(floor_depth_m=9.0)))
    assert high.altitude_m == pytest.approx(8.0)                   # no cap at 3.5 m
    bad = [
        (dict(start_depth_m=9.5), "into the seabed"),
        (dict(start_depth_m=8.95), "into the seabed"),             # the hull's bottom is 0.127 m below its centre
        (dict(start_depth_m=-1.0), ">= 0"),
        (dict(start_altitude_m=10.0), "above the surface"),
        (dict(start_altitude_m=0.0), "> 0"),
        (dict(start_altitude_m=float("nan")), "finite"),
        (dict(start_position_ne=(2.9, 0.0)), "north wall"),
    ]
    for fields, message in bad:
        with pytest.raises(ValueError, match=message):
            World(WorldConfig(seed=1, camera=False, scene=SceneConfig(floor_depth_m=9.0, cage_size_m=6.0), **fields))
    with pytest.raises(ValueError, match="seabed depth"):
        World(WorldConfig(camera=False, scene=SceneConfig(floor_depth_m=-2.0)))
    with pytest.raises(ValueError, match="cage size"):
        World(WorldConfig(camera=False, scene=SceneConfig(cage_size_m=1.0)))
