"""ArduSub autopilot emulation: arming, flight modes, pilot input, failsafes, the mode controllers.

What it reproduces from ArduSub 4.x (the behaviour a ground station sees):

* Boots **disarmed in MANUAL** (custom_mode 19). Disarmed, all motors are at 1500 us.
* custom_mode numbers: STABILIZE 0, ACRO 1, ALT_HOLD 2, AUTO 3, GUIDED 4, CIRCLE 7,
  SURFACE 9, POSHOLD 16, MANUAL 19. We fly MANUAL, STABILIZE, ALT_HOLD and SURFACE;
  AUTO, GUIDED, CIRCLE and POSHOLD need a position estimate this vehicle (like the
  DVL-less ROV of paper 002) does not have, and ACRO is not emulated: requests for
  them fail, as ArduSub refuses a mode whose requirements are not met.
* Pilot input (MANUAL_CONTROL x, y, z, r) goes the way ArduSub's joystick.cpp sends it:
  an RC override pulse of 1500 + x * 0.4 * JS_GAIN us for x, y and r (full stick at the
  default gain 0.5: +-200 us), and z * 0.8 * JS_GAIN * JS_THR_GAIN + 1500 - 400 * JS_GAIN
  * JS_THR_GAIN us for the throttle (1300..1700 us), clamped to 1100..1900. Normalised as
  RC_Channel::norm_input does, MANUAL's motors get surge = x/1000 * gain, heave =
  (z-500)/500 * gain and yaw = r/1000 * gain (mode_manual.cpp).
* MANUAL: axes straight to the mixer; with z = 500 the slightly buoyant vehicle rises.
  STABILIZE: roll and pitch levelled; the yaw stick is a yaw-rate demand of
  ACRO_YAW_P (3.375) x the yaw channel's angle in centidegrees (4500 at 1900 us, a dead
  zone of RC4_DZ x gain = 20 us around 1500; Attitude.cpp get_pilot_desired_yaw_rate):
  71.9 deg/s at full stick and gain 0.5. 250 ms after the stick is centred the heading
  is held (mode_stabilize.cpp). ALT_HOLD: STABILIZE plus depth hold; the throttle is a
  climb-rate demand (Attitude.cpp get_pilot_desired_climb_rate): the throttle channel's
  0..1000 control value (RC3 1100..1900 us with its 30 us dead zone), a dead band of
  THR_DZ x gain = 50 around mid stick, and PILOT_SPEED_UP (200 cm/s in SITL's sub.parm)
  / PILOT_SPEED_DN (0: the same) at the ends of the travel: +0.89 / -0.98 m/s at full
  stick with gain 0.5; the demand changes at most at PILOT_ACCEL_Z (200 cm/s/s), and the
  depth is held where the stick returns to the band. SURFACE: climbs at PILOT_SPEED_UP
  until at the surface, then holds there.
* Pilot-input failsafe (FS_PILOT_INPUT = neutral, FS_PILOT_TIMEOUT = 3 s): with no
  MANUAL_CONTROL for the timeout the inputs go neutral.
* GCS failsafe: with neither a GCS heartbeat nor MANUAL_CONTROL for ``gcs_timeout_s``
  (about 6 s as the issue specifies) an armed vehicle disarms.

The controllers are cascaded P/PI loops of the same structure as ArduSub's
(AC_AttitudeControl angle P -> rate PID; AC_PosControl depth P -> climb-rate PI with
the integrator absorbing the buoyancy). Gains are ours, tuned on this model; ArduSub's
defaults assume its 400 Hz loop and real ESC dynamics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.simulator.sensors import SensorReadings
from services.simulator.vehicle import BlueROV2
from shared.angles import wrap_pi

MODE_NUMBERS: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
    "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19,
}
MODE_NAMES: dict[int, str] = {v: k for k, v in MODE_NUMBERS.items()}
FLYABLE_MODES = ("MANUAL", "STABILIZE", "ALT_HOLD", "SURFACE")


class ModeError(ValueError):
    """A mode that does not exist or cannot be entered."""


class ArmingError(RuntimeError):
    """Arming refused by a failing pre-arm check; the message is ArduPilot's "PreArm: ..." text."""


@dataclass
class AutopilotConfig:
    """ArduSub parameters this emulation honours (names in the comments), then our loop gains.

    Defaults are ArduSub 4.7's (ArduSub/Parameters.cpp, config.h, radio.cpp) with SITL's
    Tools/autotest/default_params/sub.parm on top (PILOT_SPEED_UP 200, PILOT_ACCEL_Z 200).
    """

    joystick_gain: float = 0.5          # JS_GAIN_DEFAULT (joystick.cpp: gain at boot)
    joystick_throttle_gain: float = 1.0  # JS_THR_GAIN
    pilot_timeout_s: float = 3.0        # FS_PILOT_TIMEOUT
    pilot_failsafe: bool = True         # FS_PILOT_INPUT (1 = neutral)
    gcs_timeout_s: float = 6.0
    gcs_failsafe: bool = True
    pilot_speed_up_cms: float = 200.0   # PILOT_SPEED_UP (firmware default 500, PILOT_VELZ_MAX; sub.parm 200)
    pilot_speed_dn_cms: float = 0.0     # PILOT_SPEED_DN (0: same as PILOT_SPEED_UP, get_pilot_speed_dn)
    pilot_accel_z_cmss: float = 200.0   # PILOT_ACCEL_Z (firmware default 100; sub.parm 200)
    throttle_deadzone: float = 100.0    # THR_DZ, throttle control units (of 1000) each side of mid stick
    acro_yaw_p: float = 3.375           # ACRO_YAW_P (config.h): yaw stick angle (cdeg) -> rate (cdeg/s)
    rc_throttle_deadzone_us: float = 30.0   # RC3_DZ (radio.cpp set_default_dead_zone)
    rc_yaw_deadzone_us: float = 40.0    # RC4_DZ (radio.cpp set_default_dead_zone)
    rc_min_us: float = 1100.0           # RCn_MIN
    rc_max_us: float = 1900.0           # RCn_MAX
    rc_trim_us: float = 1500.0          # RCn_TRIM (sub.parm: RC3_TRIM 1500)
    heading_capture_s: float = 0.25     # mode_stabilize.cpp: the turn slows this long before the heading is held
    yaw_rate_max: float = math.radians(90.0)   # heading-hold correction limit
    angle_p: float = 6.0                # attitude angle error -> rate demand (1/s)
    rate_p_rp: float = 0.25             # roll/pitch rate error -> normalised moment
    rate_p_yaw: float = 0.6
    rate_i_yaw: float = 0.6
    heading_p: float = 3.0
    depth_p: float = 1.5                # depth error -> climb rate demand (1/s)
    climb_p: float = 2.5                # climb-rate error -> normalised heave
    climb_i: float = 1.2
    surface_depth_m: float = 0.05       # SURFACE mode stops here
    # On-demand refusals (ArduSub behaviours a ground station must cope with):
    prearm_failure: str = ""            # a failing pre-arm check, e.g. "Compass not calibrated"; "" = none
    arming_check: bool = True           # ARMING_CHECK != 0: pre-arm checks run (0 skips them, as ArduPilot)
    refused_modes: tuple[str, ...] = () # flyable modes this vehicle refuses (ArduSub refuses ALT_HOLD
                                        # without a depth sensor, for instance)

    @property
    def pilot_speed_up_mps(self) -> float:
        return self.pilot_speed_up_cms / 100.0

    @property
    def pilot_speed_dn_mps(self) -> float:
        """Attitude.cpp get_pilot_speed_dn: PILOT_SPEED_DN, or PILOT_SPEED_UP when it is 0."""
        return abs(self.pilot_speed_dn_cms or self.pilot_speed_up_cms) / 100.0


# ---------------------------------------------------------------- ArduSub's stick chain
def stick_pulse_us(stick: float, gain: float) -> float:
    """RC override pulse of a MANUAL_CONTROL x, y or r axis (``stick`` = value / 1000).

    joystick.cpp transform_manual_control_to_rc_override: 1500 + value * 0.4 * gain, 1100..1900.
    """
    return min(1900.0, max(1100.0, 1500.0 + stick * 1000.0 * 0.4 * gain))


def throttle_pulse_us(heave: float, gain: float, throttle_gain: float = 1.0) -> float:
    """RC override pulse of MANUAL_CONTROL z (``heave`` = (z - 500) / 500).

    joystick.cpp: z * scale + 1500 - 500 * scale with scale = 0.8 * gain * JS_THR_GAIN, 1100..1900.
    """
    scale = 0.8 * gain * throttle_gain
    z = 500.0 + 500.0 * heave
    return min(1900.0, max(1100.0, z * scale + 1500.0 - 500.0 * scale))


def throttle_control_in(pulse_us: float, c: AutopilotConfig) -> float:
    """The throttle channel's 0..1000 control value (RC_Channel::pwm_to_range_dz, RC3_DZ)."""
    low = c.rc_min_us + c.rc_throttle_deadzone_us
    pulse = min(c.rc_max_us, max(c.rc_min_us, pulse_us))
    return max(0.0, 1000.0 * (pulse - low) / (c.rc_max_us - low))


def pilot_desired_climb_rate_mps(heave: float, c: AutopilotConfig, gain: float) -> float:
    """ALT_HOLD's climb-rate demand for the throttle stick (Attitude.cpp get_pilot_desired_climb_rate).

    The control value's mid stick is RC_Channel::get_control_mid (the pulse halfway between
    RC3_MIN and RC3_MAX); the dead band is THR_DZ x JS gain either side of it; beyond it the
    rate rises linearly to PILOT_SPEED_UP at 1000 and PILOT_SPEED_DN at 0 (mode_althold.cpp
    then constrains it to that range).
    """
    throttle = throttle_control_in(throttle_pulse_us(heave, gain, c.joystick_throttle_gain), c)
    mid = throttle_control_in(0.5 * (c.rc_min_us + c.rc_max_us), c)
    band = min(400.0, max(0.0, c.throttle_deadzone)) * gain
    top, bottom = mid + band, mid - band
    if throttle < bottom:
        rate = c.pilot_speed_dn_mps * (throttle - bottom) / bottom
    elif throttle > top:
        rate = c.pilot_speed_up_mps * (throttle - top) / (1000.0 - top)
    else:
        rate = 0.0
    return min(c.pilot_speed_up_mps, max(-c.pilot_speed_dn_mps, rate))


def pilot_desired_yaw_rate(yaw: float, c: AutopilotConfig, gain: float) -> float:
    """STABILIZE / ALT_HOLD yaw-rate demand [rad/s] for the yaw stick (``yaw`` = r / 1000).

    The yaw channel's angle (RC_Channel::pwm_to_angle_dz_trim: +-4500 cdeg at RC4_MIN/MAX,
    dead zone RC4_DZ x gain around the trim) times ACRO_YAW_P (get_pilot_desired_yaw_rate).
    """
    pulse = min(c.rc_max_us, max(c.rc_min_us, stick_pulse_us(yaw, gain)))
    dead_zone = c.rc_yaw_deadzone_us * gain
    high, low = c.rc_trim_us + dead_zone, c.rc_trim_us - dead_zone
    if pulse > high:
        angle_cd = 4500.0 * (pulse - high) / (c.rc_max_us - high)
    elif pulse < low:
        angle_cd = 4500.0 * (pulse - low) / (low - c.rc_min_us)
    else:
        angle_cd = 0.0
    return math.radians(angle_cd * c.acro_yaw_p / 100.0)


@dataclass
class PilotInput:
    surge: float = 0.0
    sway: float = 0.0
    heave: float = 0.0
    yaw: float = 0.0

    def scaled(self, gain: float) -> np.ndarray:
        return np.array([self.surge, self.sway, self.heave, self.yaw]) * gain


@dataclass
class AutopilotStatus:
    armed: bool
    mode: str
    custom_mode: int
    failsafe: str
    target_depth_m: float | None
    target_heading_deg: float | None


@dataclass
class Autopilot:
    vehicle: BlueROV2
    config: AutopilotConfig = field(default_factory=AutopilotConfig)

    def __post_init__(self) -> None:
        self.armed = False
        self.mode = "MANUAL"
        self.pilot = PilotInput()
        self.last_pilot_s: float | None = None
        self.last_gcs_s: float | None = None
        self.failsafe = ""
        self.target_depth: float | None = None
        self.target_yaw: float | None = None
        self._climb_integrator = 0.0
        self._yaw_integrator = 0.0
        self._climb_demand = 0.0
        self._last_yaw_input_s: float | None = None
        self.axes = np.zeros(6)          # last mixed axis demands (surge sway heave roll pitch yaw)
        self.motor_commands = np.zeros(vehicle_n(self.vehicle))
        self.events: list[str] = []      # STATUSTEXT-worthy events since last drained

    # ------------------------------------------------------------------ commands
    def arm(self, now_s: float, force: bool = False) -> None:
        """Arm, unless a pre-arm check fails (:class:`ArmingError`); ``force`` skips the checks
        (ArduPilot's force-arm, MAV_CMD_COMPONENT_ARM_DISARM param2 = 21196)."""
        c = self.config
        if not self.armed and c.prearm_failure and c.arming_check and not force:
            raise ArmingError(f"PreArm: {c.prearm_failure}")
        if not self.armed:
            self.armed = True
            self.last_gcs_s = now_s
            self._reset_holds()
            self.failsafe = ""
            self.events.append("Arming motors")

    def disarm(self, reason: str = "") -> None:
        if self.armed:
            self.armed = False
            self.events.append("Disarming motors" + (f": {reason}" if reason else ""))
        self.motor_commands = np.zeros_like(self.motor_commands)

    def set_mode(self, mode: str | int) -> None:
        if isinstance(mode, int) or (isinstance(mode, str) and mode.isdigit()):
            number = int(mode)
            if number not in MODE_NAMES:
                raise ModeError(f"custom_mode {number} is not an ArduSub mode")
            name = MODE_NAMES[number]
        else:
            name = str(mode).upper()
            if name not in MODE_NUMBERS:
                raise ModeError(f"unknown mode {mode!r}; ArduSub modes: {', '.join(MODE_NUMBERS)}")
        if name not in FLYABLE_MODES:
            raise ModeError(f"mode {name} needs a position estimate this vehicle does not have")
        if name in self.config.refused_modes:
            raise ModeError(f"mode {name} refused by this vehicle")
        if name != self.mode:
            self.mode = name
            self._reset_holds()
            self.events.append(f"Mode {name}")

    def set_pilot(self, pilot: PilotInput, now_s: float) -> None:
        self.pilot = pilot
        self.last_pilot_s = now_s
        self.last_gcs_s = now_s
        if self.failsafe == "pilot input":
            self.failsafe = ""
            self.events.append("Pilot input restored")

    def gcs_heartbeat(self, now_s: float) -> None:
        self.last_gcs_s = now_s

    @property
    def custom_mode(self) -> int:
        return MODE_NUMBERS[self.mode]

    def status(self) -> AutopilotStatus:
        return AutopilotStatus(self.armed, self.mode, self.custom_mode, self.failsafe,
                               self.target_depth,
                               None if self.target_yaw is None else math.degrees(self.target_yaw) % 360.0)

    def drain_events(self) -> list[str]:
        events, self.events = self.events, []
        return events

    def _reset_holds(self) -> None:
        self.target_depth = None
        self.target_yaw = None
        self._climb_integrator = 0.0
        self._yaw_integrator = 0.0
        self._climb_demand = 0.0
        self._last_yaw_input_s = None

    # ------------------------------------------------------------------ the loop
    def update(self, now_s: float, h: float, sensors: SensorReadings) -> np.ndarray:
        """One control step: failsafes, then the mode's controller; returns motor commands."""
        c = self.config
        if self.armed and c.gcs_failsafe and self.last_gcs_s is not None and now_s - self.last_gcs_s > c.gcs_timeout_s:
            self.failsafe = "gcs"
            self.disarm("GCS failsafe")
        pilot = self.pilot
        if (c.pilot_failsafe and self.armed and self.last_pilot_s is not None
                and now_s - self.last_pilot_s > c.pilot_timeout_s):
            if self.failsafe != "pilot input":
                self.failsafe = "pilot input"
                self.events.append("Lost manual control")
            pilot = PilotInput()
            self.pilot = pilot
        if not self.armed:
            self.axes = np.zeros(6)
            self.motor_commands = np.zeros_like(self.motor_commands)
            return self.motor_commands

        surge, sway, heave, yaw = pilot.scaled(c.joystick_gain)
        roll_cmd = pitch_cmd = 0.0
        yaw_cmd = yaw
        if self.mode != "MANUAL":
            gx, gy, gz = sensors.gyro
            roll_cmd = self._clamp(c.rate_p_rp * (c.angle_p * (0.0 - sensors.roll) - gx))
            pitch_cmd = self._clamp(c.rate_p_rp * (c.angle_p * (0.0 - sensors.pitch) - gy))
            yaw_cmd = self._yaw_control(pilot.yaw, sensors.yaw, gz, now_s, h)
        if self.mode in ("ALT_HOLD", "SURFACE"):
            heave = self._depth_control(pilot.heave, sensors, h)
        self.axes = np.array([surge, sway, heave, roll_cmd, pitch_cmd, yaw_cmd])
        self.motor_commands = self.vehicle.mix(self.axes)
        return self.motor_commands

    @staticmethod
    def _clamp(x: float, limit: float = 1.0) -> float:
        return max(-limit, min(limit, x))

    def _yaw_control(self, stick: float, yaw: float, rate: float, now_s: float, h: float) -> float:
        """Yaw of STABILIZE / ALT_HOLD (mode_stabilize.cpp): a rate demand while the stick is out
        of its dead zone, zero rate for ``heading_capture_s`` after it is centred, then the
        heading of that moment held. A PI rate loop (AC_AttitudeControl's rate PID) follows."""
        c = self.config
        rate_target = pilot_desired_yaw_rate(stick, c, c.joystick_gain)
        if rate_target != 0.0:
            self.target_yaw = None
            self._last_yaw_input_s = now_s
        elif self._last_yaw_input_s is not None and now_s < self._last_yaw_input_s + c.heading_capture_s:
            self.target_yaw = None
        else:
            if self.target_yaw is None:
                self.target_yaw = yaw
            rate_target = self._clamp(c.heading_p * wrap_pi(self.target_yaw - yaw), c.yaw_rate_max)
        error = rate_target - rate
        self._yaw_integrator = self._integrate(self._yaw_integrator, c.rate_p_yaw * error, c.rate_i_yaw * error * h)
        return self._clamp(c.rate_p_yaw * error + self._yaw_integrator)

    def _depth_control(self, stick: float, sensors: SensorReadings, h: float) -> float:
        """Heave of ALT_HOLD / SURFACE (mode_althold.cpp control_depth): the pilot's climb-rate
        demand, or a hold of the depth where the stick came back to the dead band; the demand
        slews at PILOT_ACCEL_Z (AC_PosControl's limit); a PI climb-rate loop follows."""
        c = self.config
        depth = sensors.depth_m
        pilot_rate = pilot_desired_climb_rate_mps(stick, c, c.joystick_gain)
        if self.mode == "SURFACE":
            demand = c.pilot_speed_up_mps if depth > c.surface_depth_m else 0.0
            self.target_depth = None
        elif pilot_rate != 0.0:
            demand = pilot_rate
            self.target_depth = None
        else:
            if self.target_depth is None:
                self.target_depth = depth
            demand = min(c.pilot_speed_up_mps, max(-c.pilot_speed_dn_mps, c.depth_p * (depth - self.target_depth)))
        step = c.pilot_accel_z_cmss / 100.0 * h
        self._climb_demand += min(step, max(-step, demand - self._climb_demand))
        error = self._climb_demand - sensors.climb_mps
        self._climb_integrator = self._integrate(self._climb_integrator, c.climb_p * error, c.climb_i * error * h)
        return self._clamp(c.climb_p * error + self._climb_integrator)

    @staticmethod
    def _integrate(integrator: float, proportional: float, increment: float) -> float:
        """PI integrator with full authority that stops winding up while the output is saturated
        in the direction it would grow (so a thrust-limited climb does not overshoot its stop)."""
        if abs(proportional + integrator) >= 1.0 and increment * (proportional + integrator) > 0:
            return integrator
        return max(-1.0, min(1.0, integrator + increment))


def vehicle_n(vehicle: BlueROV2) -> int:
    return vehicle.n_thrusters
