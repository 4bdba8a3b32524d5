"""A Water Linked DVL A50-like Doppler velocity log and the dead reckoning ArduSub does with it.

**The sensor** (:class:`DVL`). Numbers from the Water Linked DVL A50 datasheet (rev. 2023),
where it gives them, and our stated choices where it does not:

* ping rate: the A50 pings at 4-15 Hz depending on altitude (faster close to the bottom);
  we ping at a fixed ``rate_hz`` = 10 Hz of simulated time;
* velocity over ground in the sensor's (= the body's, FRD) frame. Datasheet: long-term
  accuracy +-1.01 %, resolution 0.1 mm/s. We model the 1.01 % as a per-dive scale error
  drawn once, N(0, 0.5 %) (so +-1.01 % is two sigma), and the per-ping noise as white,
  ``velocity_noise_mps`` = 2 mm/s per axis plus ``velocity_noise_fraction`` = 0.1 % of the
  speed: a little above the datasheet's 0.1 cm/s, honest for single 10 Hz pings;
* altitude (the vertical distance from the transducer to the seabed), 1 cm + 0.5 % of the
  range white noise (the datasheet gives no altitude accuracy; this is our choice);
* the transducer sits under the frame, ``mount_body`` = (0, 0, 0.127) m below the centre
  (the Heavy frame's bottom, ``BlueROV2Params.height_m`` / 2);
* lock: the datasheet's range is 0.05-50 m; we are conservative near the seabed (the beams
  do not lock below ``min_altitude_m`` = 0.3 m, where real units lose the bottom over
  sand clouds and organisms), lose the bottom beyond ``max_altitude_m`` = 50 m, and when
  tilted so far that the 22.5 deg beams miss the seabed (``max_tilt_deg`` = 25 deg of roll
  or pitch). A ping also fails at random with ``dropout_probability`` = 1 %.

**The estimate** (:class:`DeadReckoner`), as ArduSub's EKF3 uses a DVL (BlueOS's DVL driver
sends VISION_POSITION_DELTA / velocity to EK3 with ``EK3_SRC1_VELXY`` = 6, ExternalNav):
every locked ping's body velocity is rotated into NED with the autopilot's attitude
estimate and integrated; depth comes from the pressure sensor, not the DVL. The heading
estimate's error, besides the compass's white noise, is what a calibrated compass near
thrusters and a battery leaves (our choices; a calibrated BlueROV2 is within a few degrees):
a per-dive bias N(0, 1 deg), a one-cycle deviation with heading (residual hard iron:
amplitude N(0, 1.5 deg), random phase: it does not cancel on the opposite legs of a
lawn-mower) and a slow random walk (0.05 deg/sqrt(s), the EKF's yaw wander between compass
corrections). With the DVL's scale error they make the estimate drift with the distance
travelled, as a dead-reckoned DVL does. Between pings the last NED velocity is held; when no ping has
locked for ``hold_s`` = 0.5 s the estimate stops moving (no velocity source), and after
``invalid_after_s`` = 2 s it is reported invalid (ArduSub then stops sending
LOCAL_POSITION_NED). The origin is the world's NED origin; the estimate starts at the
vehicle's true start position (the pilot set the origin from a known launch point).

The random draws come from a generator of their own (``World`` spawns it separately), so
turning the DVL on or off never changes the scene, the currents or any other sensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class DVLConfig:
    rate_hz: float = 10.0
    velocity_noise_mps: float = 0.002
    velocity_noise_fraction: float = 0.001
    scale_error_sigma: float = 0.005
    heading_bias_sigma_deg: float = 1.0
    heading_deviation_sigma_deg: float = 1.5
    heading_walk_deg_per_sqrt_s: float = 0.05
    altitude_noise_m: float = 0.01
    altitude_noise_fraction: float = 0.005
    mount_body: tuple[float, float, float] = (0.0, 0.0, 0.127)
    min_altitude_m: float = 0.3
    max_altitude_m: float = 50.0
    max_tilt_deg: float = 25.0
    dropout_probability: float = 0.01
    hold_s: float = 0.5
    invalid_after_s: float = 2.0


@dataclass(frozen=True)
class DVLPing:
    """One ping: ``locked`` False when the beams found no bottom (then no velocity, no altitude)."""

    time_s: float
    locked: bool
    velocity_body: tuple[float, float, float] | None = None   # m/s, FRD
    altitude_m: float | None = None                         # transducer to seabed, vertical
    reason: str = ""                                        # why not locked: low, high, tilt, dropout


class DVL:
    """The sensor: call :meth:`update` every physics step; it pings at ``rate_hz`` of simulated time."""

    def __init__(self, config: DVLConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.scale = 1.0 + float(rng.standard_normal()) * config.scale_error_sigma
        self.period_s = 1.0 / config.rate_hz
        self.next_ping_s = 0.0
        self.last: DVLPing | None = None
        self.pings = 0
        self.locked_pings = 0

    def due(self, time_s: float) -> bool:
        return time_s + 1e-9 >= self.next_ping_s

    def update(self, time_s: float, velocity_body: np.ndarray, rotation: np.ndarray, depth_m: float,
               floor_depth_m: float) -> DVLPing | None:
        """The ping made now, if one is due (else None). ``rotation`` is body->NED (truth)."""
        if not self.due(time_s):
            return None
        # stay on the ping grid so the rate is exact on average
        self.next_ping_s = max(self.next_ping_s + self.period_s, time_s)
        ping = self._ping(time_s, velocity_body, rotation, depth_m, floor_depth_m)
        self.last = ping
        self.pings += 1
        self.locked_pings += ping.locked
        return ping

    def _ping(self, time_s: float, velocity_body: np.ndarray, rotation: np.ndarray, depth_m: float,
              floor_depth_m: float) -> DVLPing:
        c, rng = self.config, self.rng
        # draw every ping's random numbers whatever the outcome: the stream stays aligned
        dropout, alt_noise = rng.random(), rng.standard_normal()
        vel_noise = rng.standard_normal(3)
        transducer_depth = depth_m + float(rotation[2] @ np.asarray(c.mount_body))
        altitude = floor_depth_m - transducer_depth
        roll = math.degrees(math.atan2(float(rotation[2, 1]), float(rotation[2, 2])))
        pitch = math.degrees(-math.asin(max(-1.0, min(1.0, float(rotation[2, 0])))))
        if altitude < c.min_altitude_m:
            return DVLPing(time_s, False, reason="low")
        if altitude > c.max_altitude_m:
            return DVLPing(time_s, False, reason="high")
        if abs(roll) > c.max_tilt_deg or abs(pitch) > c.max_tilt_deg:
            return DVLPing(time_s, False, reason="tilt")
        if dropout < c.dropout_probability:
            return DVLPing(time_s, False, reason="dropout")
        v = np.asarray(velocity_body, float)
        speed = float(np.linalg.norm(v))
        sigma = c.velocity_noise_mps + c.velocity_noise_fraction * speed
        measured = v * self.scale + vel_noise * sigma
        altitude_measured = altitude + alt_noise * (c.altitude_noise_m + c.altitude_noise_fraction * altitude)
        return DVLPing(time_s, True, tuple(float(x) for x in measured), max(0.0, float(altitude_measured)))


def attitude_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body (FRD) -> NED rotation from ZYX Euler angles (rad)."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), \
        math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


@dataclass(frozen=True)
class Estimate:
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float | None
    ve_mps: float | None
    vd_mps: float | None
    valid: bool
    age_s: float


class DeadReckoner:
    """Integrates DVL velocity rotated by the attitude estimate; depth from the pressure sensor."""

    def __init__(self, config: DVLConfig, rng: np.random.Generator, start_north_m: float,
                 start_east_m: float, start_down_m: float) -> None:
        self.config = config
        self.rng = rng
        self.heading_bias_rad = math.radians(float(rng.standard_normal()) * config.heading_bias_sigma_deg)
        self.deviation_rad = math.radians(float(rng.standard_normal()) * config.heading_deviation_sigma_deg)
        self.deviation_phase = float(rng.uniform(0.0, 2.0 * math.pi))
        self.north_m = float(start_north_m)
        self.east_m = float(start_east_m)
        self.down_m = float(start_down_m)
        self.vd_mps = 0.0
        self.velocity_ne: tuple[float, float] | None = None
        # the start position is known (the origin was set from the launch point): a fix at t = 0
        self.last_fix_s = 0.0
        self.time_s = 0.0
        self._walked_to_s = 0.0

    def fuse(self, ping: DVLPing, roll: float, pitch: float, yaw: float) -> None:
        """A ping: the heading error walks; a locked one gives the NED velocity with the estimated
        attitude (its heading in error)."""
        elapsed = max(0.0, ping.time_s - self._walked_to_s)
        self._walked_to_s = ping.time_s
        walk = math.radians(self.config.heading_walk_deg_per_sqrt_s) * math.sqrt(elapsed)
        self.heading_bias_rad += float(self.rng.standard_normal()) * walk
        if not ping.locked or ping.velocity_body is None:
            return
        rot = attitude_rotation(roll, pitch, yaw + self.heading_error_rad(yaw))
        v_ned = rot @ np.asarray(ping.velocity_body)
        self.velocity_ne = (float(v_ned[0]), float(v_ned[1]))
        self.last_fix_s = ping.time_s

    def heading_error_rad(self, yaw: float) -> float:
        """The heading estimate's error at heading ``yaw``: bias + walk + one-cycle deviation."""
        return self.heading_bias_rad + self.deviation_rad * math.sin(yaw + self.deviation_phase)

    def predict(self, h: float, time_s: float, depth_m: float, climb_mps: float) -> None:
        """Advance by ``h``: hold the last velocity for ``hold_s`` after the last fix, then stop."""
        self.time_s = time_s
        self.down_m = float(depth_m)
        self.vd_mps = -float(climb_mps)
        if self.velocity_ne is None:
            return
        if time_s - self.last_fix_s > self.config.hold_s:
            self.velocity_ne = None
            return
        self.north_m += self.velocity_ne[0] * h
        self.east_m += self.velocity_ne[1] * h

    @property
    def age_s(self) -> float:
        return max(0.0, self.time_s - self.last_fix_s)

    @property
    def valid(self) -> bool:
        return self.age_s <= self.config.invalid_after_s

    def estimate(self) -> Estimate:
        vel = self.velocity_ne
        return Estimate(self.north_m, self.east_m, self.down_m, vel[0] if vel else None, vel[1] if vel else None,
                        self.vd_mps if vel else None, self.valid, self.age_s)
