"""The servo's output stage: its heave and yaw demands mapped past ArduSub's stick dead zones.

ArduSub reads a heave or yaw stick near centre as "hold": in ALT_HOLD the throttle's dead band
is THR_DZ x JS gain control units either side of mid stick (Attitude.cpp
get_pilot_desired_climb_rate), and in STABILIZE / ALT_HOLD the yaw channel's dead zone is
RC4_DZ x JS gain microseconds around its trim (RC_Channel::pwm_to_angle_dz_trim). A pilot's
hand, or a ground station's joystick curve, puts a small demand just past the band; a
controller that sends it as it is gets nothing back. With ArduSub 4.7's defaults (THR_DZ 100,
RC3_DZ 30 us, RC4_DZ 40 us, RC 1100..1900 us, JS_THR_GAIN 1) the bands, in MANUAL_CONTROL stick
units, do not depend on the joystick gain (the pulse per unit stick and the dead zone both
scale with it):

* heave: THR_DZ control units of the throttle's 1000 over (RC3_MAX - RC3_MIN - RC3_DZ) = 770 us,
  i.e. 100 x 0.77 us = 77 us of the throttle's +-400 us per unit stick x JS_THR_GAIN
  (joystick.cpp: z x 0.8 x gain), each side: 0.1925;
* yaw: RC4_DZ (40 us) of the 400 us per unit stick (joystick.cpp: r x 0.4 x gain): 0.1;
* sway: no dead zone in ArduSub (the lateral channel's norm_input goes to the mixer,
  mode_althold.cpp), but the thrusters have one: the T200's ESC gives no thrust within 28 us of
  1500 us (Blue Robotics' T200 data, as in services/simulator/vehicle.py). A lateral stick s
  drives the horizontal thrusters at s x JS_GAIN (mixing factor 1, AP_Motors6DOF vectored
  frame), i.e. 1500 + 400 s JS_GAIN us (calc_thrust_to_pwm): nothing below
  28 / (400 x 0.5) = 0.14 at the default JS_GAIN 0.5. The fuzzy rules' sway corrections near a
  target are mostly 0.02-0.12: without the map none of them moved the vehicle. Surge keeps its
  stick as demanded: the absorption run and the dead reckoner are calibrated on it.

``past_dead_band`` maps a demand ``d`` in [-1, 1] to ``sign(d) (band + (1 - band) |d|)``: the
demand's share of the rate ArduSub gives beyond the band. Below ``ramp`` it fades linearly to
zero, so that a neutral demand stays neutral and the map is continuous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# ArduSub 4.7 parameter defaults (Parameters.cpp, radio.cpp set_default_dead_zone).
THR_DZ = 100.0                    # throttle dead zone, control units of 1000 (each side of mid)
RC3_DZ_US = 30.0
RC4_DZ_US = 40.0
RC_MIN_US, RC_MAX_US = 1100.0, 1900.0
JS_THR_GAIN = 1.0
JS_GAIN = 0.5                     # JS_GAIN_DEFAULT (joystick.cpp), the gain at boot
ESC_DEAD_BAND_US = 28.0           # T200 + Basic ESC: no thrust within this of 1500 us


def heave_dead_band(thr_dz: float = THR_DZ, rc3_dz_us: float = RC3_DZ_US, js_thr_gain: float = JS_THR_GAIN) -> float:
    """ALT_HOLD's throttle dead band as a MANUAL_CONTROL heave fraction ((z - 500) / 500)."""
    us_per_control_unit = (RC_MAX_US - RC_MIN_US - rc3_dz_us) / 1000.0
    return thr_dz * us_per_control_unit / (400.0 * js_thr_gain)


def yaw_dead_band(rc4_dz_us: float = RC4_DZ_US) -> float:
    """The yaw channel's dead zone as a MANUAL_CONTROL r fraction (r / 1000)."""
    return rc4_dz_us / 400.0


def thruster_dead_band(js_gain: float = JS_GAIN, esc_dead_band_us: float = ESC_DEAD_BAND_US) -> float:
    """A horizontal axis's stick below which its thrusters stay inside the ESC's dead band."""
    return esc_dead_band_us / (400.0 * js_gain)


def past_dead_band(demand: float, band: float, ramp: float = 0.02) -> float:
    """``demand`` in [-1, 1] mapped to a stick just past a dead band of half-width ``band``."""
    if not math.isfinite(demand):
        return 0.0
    d = max(-1.0, min(1.0, demand))
    if band <= 0.0:
        return d
    mapped = band + (1.0 - band) * abs(d)
    if abs(d) < ramp:
        mapped *= abs(d) / ramp
    return math.copysign(mapped, d)


@dataclass
class StickMap:
    """The dead bands the servo's output stage steps over (``None`` disables the map: sticks
    as demanded). ``heave`` and ``yaw`` in MANUAL_CONTROL stick units."""

    heave: float = heave_dead_band()
    yaw: float = yaw_dead_band()
    surge: float = 0.0
    sway: float = thruster_dead_band()

    def apply(self, surge: float, sway: float, heave: float, yaw: float) -> tuple[float, float, float, float]:
        return (past_dead_band(surge, self.surge), past_dead_band(sway, self.sway),
                past_dead_band(heave, self.heave), past_dead_band(yaw, self.yaw))
