"""The servo's measured seabed: the DVL's altitude is taken only while the depth holds."""

from __future__ import annotations

import pytest

from services.fuzzy_servo.controller import CaptureController, FuzzyPolicy, ServoConfig, VehicleView
from services.fuzzy_servo.rules import RuleSet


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
