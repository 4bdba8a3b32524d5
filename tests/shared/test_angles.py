"""The angle wraps: the short way round, in degrees and radians."""

import math

import pytest

from shared.angles import wrap_deg_180, wrap_pi


@pytest.mark.parametrize("angle, wrapped", [
    (0.0, 0.0), (20.0, 20.0), (-20.0, -20.0), (179.0, 179.0), (180.0, -180.0), (-180.0, -180.0),
    (190.0, -170.0), (-190.0, 170.0), (360.0, 0.0), (10.0 - 350.0, 20.0), (350.0 - 10.0, -20.0), (725.0, 5.0),
])
def test_wrap_deg_180_takes_the_short_way(angle, wrapped):
    assert wrap_deg_180(angle) == pytest.approx(wrapped)


@pytest.mark.parametrize("angle", [-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi - 1e-9, math.pi, 4.0, 12.5])
def test_wrap_pi_stays_in_range_and_keeps_the_direction(angle):
    wrapped = wrap_pi(angle)
    assert -math.pi <= wrapped < math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-12)
    assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-12)


def test_the_two_wraps_agree():
    for deg in range(-720, 721, 15):
        assert math.degrees(wrap_pi(math.radians(deg))) == pytest.approx(wrap_deg_180(deg), abs=1e-9)
