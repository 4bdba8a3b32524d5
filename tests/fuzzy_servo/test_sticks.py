"""The servo's output stage against the simulated ArduSub stick chain and thrusters."""

import math

import numpy as np
import pytest

from services.fuzzy_servo.controller import CaptureController, FuzzyPolicy, Frame, ServoConfig, VehicleView
from services.fuzzy_servo.rules import fixed_rules
from services.fuzzy_servo.sticks import StickMap, heave_dead_band, past_dead_band, thruster_dead_band, yaw_dead_band
from services.simulator.autopilot import AutopilotConfig, pilot_desired_climb_rate_mps, pilot_desired_yaw_rate
from services.simulator.vehicle import BlueROV2, t200_thrust


def test_the_bands_are_where_the_simulated_ardusub_starts_to_answer():
    c = AutopilotConfig()
    for sign in (-1.0, 1.0):
        band = heave_dead_band()
        assert pilot_desired_climb_rate_mps(sign * (band - 0.002), c, c.joystick_gain) == 0.0
        assert pilot_desired_climb_rate_mps(sign * (band + 0.005), c, c.joystick_gain) * sign > 0.0
        band = yaw_dead_band()
        assert pilot_desired_yaw_rate(sign * (band - 0.002), c, c.joystick_gain) == 0.0
        assert pilot_desired_yaw_rate(sign * (band + 0.005), c, c.joystick_gain) * sign > 0.0
    rov = BlueROV2()
    band = thruster_dead_band(c.joystick_gain)
    sway = lambda s: float((rov.tcm @ t200_thrust(rov.mix(np.array([0, s * c.joystick_gain, 0, 0, 0, 0]))))[1])
    assert sway(band - 0.002) == 0.0 and sway(band + 0.005) > 0.0


def test_past_dead_band_keeps_neutral_ends_and_order():
    band = 0.19
    assert past_dead_band(0.0, band) == 0.0
    assert past_dead_band(1.0, band) == pytest.approx(1.0) and past_dead_band(-1.0, band) == pytest.approx(-1.0)
    assert past_dead_band(-0.05, band) == pytest.approx(-(band + (1 - band) * 0.05))
    assert past_dead_band(math.nan, band) == 0.0 and past_dead_band(5.0, band) == pytest.approx(1.0)
    demands = np.linspace(-1.0, 1.0, 2001)
    mapped = np.array([past_dead_band(d, band) for d in demands])
    assert np.all(np.diff(mapped) >= 0.0)                     # monotone ...
    assert np.max(np.abs(np.diff(mapped))) < 0.2              # ... and continuous at zero (a ramp, no jump)
    assert past_dead_band(0.3, 0.0) == 0.3


def test_the_servo_sends_its_small_corrections_past_the_bands():
    """A target a little to the right: the rules ask for a small yaw and sway; with the output
    stage the sticks leave ArduSub's yaw dead zone and the ESC dead band, without it they do not."""
    outs = {}
    for name, sticks in (("map", StickMap()), ("raw", None)):
        c = CaptureController(FuzzyPolicy(fixed_rules()), ServoConfig(sticks=sticks))
        c.enable(0.0, VehicleView(5.0, 90.0, 0.0))
        for k in range(3):
            box = dict(x_min=370.0, y_min=380.0, x_max=390.0, y_max=400.0, label="scallop", score=0.9)
            out = c.step(0.1 * (k + 1), Frame([type("B", (), box)()], 640, 480, 0.1 * (k + 1), k), VehicleView(5.0, 90.0, 0.0))
        assert out.phase in ("approach", "align")
        outs[name] = out.axes
    raw, mapped = outs["raw"], outs["map"]
    assert 0.02 < raw[3] < yaw_dead_band() and 0.02 < raw[1] < thruster_dead_band(), raw
    assert mapped[3] > yaw_dead_band() and mapped[1] > thruster_dead_band()
    assert mapped[0] == raw[0]                                 # surge as demanded (the run is calibrated on it)
