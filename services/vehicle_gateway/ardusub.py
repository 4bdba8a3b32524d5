"""ArduSub facts the gateway depends on, as plain functions and tables (no bus, no sockets).

Checked against ArduSub 4.7 behaviour (see docs/vehicle_gateway.md):

* ``custom_mode`` numbers: STABILIZE 0, ACRO 1, ALT_HOLD 2, AUTO 3, GUIDED 4,
  CIRCLE 7, SURFACE 9, POSHOLD 16, MANUAL 19, MOTOR_DETECT 20, SURFTRAK 21.
  pymavlink's ``mode_mapping_sub`` lacks the last ones, so the table is ours.
* MANUAL_CONTROL: x (surge), y (sway), r (yaw) in -1000..1000, z (heave /
  throttle) in 0..1000 with 500 neutral; ArduSub obeys it only from the system
  id in its ``SYSID_MYGCS`` parameter (255 by default).
* Depth: ALT_HOLD reads the pressure sensor; the EKF altitude published in
  VFR_HUD / GLOBAL_POSITION_INT stays 0 until the estimator has an origin, so
  until then depth is computed from SCALED_PRESSURE2 (the external pressure
  sensor, Bar30 on a BlueROV2) as hydrostatic depth, ``d = (p - p0) / (rho g)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.schemas import Command

ARDUSUB_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "CIRCLE": 7,
    "SURFACE": 9,
    "POSHOLD": 16,
    "MANUAL": 19,
    "MOTOR_DETECT": 20,
    "SURFTRAK": 21,
}
ARDUSUB_MODE_NAMES: dict[int, str] = {number: name for name, number in ARDUSUB_MODES.items()}

GRAVITY = 9.80665
WATER_DENSITY = {"fresh": 997.0, "sea": 1025.0}
STANDARD_SURFACE_PRESSURE_HPA = 1013.25

MANUAL_AXIS_MAX = 1000
MANUAL_Z_NEUTRAL = 500


def mode_number(name: str) -> int:
    """The ``custom_mode`` of an ArduSub mode name (case-insensitive); ValueError if unknown."""
    key = name.strip().upper()
    if key not in ARDUSUB_MODES:
        raise ValueError(f"unknown ArduSub mode {name!r}; known: {', '.join(ARDUSUB_MODES)}")
    return ARDUSUB_MODES[key]


def mode_name(number: int) -> str:
    return ARDUSUB_MODE_NAMES.get(int(number), f"MODE_{int(number)}")


def water_density(value: str | float) -> float:
    """``fresh`` (997 kg/m^3), ``sea`` (1025 kg/m^3) or a number in kg/m^3."""
    if isinstance(value, str) and value.strip().lower() in WATER_DENSITY:
        return WATER_DENSITY[value.strip().lower()]
    density = float(value)
    if not (900.0 <= density <= 1100.0):
        raise ValueError(f"water density {density} kg/m^3 is not water (fresh 997, sea 1025)")
    return density


def depth_from_pressure(press_abs_hpa: float, surface_hpa: float, density: float) -> float | None:
    """Hydrostatic depth in metres, positive down: ``(p - p0) * 100 / (rho * g)`` with
    pressures in hPa (1 hPa = 100 Pa). None for a non-finite or absurd reading."""
    if not (math.isfinite(press_abs_hpa) and math.isfinite(surface_hpa)) or press_abs_hpa <= 0.0:
        return None
    depth = (press_abs_hpa - surface_hpa) * 100.0 / (density * GRAVITY)
    if not -50.0 <= depth <= 11_000.0:
        return None
    return depth


def _axis(value: float) -> float:
    """One command axis made safe for the wire: NaN/inf become 0 (neutral), the rest
    is clamped to [-1, 1]. The bus already rejects such values; this guards what the
    gateway computes itself (hold controllers)."""
    if not math.isfinite(value):
        return 0.0
    return max(-1.0, min(1.0, float(value)))


@dataclass(frozen=True)
class ManualControl:
    """The MANUAL_CONTROL fields the gateway sends."""

    x: int
    y: int
    z: int
    r: int
    buttons: int = 0

    @property
    def is_neutral(self) -> bool:
        return self.x == 0 and self.y == 0 and self.r == 0 and self.z == MANUAL_Z_NEUTRAL


NEUTRAL = ManualControl(0, 0, MANUAL_Z_NEUTRAL, 0, 0)


def to_manual_control(command: Command | None, buttons: int = 0) -> ManualControl:
    """Map a normalised command to ArduSub's MANUAL_CONTROL ranges.

    surge, sway, yaw: [-1, 1] -> [-1000, 1000]; heave (up +): [-1, 1] -> z in
    [0, 1000] with 500 neutral (ArduSub's z is throttle: above 500 climbs).
    ``None`` (no valid command) is neutral on every axis.
    """
    if command is None:
        return ManualControl(0, 0, MANUAL_Z_NEUTRAL, 0, buttons)
    x = round(_axis(command.surge) * MANUAL_AXIS_MAX)
    y = round(_axis(command.sway) * MANUAL_AXIS_MAX)
    r = round(_axis(command.yaw) * MANUAL_AXIS_MAX)
    z = MANUAL_Z_NEUTRAL + round(_axis(command.heave) * MANUAL_Z_NEUTRAL)
    return ManualControl(x, y, max(0, min(1000, z)), r, buttons & 0xFFFF)


def heading_from_yaw(yaw_rad: float) -> float:
    """Compass heading in [0, 360) from ATTITUDE.yaw (radians, -pi..pi, clockwise +)."""
    heading = math.degrees(yaw_rad) % 360.0
    return 0.0 if heading >= 360.0 else heading
