"""The simulated DVL (services/simulator/dvl.py) and the position estimate of the in-process World."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.simulator.dvl import DVL, DVLConfig, attitude_rotation
from services.simulator.scene import SceneConfig
from services.simulator.world import World, WorldConfig

FLOOR_M = 10.0


def pings(config: DVLConfig, seed: int, velocity, rotation=np.eye(3), depth_m: float = 8.0,
          n: int = 2000) -> list:
    """n pings of a DVL held at ``velocity`` (body) and ``rotation``, ``FLOOR_M - depth_m`` over the seabed."""
    dvl = DVL(config, np.random.default_rng(seed))
    out = []
    for i in range(n):
        out.append(dvl.update(i * dvl.period_s, np.asarray(velocity, float), rotation, depth_m, FLOOR_M))
    return out


def wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def lawnmower(world: World, duration_s: float, leg_s: float = 8.0, dt: float = 0.05) -> float:
    """ALT_HOLD lawn-mower at full surge: legs of ``leg_s``, 180 deg turns alternately right and left.
    Returns the distance travelled (truth), m."""
    world.arm()
    world.set_mode("ALT_HOLD")
    target, leg_t, turn, travelled = world.heading_deg, 0.0, 1, 0.0
    while world.time_s < duration_s:
        if leg_t >= leg_s:
            target, turn, leg_t = (target + 180.0 * turn) % 360.0, -turn, 0.0
        err = wrap_deg(target - world.heading_deg)
        turning = abs(err) > 10.0
        world.set_pilot_input(0.2 if turning else 1.0, 0.0, 0.0, max(-1.0, min(1.0, err / 30.0)))
        before = world.pose
        world.step(dt)
        travelled += math.hypot(world.pose.north - before.north, world.pose.east - before.east)
        leg_t += 0.0 if turning else dt
    return travelled


def estimate_error(world: World) -> float:
    e, p = world.position_estimate, world.pose
    return math.hypot(e.north_m - p.north, e.east_m - p.east)


# ---------------------------------------------------------------------- the sensor alone

def test_pings_at_10_hz_of_simulated_time():
    world = World(WorldConfig(seed=4, camera=False))
    world.step(10.0)
    assert world.dvl.pings in (100, 101)
    world.step(0.35)
    assert world.dvl.pings in (103, 104, 105)


def test_velocity_noise_and_scale_are_those_written_down():
    config = DVLConfig(dropout_probability=0.0)
    sigma = config.velocity_noise_mps + config.velocity_noise_fraction * 1.0
    scales = []
    for seed in range(8):
        dvl = DVL(config, np.random.default_rng(seed))
        out = pings(config, seed, (1.0, 0.0, 0.0))
        v = np.array([p.velocity_body for p in out])
        assert all(p.locked for p in out)
        # per-ping white noise: sigma per axis (2000 pings: the estimate is within 5 %)
        assert np.std(v, axis=0) == pytest.approx([sigma] * 3, rel=0.08)
        assert abs(v[:, 1].mean()) < 4 * sigma / math.sqrt(len(v))
        # the scale error is fixed for the dive: the mean along x is it
        assert v[:, 0].mean() == pytest.approx(dvl.scale, abs=4 * sigma / math.sqrt(len(v)))
        scales.append(dvl.scale - 1.0)
    # the datasheet's long-term accuracy, +-1.01 %, is two sigma of the per-dive scale error
    assert max(abs(s) for s in scales) < 0.0101 * 1.5 and np.std(scales) > 0.001


def test_altitude_noise_and_range():
    config = DVLConfig(dropout_probability=0.0)
    out = pings(config, 1, (0.0, 0.0, 0.0), depth_m=FLOOR_M - 2.0 - config.mount_body[2])
    alt = np.array([p.altitude_m for p in out])
    assert alt.mean() == pytest.approx(2.0, abs=0.002)
    assert alt.std() == pytest.approx(config.altitude_noise_m + config.altitude_noise_fraction * 2.0, rel=0.08)


@pytest.mark.parametrize("altitude_m, locked, reason", [(0.1, False, "low"), (0.29, False, "low"),
                                                        (0.32, True, ""), (49.0, True, ""), (51.0, False, "high")])
def test_no_lock_close_to_the_seabed_or_beyond_50_m(altitude_m, locked, reason):
    config = DVLConfig(dropout_probability=0.0)
    floor_depth = 60.0
    dvl = DVL(config, np.random.default_rng(0))
    ping = dvl.update(0.0, np.zeros(3), np.eye(3), floor_depth - altitude_m - config.mount_body[2], floor_depth)
    assert (ping.locked, ping.reason) == (locked, reason)
    assert (ping.altitude_m is not None) == locked and (ping.velocity_body is not None) == locked


@pytest.mark.parametrize("roll_deg, pitch_deg, locked", [(0, 0, True), (20, 0, True), (0, -20, True),
                                                         (30, 0, False), (0, 28, False), (-40, 10, False)])
def test_no_lock_when_tilted_too_far(roll_deg, pitch_deg, locked):
    config = DVLConfig(dropout_probability=0.0)
    rot = attitude_rotation(math.radians(roll_deg), math.radians(pitch_deg), 0.3)
    out = pings(config, 0, (0.2, 0.0, 0.0), rotation=rot, depth_m=7.0, n=5)
    assert all(p.locked == locked for p in out)
    if not locked:
        assert {p.reason for p in out} == {"tilt"}


def test_random_dropouts_at_the_configured_rate():
    out = pings(DVLConfig(dropout_probability=0.05), 3, (0.3, 0.0, 0.0), n=4000)
    lost = sum(p.reason == "dropout" for p in out)
    assert 0.035 * 4000 < lost < 0.065 * 4000


# ---------------------------------------------------------------------- the world's estimate

def test_the_dvl_changes_no_other_random_stream():
    runs = []
    for dvl in (True, False):
        world = World(WorldConfig(seed=11, camera=False, currents=True, pushes=True, dvl=dvl))
        world.arm()
        world.set_mode("ALT_HOLD")
        world.set_pilot_input(0.8, 0.2, 0.0, 0.3)
        world.step(8.0)
        runs.append(world)
    with_dvl, without = runs
    assert np.array_equal(with_dvl.snapshot()["position"], without.snapshot()["position"])
    assert np.array_equal(with_dvl.snapshot()["quaternion"], without.snapshot()["quaternion"])
    assert without.position_estimate is None and without.dvl_altitude_m is None and without.dvl is None
    assert with_dvl.position_estimate is not None and with_dvl.position_estimate.source == "dvl"


def test_the_estimate_starts_at_the_true_start_and_follows_the_vehicle():
    world = World(WorldConfig(seed=2, camera=False, start_altitude_m=2.0))
    e, p = world.position_estimate, world.pose
    assert (e.north_m, e.east_m) == (p.north, p.east) and e.valid
    assert e.down_m == pytest.approx(p.depth, abs=0.01)          # from the pressure sensor
    world.arm()
    world.set_mode("ALT_HOLD")
    world.set_pilot_input(1.0, 0.0, 0.0, 0.0)
    world.step(10.0)
    e, p = world.position_estimate, world.pose
    assert math.hypot(p.north - e.north_m, p.east - e.east_m) < 0.2
    assert math.hypot(e.vn_mps, e.ve_mps) == pytest.approx(math.hypot(*world.velocity_ned[:2]), abs=0.03)
    assert e.valid and e.age_s < 0.11
    assert world.dvl_altitude_m == pytest.approx(world.altitude_m - world.config.dvl_config.mount_body[2], abs=0.06)


def test_close_to_the_seabed_the_dvl_loses_lock_and_the_estimate_goes_invalid_then_recovers():
    world = World(WorldConfig(seed=6, camera=False, currents=False, start_altitude_m=0.3))
    world.arm()
    world.set_mode("ALT_HOLD")
    world.step(1.0)
    assert world.dvl_altitude_m is None, "the transducer is 0.17 m over the sand: no lock"
    assert world.position_estimate.valid, "invalid only after 2 s without lock"
    world.step(1.5)
    e = world.position_estimate
    assert not e.valid and e.age_s > 2.0 and e.vn_mps is None
    world.set_pilot_input(0.0, 0.0, 1.0, 0.0)       # climb
    world.step(3.0)
    world.set_pilot_input(0.0, 0.0, 0.0, 0.0)
    world.step(0.5)
    assert world.dvl_altitude_m is not None and world.dvl_altitude_m > 0.3
    assert world.position_estimate.valid


def test_drift_grows_with_the_distance_travelled():
    """Straight runs: the heading error and the scale error turn into an error proportional to the distance."""
    errors_5, errors_20 = [], []
    for seed in range(3):
        # a 30 m cage: 15 m to the net each way, room for a 12 m run from near the centre
        world = World(WorldConfig(seed=seed, camera=False, currents=False, start_heading_deg=45.0,
                                  scene=SceneConfig(cage_size_m=30.0)))
        world.arm()
        world.set_mode("ALT_HOLD")
        world.set_pilot_input(1.0, 0.0, 0.0, 0.0)
        start = world.pose
        for errors, distance in ((errors_5, 4.0), (errors_20, 12.0)):
            while math.hypot(world.pose.north - start.north, world.pose.east - start.east) < distance:
                world.step(0.1)
            errors.append(estimate_error(world))
    assert sum(errors_20) > 2.0 * sum(errors_5), (errors_5, errors_20)
    # within what the heading (~2-3 deg at most) and scale (~1 %) errors allow
    assert max(errors_20) < 0.06 * 12.0


def test_drift_after_a_60_s_lawnmower():
    """The figure docs/simulator.md gives (seeds 0-9: median 0.14 m, max 0.39 m over ~27.5 m)."""
    errors = []
    for seed in (1, 7):
        world = World(WorldConfig(seed=seed, camera=False, currents=True))
        travelled = lawnmower(world, 60.0)
        assert 20.0 < travelled < 35.0
        errors.append(estimate_error(world) / travelled)
    assert max(errors) < 0.03, errors          # a few per cent of the distance at most
    assert max(errors) > 0.002, errors         # and it does drift: not the truth in disguise
