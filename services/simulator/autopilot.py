"""ArduSub autopilot emulation: arming, flight modes, pilot input, failsafes, the mode controllers.

What it reproduces from ArduSub 4.x (the behaviour a ground station sees):

* Boots **disarmed in MANUAL** (custom_mode 19). Disarmed, all motors are at 1500 us.
* custom_mode numbers: STABILIZE 0, ACRO 1, ALT_HOLD 2, AUTO 3, GUIDED 4, CIRCLE 7,
  SURFACE 9, POSHOLD 16, MANUAL 19. We fly MANUAL, STABILIZE, ALT_HOLD and SURFACE;
  AUTO, GUIDED, CIRCLE and POSHOLD need a position estimate this vehicle (like the
  DVL-less ROV of paper 002) does not have, and ACRO is not emulated: requests for
  them fail, as ArduSub refuses a mode whose requirements are not met.
* Pilot input (MANUAL_CONTROL x, y, z, r) is scaled by the joystick gain (ArduSub's
  JS_GAIN_DEFAULT, 0.5: full stick gives half thrust) into the normalised axes
  surge = x/1000, sway = y/1000, heave = (z-500)/500, yaw = r/1000.
* MANUAL: axes straight to the mixer; with z = 500 the slightly buoyant vehicle rises.
  STABILIZE: roll and pitch levelled, yaw stick is a yaw-rate demand, and the heading is
  held when the yaw stick is centred. ALT_HOLD: STABILIZE plus depth hold; throttle
  outside the dead zone (THR_DZ, 10 % of travel) is a climb-rate demand up to
  PILOT_SPEED_UP/DN (0.5 m/s), and the depth is held where the stick is released.
  SURFACE: climbs at full PILOT_SPEED_UP until at the surface, then holds there.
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


def wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass
class AutopilotConfig:
    joystick_gain: float = 0.5          # JS_GAIN_DEFAULT
    pilot_timeout_s: float = 3.0        # FS_PILOT_TIMEOUT
    pilot_failsafe: bool = True         # FS_PILOT_INPUT (1 = neutral)
    gcs_timeout_s: float = 6.0
    gcs_failsafe: bool = True
    throttle_dead_zone: float = 0.1     # THR_DZ as a fraction of the stick travel
    pilot_speed_mps: float = 0.5        # PILOT_SPEED_UP / PILOT_SPEED_DN
    yaw_rate_max: float = math.radians(90.0)
    angle_p: float = 6.0                # attitude angle error -> rate demand (1/s)
    rate_p_rp: float = 0.25             # roll/pitch rate error -> normalised moment
    rate_p_yaw: float = 0.6
    rate_i_yaw: float = 0.3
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
            yaw_cmd = self._yaw_control(pilot.yaw, sensors.yaw, gz, h)
        if self.mode in ("ALT_HOLD", "SURFACE"):
            heave = self._depth_control(pilot.heave, sensors, h)
        self.axes = np.array([surge, sway, heave, roll_cmd, pitch_cmd, yaw_cmd])
        self.motor_commands = self.vehicle.mix(self.axes)
        return self.motor_commands

    @staticmethod
    def _clamp(x: float, limit: float = 1.0) -> float:
        return max(-limit, min(limit, x))

    def _yaw_control(self, stick: float, yaw: float, rate: float, h: float) -> float:
        c = self.config
        if abs(stick) > 0.02:
            rate_target = stick * c.yaw_rate_max
            self.target_yaw = None
        else:
            if self.target_yaw is None:
                # capture once the turn has slowed, as ArduSub does after the stick is centred
                if abs(rate) > math.radians(5.0):
                    rate_target = 0.0
                    return self._clamp(c.rate_p_yaw * (rate_target - rate))
                self.target_yaw = yaw
                self._yaw_integrator = 0.0
            rate_target = c.heading_p * wrap_pi(self.target_yaw - yaw)
            rate_target = self._clamp(rate_target, c.yaw_rate_max)
        error = rate_target - rate
        if self.target_yaw is not None:
            self._yaw_integrator = self._clamp(self._yaw_integrator + c.rate_i_yaw * error * h, 0.2)
        return self._clamp(c.rate_p_yaw * error + self._yaw_integrator)

    def _depth_control(self, stick: float, sensors: SensorReadings, h: float) -> float:
        c = self.config
        depth = sensors.depth_m
        if self.mode == "SURFACE":
            climb_target = c.pilot_speed_mps if depth > c.surface_depth_m else 0.0
            self.target_depth = None
        elif abs(stick) > c.throttle_dead_zone:
            span = (abs(stick) - c.throttle_dead_zone) / (1.0 - c.throttle_dead_zone)
            climb_target = math.copysign(span, stick) * c.pilot_speed_mps
            self.target_depth = None
        else:
            if self.target_depth is None:
                self.target_depth = depth
            climb_target = self._clamp(c.depth_p * (depth - self.target_depth), c.pilot_speed_mps)
        error = climb_target - sensors.climb_mps
        self._climb_integrator = self._clamp(self._climb_integrator + c.climb_i * error * h, 0.5)
        return self._clamp(c.climb_p * error + self._climb_integrator)


def vehicle_n(vehicle: BlueROV2) -> int:
    return vehicle.n_thrusters
