"""The vehicle's state as read from its MAVLink stream (pure: messages in, fields out).

Depth source, in order (ArduSub 4.7 behaviour, see :mod:`.ardusub`):

1. the EKF altitude (GLOBAL_POSITION_INT.relative_alt, else VFR_HUD.alt; negative
   below the surface) — but only once it is known to be valid: the estimator has
   an origin (GPS_GLOBAL_ORIGIN or HOME_POSITION seen) or it has reported a
   non-zero altitude. Before that ArduSub reports exactly 0 whatever the depth.
2. the external pressure sensor (SCALED_PRESSURE2.press_abs, hPa) as hydrostatic
   depth with the configured water density and surface pressure.

Position (the autopilot's estimate, LOCAL_POSITION_NED: ArduSub sends it only while its EKF
has a horizontal position, e.g. from a DVL) and altitude above the seabed (DISTANCE_SENSOR with
orientation 25 = MAV_SENSOR_ROTATION_PITCH_270, or RANGEFINDER: the down-facing rangefinder
ArduSub forwards, which a DVL feeds). Their age is vehicle time (the newest ``time_boot_ms``
on the link minus the message's own) plus the host time since that newest message, so that
a silent link ages them too: older than :data:`POSITION_STALE_S` (1 s) the position is
reported ``valid=False`` and the altitude dropped, older than :data:`POSITION_DROP_S` (5 s)
the position is dropped (None). ArduSub does not say which sensor its EKF uses: the source is
"dvl" once a down-facing rangefinder has been seen on the link (a DVL is both), else
"unknown". NaN, infinite or out-of-range fields are dropped and counted (``bad_values``).

The vehicle clock: ``time_boot_ms`` of every message that carries it (ATTITUDE,
GLOBAL_POSITION_INT, SCALED_PRESSURE2, SYSTEM_TIME ...) is the autopilot's boot clock
(``boot_time_s``, Telemetry.vehicle_time_s). SYSTEM_TIME.time_unix_usec, when the
autopilot knows the time (ArduPilot's AP_RTC, set from a GPS or a ground station; the
simulator's simulated epoch), places it on the Unix epoch: :meth:`VehicleState.stamp_ns`
is the telemetry's stamp on the vehicle clock. Without it, the host's wall clock at the
first boot-time reading is taken as the epoch once (a vehicle runs in real time).

Also: a second MANUAL_CONTROL / RC_CHANNELS_OVERRIDE source seen on the link
(:class:`SecondSourceDetector`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from services.vehicle_gateway.ardusub import depth_from_pressure, heading_from_yaw, mode_name
from shared.schemas import PositionEstimate, finite_or_none

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_SENSOR_ROTATION_PITCH_270 = 25   # DISTANCE_SENSOR.orientation of a down-facing sensor
POSITION_STALE_S = 1.0               # older: position valid=False, altitude None
POSITION_DROP_S = 5.0                # older: position None
MAV_STATE = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
             6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}


@dataclass
class VehicleState:
    """Fields of :class:`~shared.schemas.Telemetry` that come from the vehicle."""

    water_density: float = 997.0
    surface_pressure_hpa: float = 1013.25
    vehicle_system: int = 0
    armed: bool = False
    custom_mode: int = -1
    system_status: str = ""
    roll_rad: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None
    heading_deg: float | None = None
    battery_v: float | None = None
    battery_pct: float | None = None
    pressure_depth_m: float | None = None
    altitude_depth_m: float | None = None
    altitude_valid: bool = False
    heartbeats: int = 0
    bad_values: int = 0
    updates: int = 0
    # position and altitude with the vehicle clock they were stamped with (see the module docstring)
    local_position: tuple[float, ...] | None = None   # x, y, z, vx, vy, vz (NED, m and m/s)
    local_position_boot_ms: int = 0
    rangefinder_m: float | None = None
    rangefinder_boot_ms: int = 0
    rangefinder_down_seen: bool = False
    clock_boot_ms: int = 0               # the newest time_boot_ms on the link
    clock_rx: float = 0.0                # host time it arrived
    boot_time_s: float | None = None           # newest time_boot_ms, s
    unix_at_boot_ns: int | None = None         # SYSTEM_TIME: the Unix time at boot
    assumed_unix_at_boot_ns: int | None = None  # without SYSTEM_TIME: host wall clock at the first reading

    def stamp_ns(self) -> int | None:
        """Now on the vehicle clock in ns since the Unix (or simulated) epoch; None before any boot time."""
        if self.boot_time_s is None:
            return None
        epoch = self.unix_at_boot_ns if self.unix_at_boot_ns is not None else self.assumed_unix_at_boot_ns
        return None if epoch is None else epoch + round(self.boot_time_s * 1e9)

    def _boot_clock(self, msg: Any, wall_ns: int) -> None:
        boot_ms = getattr(msg, "time_boot_ms", None)
        if not isinstance(boot_ms, int) or boot_ms <= 0:
            return
        boot_s = boot_ms / 1000.0
        if self.boot_time_s is not None and boot_s < self.boot_time_s - 5.0:  # rebooted: a new epoch
            self.unix_at_boot_ns = self.assumed_unix_at_boot_ns = self.boot_time_s = None
        if self.assumed_unix_at_boot_ns is None:
            self.assumed_unix_at_boot_ns = wall_ns - boot_ms * 1_000_000
        if msg.get_type() == "SYSTEM_TIME" and msg.time_unix_usec > 0:
            self.unix_at_boot_ns = msg.time_unix_usec * 1000 - boot_ms * 1_000_000
        self.boot_time_s = boot_s if self.boot_time_s is None else max(self.boot_time_s, boot_s)

    @property
    def ardusub_mode(self) -> str:
        return "UNKNOWN" if self.custom_mode < 0 else mode_name(self.custom_mode)

    @property
    def depth(self) -> tuple[float | None, str]:
        """(depth in m positive down, source) with the source rule of the module docstring."""
        if self.altitude_valid and self.altitude_depth_m is not None:
            return self.altitude_depth_m, "altitude"
        if self.pressure_depth_m is not None:
            return self.pressure_depth_m, "pressure"
        return None, "none"

    def update(self, msg: Any, now: float | None = None, wall_ns: int | None = None) -> bool:
        """Fold one message in; True if a Telemetry field changed kind of message (publish).
        ``now``: host monotonic time of arrival (ages the position on a silent link);
        ``wall_ns``: the host's wall clock now (the epoch of a vehicle that reports none)."""
        kind = msg.get_type()
        now = time.monotonic() if now is None else now
        if kind != "HEARTBEAT" and (not self.vehicle_system or msg.get_srcSystem() == self.vehicle_system):
            self._note_vehicle_clock(msg, now)
            self._boot_clock(msg, time.time_ns() if wall_ns is None else wall_ns)
        if kind == "HEARTBEAT":
            if self.vehicle_system and msg.get_srcSystem() != self.vehicle_system:
                return False
            if msg.type == 6 or msg.autopilot == 8:  # MAV_TYPE_GCS / MAV_AUTOPILOT_INVALID: not the vehicle
                return False
            self.vehicle_system = msg.get_srcSystem()
            self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = int(msg.custom_mode)
            self.system_status = MAV_STATE.get(int(msg.system_status), str(msg.system_status))
            self.heartbeats += 1
        elif self.vehicle_system and msg.get_srcSystem() != self.vehicle_system:
            return False  # another system's telemetry (a companion, a second vehicle) is not ours
        elif kind == "ATTITUDE":
            roll, pitch, yaw = finite_or_none(msg.roll), finite_or_none(msg.pitch), finite_or_none(msg.yaw)
            if roll is None or pitch is None or yaw is None:
                self.bad_values += 1
                return False
            self.roll_rad, self.pitch_rad, self.yaw_rad = roll, pitch, yaw
            self.heading_deg = heading_from_yaw(yaw)
        elif kind == "SCALED_PRESSURE2":
            press = finite_or_none(msg.press_abs)
            depth = depth_from_pressure(press, self.surface_pressure_hpa, self.water_density) if press else None
            if depth is None:
                self.bad_values += 1
                return False
            self.pressure_depth_m = depth
        elif kind == "GLOBAL_POSITION_INT":
            self._altitude(msg.relative_alt / 1000.0)
        elif kind == "VFR_HUD":
            self._altitude(finite_or_none(msg.alt))
        elif kind in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
            if not self.altitude_valid:
                # The altitude we hold was read before the origin: it is the estimator's
                # meaningless 0. Keep the pressure depth until a fresh altitude arrives.
                self.altitude_depth_m = None
            self.altitude_valid = True
        elif kind == "SYS_STATUS":
            if msg.voltage_battery not in (0, 0xFFFF):
                self.battery_v = msg.voltage_battery / 1000.0
            if 0 <= msg.battery_remaining <= 100:
                self.battery_pct = float(msg.battery_remaining)
        elif kind == "SYSTEM_TIME":
            pass  # the vehicle clock only (above)
        elif kind == "BATTERY_STATUS":
            if 0 <= msg.battery_remaining <= 100:
                self.battery_pct = float(msg.battery_remaining)
        elif kind == "LOCAL_POSITION_NED":
            return self._local_position(msg)
        elif kind == "DISTANCE_SENSOR":
            if msg.orientation != MAV_SENSOR_ROTATION_PITCH_270:
                return False   # a forward or upward sensor says nothing about the seabed
            valid = 0 < msg.current_distance and msg.min_distance <= msg.current_distance <= msg.max_distance
            return self._rangefinder(msg.current_distance / 100.0 if valid else None, msg.time_boot_ms)
        elif kind == "RANGEFINDER":
            # ArduSub sends it for its ROTATION_PITCH_270 rangefinder only; it carries no clock
            return self._rangefinder(finite_or_none(msg.distance), self.clock_boot_ms)
        else:
            return False
        self.updates += 1
        return True

    def _note_vehicle_clock(self, msg: Any, now: float) -> None:
        boot_ms = getattr(msg, "time_boot_ms", None)
        if not isinstance(boot_ms, int):
            return
        if boot_ms + 1000 < self.clock_boot_ms:
            # the autopilot rebooted: what it reported before is not its estimate any more
            self.local_position = None
            self.rangefinder_m = None
        self.clock_boot_ms, self.clock_rx = boot_ms, now

    def _age_s(self, boot_ms: int, now: float) -> float:
        return max(0.0, (self.clock_boot_ms - boot_ms) / 1000.0) + max(0.0, now - self.clock_rx)

    def _local_position(self, msg: Any) -> bool:
        values = [finite_or_none(getattr(msg, f)) for f in ("x", "y", "z", "vx", "vy", "vz")]
        limits = (1e6, 1e6, 1e4, 50.0, 50.0, 50.0)   # the PositionEstimate schema's ranges
        if any(v is None or abs(v) > limit for v, limit in zip(values, limits)):
            self.bad_values += 1
            return False
        self.local_position = tuple(values)   # type: ignore[arg-type]
        self.local_position_boot_ms = int(msg.time_boot_ms)
        self.updates += 1
        return True

    def _rangefinder(self, distance_m: float | None, boot_ms: int) -> bool:
        self.rangefinder_down_seen = True
        if distance_m is None or not 0.0 <= distance_m <= 1000.0:
            self.bad_values += 1
            self.rangefinder_m = None
            return False
        self.rangefinder_m, self.rangefinder_boot_ms = distance_m, int(boot_ms)
        self.updates += 1
        return True

    def position_estimate(self, now: float) -> PositionEstimate | None:
        """The autopilot's position as :class:`~shared.schemas.PositionEstimate`, aged by ``now``."""
        if self.local_position is None:
            return None
        age = self._age_s(self.local_position_boot_ms, now)
        if age > POSITION_DROP_S:
            return None
        x, y, z, vx, vy, vz = self.local_position
        return PositionEstimate(north_m=x, east_m=y, down_m=z, vn_mps=vx, ve_mps=vy, vd_mps=vz,
                                source="dvl" if self.rangefinder_down_seen else "unknown",
                                valid=age <= POSITION_STALE_S, age_s=age)

    def altitude_m(self, now: float) -> float | None:
        """Height above the seabed from the down-facing rangefinder, None when unknown or stale."""
        if self.rangefinder_m is None or self._age_s(self.rangefinder_boot_ms, now) > POSITION_STALE_S:
            return None
        return self.rangefinder_m

    def _altitude(self, altitude_m: float | None) -> None:
        if altitude_m is None:
            self.bad_values += 1
            return
        if altitude_m != 0.0:
            self.altitude_valid = True  # exactly 0 is what an estimator without origin reports
        self.altitude_depth_m = -altitude_m


@dataclass
class SecondSourceDetector:
    """Cockpit's rule: any MANUAL_CONTROL or RC_CHANNELS_OVERRIDE on the link that is
    not ours means a second pilot (another GCS, a forgotten joystick) is driving the
    same vehicle. Warn once per source every ``repeat_s``."""

    own_system: int
    own_component: int
    repeat_s: float = 10.0
    seen: dict[tuple[str, int, int], float] = field(default_factory=dict)
    count: int = 0

    def observe(self, kind: str, system: int, component: int, now: float, via: str = "vehicle link") -> str | None:
        if kind not in ("MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE"):
            return None
        if via == "vehicle link" and (system, component) == (self.own_system, self.own_component):
            return None  # our own, echoed back by a router
        self.count += 1
        key = (kind, system, component)
        last = self.seen.get(key)
        self.seen[key] = now if last is None or now - last >= self.repeat_s else last
        if last is not None and now - last < self.repeat_s:
            return None
        return (f"a second control source is on the {via}: {kind} from system {system} component {component}. "
                "Two pilots on one vehicle fight each other: close the other ground station's joystick "
                "or set its MANUAL_CONTROL off.")
