"""The servo's seabed: a measured altitude, the range cue and a touchdown, and how they bound each other."""

from __future__ import annotations

import pytest

from services.fuzzy_servo.controller import CaptureController, FuzzyPolicy, SeabedEstimator, ServoConfig, VehicleView
from services.fuzzy_servo.rules import RuleSet


def test_a_touchdown_bounds_a_measured_floor_that_is_too_deep():
    seabed = SeabedEstimator()
    seabed.measure(7.86)            # read while descending: too deep
    assert seabed.estimate(8) == pytest.approx(7.86)
    seabed.touch(7.50)              # the hull rests on the sand at 7.50
    assert seabed.estimate(8) == pytest.approx(7.50)
    seabed.measure(7.48)            # a later, steady measurement above the contact wins
    assert seabed.estimate(8) == pytest.approx(7.48)


def run(controller: CaptureController, depths: list[float], altitude: float, dt: float = 0.05) -> None:
    for i, depth in enumerate(depths):
        controller.step(i * dt, None, VehicleView(depth_m=depth, heading_deg=0.0, altitude_m=altitude))


def test_the_floor_is_measured_only_while_the_depth_changes_slowly():
    config = ServoConfig()
    controller = CaptureController(FuzzyPolicy(RuleSet.load_or_default(None)), config)
    controller.enable(0.0, VehicleView(depth_m=5.0))
    # descending at 1 m/s with an altitude that lags: no measurement is taken
    run(controller, [5.0 + 0.05 * i for i in range(20)], altitude=1.5)
    assert controller.seabed.measured is None
    # holding depth: the measurement is depth + the sensor's offset + the altitude
    run(controller, [6.0] * 20, altitude=1.2)
    assert controller.seabed.measured == pytest.approx(6.0 + config.altitude_sensor_below_center_m + 1.2)
