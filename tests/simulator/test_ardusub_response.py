"""The simulated vehicle answers the sticks as ArduSub 4.7 does (in-process World, deep water).

Each expected value is computed here from ArduSub's source and SITL's parameter defaults,
not from our code:

* joystick.cpp transform_manual_control_to_rc_override: pulse = 1500 + x * 0.4 * JS_GAIN for
  x, y, r; throttle = z * 0.8 * JS_GAIN * JS_THR_GAIN + 1500 - 500 * that scale;
* radio.cpp: RC3_DZ 30 us, RC4_DZ 40 us; RC_Channel.cpp pwm_to_range_dz, get_control_mid and
  pwm_to_angle_dz_trim (integer arithmetic, as the firmware does it);
* Attitude.cpp get_pilot_desired_climb_rate (THR_DZ 100 x gain, PILOT_SPEED_UP 200 from
  Tools/autotest/default_params/sub.parm, PILOT_SPEED_DN 0 = the same) and
  get_pilot_desired_yaw_rate (ACRO_YAW_P 3.375, config.h);
* mode_manual.cpp + AP_Motors6DOF.cpp: MANUAL's motor output, and SITL's own vehicle
  (libraries/SITL/SIM_Submarine.cpp/.h) for the steady dive it gives that output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.simulator.scene import SceneConfig
from services.simulator.world import World, WorldConfig

JS_GAIN = 0.5                 # JS_GAIN_DEFAULT
RC_MIN, RC_MAX, RC_TRIM = 1100, 1900, 1500
RC3_DZ, RC4_DZ = 30, 40       # radio.cpp default dead zones
THR_DZ = 100                  # config.h THR_DZ_DEFAULT
PILOT_SPEED_UP = 200.0        # cm/s, sub.parm
ACRO_YAW_P = 3.375
TOLERANCE = 0.15              # the target: within +-15 % of ArduSub


def throttle_pwm(z: int) -> int:
    scale = 0.8 * JS_GAIN * 1.0
    return min(RC_MAX, max(RC_MIN, int(z * scale + (1500 - 500 * scale))))


def range_control(pwm: int) -> int:
    low = RC_MIN + RC3_DZ
    return (1000 * (pwm - low)) // (RC_MAX - low) if pwm > low else 0


def ardusub_climb_rate_mps(z: int) -> float:
    throttle = range_control(throttle_pwm(z))
    mid = range_control((RC_MIN + RC_MAX) // 2)
    top, bottom = mid + THR_DZ * JS_GAIN, mid - THR_DZ * JS_GAIN
    if throttle < bottom:
        rate = PILOT_SPEED_UP * (throttle - bottom) / bottom
    elif throttle > top:
        rate = PILOT_SPEED_UP * (throttle - top) / (1000.0 - top)
    else:
        rate = 0.0
    return rate / 100.0


def ardusub_yaw_rate_dps(r: int) -> float:
    pwm = min(RC_MAX, max(RC_MIN, int(RC_TRIM + r * 0.4 * JS_GAIN)))
    dz = int(RC4_DZ * JS_GAIN)
    high, low = RC_TRIM + dz, RC_TRIM - dz
    if pwm > high:
        angle_cd = (4500 * (pwm - high)) // (RC_MAX - high)
    elif pwm < low:
        angle_cd = -((4500 * (low - pwm)) // (low - RC_MIN))
    else:
        angle_cd = 0
    return angle_cd * ACRO_YAW_P / 100.0


def sitl_manual_dive_mps(z: int, vertical_thrusters: int = 2) -> float:
    """Steady MANUAL descent of SITL's vectored sub (SIM_Submarine) for throttle stick ``z``.

    mode_manual.cpp: throttle (norm_input + 1) / 2, bidirectional -> the vertical motors'
    output is -norm_input (throttle factor -1, AP_Motors6DOF vectored); pulse 1500 + 400 u;
    SITL thrust = u |u| * 51.48 N each, accelerating frame_property.weight (10.5 kg); drag
    rho * A / 2 * Cd * w^2 with rho 1023.6, Cd_z 2.0, A = pi/4 * (3/4 V)^(2/3), V the 0.2 m
    sphere; buoyancy SIM_BUOYANCY (1 N) over the mass (16.75 kg).
    """
    output = -(throttle_pwm(z) - RC_TRIM) / 400.0
    thrust = vertical_thrusters * output * abs(output) * 51.48
    volume = 4.0 * math.pi * 0.2 ** 3 / 3.0
    mass = volume * 500.0
    area = math.pi / 4.0 * (volume * 3.0 / 4.0) ** (2.0 / 3.0)
    drag_per_w2 = 1023.6 * area / 2.0 * 2.0
    buoyancy_as_thrust = 1.0 / mass * 10.5
    return math.sqrt((thrust - buoyancy_as_thrust) / drag_per_w2)


def deep_world(**kwargs) -> World:
    """Seabed 80 m down, the vehicle 40 m above it: nothing to touch in these runs."""
    kwargs.setdefault("seed", 1)
    world = World(WorldConfig(camera=False, currents=False, scene=SceneConfig(floor_depth_m=80.0),
                              start_altitude_m=40.0, **kwargs))
    world.arm()
    return world


def steady_climb_mps(world: World, settle_s: float = 8.0, window_s: float = 3.0) -> float:
    world.step(settle_s)
    start = world.pose.depth
    world.step(window_s)
    return -(world.pose.depth - start) / window_s


def steady_yaw_rate_dps(world: World, settle_s: float = 5.0, window_s: float = 3.0) -> float:
    world.step(settle_s)
    rates = []
    for _ in range(int(window_s / 0.1)):
        world.step(0.1)
        rates.append(world.vehicle.state.velocity[5])
    return math.degrees(float(np.mean(rates)))


def test_expected_values_are_what_the_firmware_gives():
    # the chain above, spot-checked by hand: full stick 1300/1700 us, control 220/740 around 480
    assert throttle_pwm(0) == 1300 and throttle_pwm(1000) == 1700
    assert range_control(1700) == 740 and range_control(1500) == 480
    assert ardusub_climb_rate_mps(1000) == pytest.approx(0.894, abs=0.001)
    assert ardusub_climb_rate_mps(0) == pytest.approx(-0.977, abs=0.001)
    assert ardusub_climb_rate_mps(575) == 0.0
    assert ardusub_yaw_rate_dps(1000) == pytest.approx(71.9, abs=0.05)
    assert sitl_manual_dive_mps(0) == pytest.approx(0.603, abs=0.002)


def test_manual_full_dive_matches_sitl():
    world = deep_world()
    world.set_mode("MANUAL")
    world.set_pilot_input(0.0, 0.0, -1.0, 0.0)
    world.step(0.5)
    # the motors get what AP_Motors6DOF gives: the verticals at half output (1700 us), nothing else
    vertical = np.abs(world.vehicle.tcm[2]) > 1e-9
    assert np.allclose(np.abs(world.vehicle.commands[vertical]), 0.5, atol=0.02)
    assert np.allclose(world.vehicle.commands[~vertical], 0.0, atol=0.02)
    descent = -steady_climb_mps(world)
    assert descent == pytest.approx(sitl_manual_dive_mps(0), rel=TOLERANCE)


@pytest.mark.parametrize("z", [1000, 0, 750], ids=["full climb", "full descent", "half climb"])
def test_alt_hold_climb_rate_follows_the_stick_as_ardusub(z):
    world = deep_world()
    world.set_mode("ALT_HOLD")
    world.set_pilot_input(0.0, 0.0, (z - 500) / 500.0, 0.0)
    expected = ardusub_climb_rate_mps(z)
    assert abs(expected) > 0.3
    assert steady_climb_mps(world) == pytest.approx(expected, rel=TOLERANCE)


def test_alt_hold_dead_band_holds_depth():
    # z = 575 is inside ArduSub's band (THR_DZ x gain around mid stick): a hold, not a climb
    world = deep_world()
    world.set_mode("ALT_HOLD")
    world.set_pilot_input(0.0, 0.0, 0.15, 0.0)
    world.step(2.0)
    start = world.pose.depth
    world.step(15.0)
    assert ardusub_climb_rate_mps(575) == 0.0
    assert abs(world.pose.depth - start) < 0.05
    # just past the band's top (z = 620) it climbs, slowly
    world.set_pilot_input(0.0, 0.0, 0.24, 0.0)
    assert 0.0 < steady_climb_mps(world) < 0.1


@pytest.mark.parametrize("r", [1000, 500, -1000], ids=["full", "half", "full left"])
def test_stabilize_yaw_rate_follows_acro_yaw_p(r):
    world = deep_world()
    world.set_mode("STABILIZE")
    world.set_pilot_input(0.0, 0.0, 0.0, r / 1000.0)
    expected = ardusub_yaw_rate_dps(r)
    assert abs(expected) > 20.0
    assert steady_yaw_rate_dps(world) == pytest.approx(expected, rel=TOLERANCE)


def test_pilot_speed_up_and_acro_yaw_p_change_the_response():
    world = deep_world()
    world.autopilot.config.pilot_speed_up_cms = 50.0     # as PARAM_SET PILOT_SPEED_UP 50 does
    world.set_mode("ALT_HOLD")
    world.set_pilot_input(0.0, 0.0, 1.0, 0.0)
    assert steady_climb_mps(world) == pytest.approx(0.5 * 210 / 470, rel=TOLERANCE)
    world.set_pilot_input(0.0, 0.0, -1.0, 0.0)           # PILOT_SPEED_DN 0: the same limit down
    assert steady_climb_mps(world) == pytest.approx(-0.5 * 210 / 430, rel=TOLERANCE)
    world.autopilot.config.acro_yaw_p = 2.0
    world.set_pilot_input(0.0, 0.0, 0.0, 1.0)
    assert steady_yaw_rate_dps(world) == pytest.approx(ardusub_yaw_rate_dps(1000) * 2.0 / ACRO_YAW_P, rel=TOLERANCE)
