"""Angle wrapping shared by the services: one definition of "the short way round".

Headings are compass degrees (clockwise +, as ArduSub's ATTITUDE.yaw and VFR_HUD.heading);
yaw angles are radians. A difference of two headings is wrapped so that a controller turns
the short way: 350 deg to 10 deg is +20, not -340.
"""

from __future__ import annotations

import math


def wrap_deg_180(angle_deg: float) -> float:
    """An angle (difference) in degrees wrapped to [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


def wrap_pi(angle_rad: float) -> float:
    """An angle (difference) in radians wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi
