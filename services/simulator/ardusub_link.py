"""ArduSub's MAVLink face: what the simulated vehicle sends and how it answers.

Matches ArduSub 4.x as a ground station sees it (system 1, component 1, MAVLink 2):

* HEARTBEAT at 1 Hz: type 12 (MAV_TYPE_SUBMARINE), autopilot 3 (ARDUPILOTMEGA),
  base_mode = CUSTOM_MODE_ENABLED | MANUAL_INPUT_ENABLED | STABILIZE_ENABLED (| SAFETY_ARMED),
  custom_mode = ArduSub's mode number, system_status STANDBY (3) disarmed / ACTIVE (4) armed.
* Streams at ArduSub's default SRx rates: ATTITUDE and VFR_HUD 10 Hz, GLOBAL_POSITION_INT
  3 Hz, SYS_STATUS, SCALED_PRESSURE, SCALED_PRESSURE2, RAW_IMU, SERVO_OUTPUT_RAW and
  RC_CHANNELS 2 Hz. Changeable per message with MAV_CMD_SET_MESSAGE_INTERVAL, per group
  with REQUEST_DATA_STREAM.
* Depth: VFR_HUD.alt = -depth (m), GLOBAL_POSITION_INT.relative_alt = -depth (mm) and
  alt = -depth (mm, the surface as datum); SCALED_PRESSURE2 (the Bar30) press_abs in hPa,
  press_diff = the water (gauge) pressure in hPa. Sea water, 1025 kg/m^3, 1013.25 hPa at
  the surface.
* Position (with the DVL, :mod:`.dvl`): LOCAL_POSITION_NED (3 Hz, the POSITION group as in
  ArduPilot's GCS_Common) carries the dead-reckoned estimate from the origin once the origin is
  set and while the estimate is valid; GLOBAL_POSITION_INT lat/lon = the origin moved by the
  estimate (flat earth, ArduPilot's ``LOCATION_SCALING_FACTOR``), vx/vy its velocity. The DVL's
  altitude is forwarded as ArduSub forwards a down-facing rangefinder: DISTANCE_SENSOR
  (orientation 25, MAV_SENSOR_ROTATION_PITCH_270) and RANGEFINDER, 3 Hz (the EXTRA3 group),
  only while the DVL has bottom lock. Without a DVL: no LOCAL_POSITION_NED, no rangefinder,
  lat/lon the origin's and vx/vy 0 (ArduSub without a positioning system); position modes
  (POSHOLD, GUIDED, AUTO, CIRCLE) are refused either way.
* COMMAND_LONG / COMMAND_INT, each answered by one COMMAND_ACK:
  COMPONENT_ARM_DISARM (400), DO_SET_MODE (176), DO_SET_SERVO (183), SET_MESSAGE_INTERVAL
  (511), REQUEST_MESSAGE (512), REQUEST_AUTOPILOT_CAPABILITIES (520); any other command
  gets MAV_RESULT_UNSUPPORTED. SET_MODE (11) is answered, as ArduPilot does, with a
  COMMAND_ACK whose command field is 11.
* MANUAL_CONTROL is obeyed only from system id 255 (SYSID_MYGCS) addressed to target 1;
  x, y, r in -1000..1000, z in 0..1000 with 500 neutral; values outside are clamped
  and counted; INT16_MAX (the MAVLink "axis unused" value) reads as neutral. Buttons are
  not mapped (ArduSub's BTNn_FUNCTION table is not emulated): use commands.
* HEARTBEAT from system 255 feeds the GCS failsafe. PARAM_REQUEST_LIST/READ answer a
  small table of the ArduSub parameters this emulation honours; PARAM_SET sets them.
* The pump (paper 002's suction pump) is AUX output ``pump_servo`` (default 9, ArduSub's
  first AUX channel) driven by DO_SET_SERVO: PWM above 1500 us is on; SERVO_OUTPUT_RAW
  reports it in servo9_raw. Motors are servo1..8 (1100..1900 us, 1500 neutral).

ArduSub 4.7 boot and refusal behaviours (each a :class:`LinkConfig` field, see docs/simulator.md):

* the first client on a TCP port receives a plain-text boot banner before any MAVLink
  (``boot_banner``; sent by :mod:`.transport`), as SITL's console does;
* HEARTBEAT.system_status is MAV_STATE_CRITICAL for the first ``boot_critical_s`` simulated
  seconds (while the estimator initialises), then STANDBY / ACTIVE;
* until the estimator "sets its origin" (``origin_delay_s`` after boot, or at once when a
  ground station sends SET_GPS_GLOBAL_ORIGIN) the altitude in VFR_HUD and
  GLOBAL_POSITION_INT reads exactly 0, whatever the depth; then STATUSTEXT "EKF3 IMU0
  origin set", GPS_GLOBAL_ORIGIN and HOME_POSITION are sent, and the altitude is -depth.
  SCALED_PRESSURE2 carries the depth from the start;
* a failing pre-arm check on demand (``AutopilotConfig.prearm_failure``): arming is answered
  by STATUSTEXT "PreArm: <check>" and COMMAND_ACK MAV_RESULT_FAILED, as ArduPilot does,
  unless ARMING_CHECK is set to 0 (PARAM_SET) or the command force-arms (param2 = 21196);
* modes refused on demand (``AutopilotConfig.refused_modes``), beside the modes this vehicle
  cannot fly: COMMAND_ACK MAV_RESULT_FAILED and a STATUSTEXT.

Bad input — garbage bytes, CRC errors, unknown message ids — is counted by kind in
:attr:`ArduSubLink.counters` and never stops the vehicle.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from services.simulator.autopilot import MODE_NAMES, ArmingError, ModeError
from services.simulator.sensors import SURFACE_PRESSURE_PA
from services.simulator.transport import Connection, Transports
from services.simulator.world import World

log = logging.getLogger("trepang.simulator.mavlink")

GCS_SYSID = 255
INT16_MAX = 32767

# Default stream intervals, seconds (ArduSub SR0_* defaults)
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 10.0,
    "VFR_HUD": 10.0,
    "GLOBAL_POSITION_INT": 3.0,
    "SYS_STATUS": 2.0,
    "SCALED_PRESSURE": 2.0,
    "SCALED_PRESSURE2": 2.0,
    "RAW_IMU": 2.0,
    "SERVO_OUTPUT_RAW": 2.0,
    "RC_CHANNELS": 2.0,
    "LOCAL_POSITION_NED": 3.0,     # only with a position estimate (the DVL)
    "DISTANCE_SENSOR": 3.0,        # only while the DVL has bottom lock
    "RANGEFINDER": 3.0,
    "SYSTEM_TIME": 1.0,   # ArduSub SR0_EXTRA3; time_unix_usec is the simulated clock (AP_RTC in SITL)
}
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) as ArduPilot maps them
STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_PRESSURE", "SCALED_PRESSURE2"),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS",),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW", "RC_CHANNELS"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("DISTANCE_SENSOR", "RANGEFINDER"),
}
# ArduPilot's AP_Common/Location.cpp: metres per 1e-7 degree of latitude (flat earth)
LOCATION_SCALING_FACTOR = 0.011131884502145034
MESSAGE_IDS: dict[str, int] = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES_HZ}
MESSAGE_NAMES: dict[int, str] = {v: k for k, v in MESSAGE_IDS.items()}
MESSAGE_NAMES[mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION] = "AUTOPILOT_VERSION"
MESSAGE_NAMES[mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = "GPS_GLOBAL_ORIGIN"
MESSAGE_NAMES[mavlink.MAVLINK_MSG_ID_HOME_POSITION] = "HOME_POSITION"
ON_REQUEST_ONLY = ("AUTOPILOT_VERSION", "GPS_GLOBAL_ORIGIN", "HOME_POSITION")
FORCE_ARM_MAGIC = 21196.0   # ArduPilot: MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the pre-arm checks
# What SITL's console prints at boot; on a TCP serial port it reaches the first client.
ARDUSUB_BOOT_BANNER = ("Init ArduSub V4.7.0 (trepang-sim)\r\n\r\nFree RAM: 65535\r\n"
                       "FW Type: SITL\r\nStarting sketch 'ArduSub'\r\n")

ARDUSUB_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 255  # 4.7.0 official


@dataclass
class LinkConfig:
    system_id: int = 1
    component_id: int = 1
    pump_servo: int = 9
    battery_cells: int = 4
    battery_capacity_wh: float = 266.0   # Blue Robotics 18 Ah Li-ion at 14.8 V
    boot_critical_s: float = 3.0         # HEARTBEAT MAV_STATE_CRITICAL this long after boot (simulated s)
    origin_delay_s: float | None = 5.0   # estimator origin set this long after boot; None: only by the GCS
    origin_lat_lon: tuple[float, float] = (38.90, 121.60)   # a Dalian sea-ranch site (URPC), degrees


class ArduSubLink:
    """Binds the transports to a :class:`World`: handle what arrives, send what is due."""

    def __init__(self, world: World, transports: Transports, config: LinkConfig | None = None) -> None:
        self.world = world
        self.transports = transports
        self.config = config or LinkConfig()
        self.intervals: dict[str, float] = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()}
        self.next_due: dict[str, float] = {k: 0.0 for k in self.intervals}
        self.counters: Counter[str] = Counter()
        self.servo_pwm: dict[int, int] = {i: 1100 for i in range(9, 17)}
        self.params: dict[str, float] = {
            "SYSID_THISMAV": float(self.config.system_id),
            "SYSID_MYGCS": float(GCS_SYSID),
            "FS_PILOT_INPUT": 1.0,
            "FS_PILOT_TIMEOUT": world.autopilot.config.pilot_timeout_s,
            "FS_GCS_ENABLE": 1.0,
            "JS_GAIN_DEFAULT": world.autopilot.config.joystick_gain,
            "PILOT_SPEED_UP": world.autopilot.config.pilot_speed_up_cms,
            "PILOT_SPEED_DN": world.autopilot.config.pilot_speed_dn_cms,
            "PILOT_ACCEL_Z": world.autopilot.config.pilot_accel_z_cmss,
            "THR_DZ": world.autopilot.config.throttle_deadzone,
            "ACRO_YAW_P": world.autopilot.config.acro_yaw_p,
            "FRAME_CONFIG": 2.0 if world.vehicle.frame == "heavy" else 1.0,
            "SERVO9_FUNCTION": 1.0,  # RCPassThru-like: driven by DO_SET_SERVO
            "ARMING_CHECK": 1.0 if world.autopilot.config.arming_check else 0.0,
        }
        self.energy_used_wh = 0.0
        self.origin_set_s: float | None = None
        if self.config.origin_delay_s is not None and self.config.origin_delay_s <= 0:
            self.origin_set_s = 0.0   # no delay: the origin is there from boot (no announcement)

    # ------------------------------------------------------------------ inbound
    def handle(self, conn: Connection, msg) -> None:
        kind = msg.get_type()
        self.counters["rx"] += 1
        if kind == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if kind.startswith("UNKNOWN"):
            self.counters["unknown_message"] += 1
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            self.counters["ignored_message"] += 1
            return
        try:
            handler(conn, msg)
        except Exception as exc:  # a malformed field must never stop the vehicle
            self.counters["handler_error"] += 1
            log.warning("error handling %s from %s: %s", kind, conn.name, exc)

    def _for_us(self, target_system: int) -> bool:
        return target_system in (0, self.config.system_id)

    def _on_heartbeat(self, conn: Connection, msg) -> None:
        if msg.get_srcSystem() == GCS_SYSID:
            self.world.gcs_heartbeat()

    def _on_manual_control(self, conn: Connection, msg) -> None:
        if msg.get_srcSystem() != GCS_SYSID:
            self.counters["manual_control_not_gcs"] += 1
            return
        if not self._for_us(msg.target) or msg.target == 0:
            self.counters["manual_control_wrong_target"] += 1
            return

        def axis(value: int, lo: int, hi: int, neutral: int) -> float:
            if value == INT16_MAX:
                return float(neutral)
            if value < lo or value > hi:
                self.counters["manual_control_out_of_range"] += 1
            return float(min(hi, max(lo, value)))

        x = axis(msg.x, -1000, 1000, 0) / 1000.0
        y = axis(msg.y, -1000, 1000, 0) / 1000.0
        z = (axis(msg.z, 0, 1000, 500) - 500.0) / 500.0
        r = axis(msg.r, -1000, 1000, 0) / 1000.0
        self.world.set_pilot_input(x, y, z, r)

    def _on_set_mode(self, conn: Connection, msg) -> None:
        if not self._for_us(msg.target_system):
            return
        result = self._set_mode(msg.base_mode, msg.custom_mode)
        self._ack(conn, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)

    def _on_command_long(self, conn: Connection, msg) -> None:
        if not self._for_us(msg.target_system):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(conn, msg, msg.command, params)

    def _on_command_int(self, conn: Connection, msg) -> None:
        if not self._for_us(msg.target_system):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(conn, msg, msg.command, params)

    def _on_request_data_stream(self, conn: Connection, msg) -> None:
        if not self._for_us(msg.target_system):
            return
        groups = list(STREAM_GROUPS) if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL else [msg.req_stream_id]
        for group in groups:
            for name in STREAM_GROUPS.get(group, ()):
                if msg.start_stop == 0 or msg.req_message_rate == 0:
                    self.intervals[name] = 0.0
                else:
                    self.intervals[name] = 1.0 / msg.req_message_rate
                    self.next_due[name] = self.world.time_s

    def _on_set_gps_global_origin(self, conn: Connection, msg) -> None:
        # a ground station (QGC, BlueOS) giving a GPS-less ArduSub its origin: the estimator has one now
        if not self._for_us(msg.target_system):
            return
        lat, lon = msg.latitude / 1e7, msg.longitude / 1e7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            self.counters["bad_origin"] += 1
            return
        if self.origin_set_s is None:
            self.config.origin_lat_lon = (lat, lon)
            self._set_origin()

    def _set_origin(self) -> None:
        self.origin_set_s = self.world.time_s
        self._statustext(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        self.transports.broadcast(self._build("GPS_GLOBAL_ORIGIN"))
        self.transports.broadcast(self._build("HOME_POSITION"))

    @property
    def origin_known(self) -> bool:
        return self.origin_set_s is not None

    def _on_param_request_list(self, conn: Connection, msg) -> None:
        names = sorted(self.params)
        for i, name in enumerate(names):
            self._send_param(conn, name, i, len(names))

    def _on_param_request_read(self, conn: Connection, msg) -> None:
        names = sorted(self.params)
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if name in self.params:
            self._send_param(conn, name, names.index(name), len(names))
        elif 0 <= msg.param_index < len(names):
            self._send_param(conn, names[msg.param_index], msg.param_index, len(names))

    def _on_param_set(self, conn: Connection, msg) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if name not in self.params or not math.isfinite(msg.param_value):
            self.counters["param_set_refused"] += 1
            return
        value = float(msg.param_value)
        ap = self.world.autopilot.config
        if name == "FS_PILOT_TIMEOUT" and 0.1 <= value <= 3.0:
            ap.pilot_timeout_s = value
        elif name == "JS_GAIN_DEFAULT" and 0.1 <= value <= 1.0:
            ap.joystick_gain = value
        elif name == "PILOT_SPEED_UP" and 20 <= value <= 500:     # ranges as ArduSub/Parameters.cpp
            ap.pilot_speed_up_cms = value
        elif name == "PILOT_SPEED_DN" and 0 <= value <= 500:      # 0: the same as PILOT_SPEED_UP
            ap.pilot_speed_dn_cms = value
        elif name == "PILOT_ACCEL_Z" and 50 <= value <= 500:
            ap.pilot_accel_z_cmss = value
        elif name == "THR_DZ" and 0 <= value <= 300:
            ap.throttle_deadzone = value
        elif name == "ACRO_YAW_P" and 1 <= value <= 10:
            ap.acro_yaw_p = value
        elif name == "FS_PILOT_INPUT" and value in (0.0, 1.0):
            ap.pilot_failsafe = value == 1.0
        elif name == "FS_GCS_ENABLE" and value in (0.0, 1.0):
            ap.gcs_failsafe = value == 1.0
        elif name == "ARMING_CHECK" and value == int(value) and 0 <= value < 2 ** 24:
            ap.arming_check = value != 0   # a bitmask in ArduPilot; any non-zero value runs our one check
        else:
            self.counters["param_set_refused"] += 1
            names = sorted(self.params)
            self._send_param(conn, name, names.index(name), len(names))
            return
        self.params[name] = value
        names = sorted(self.params)
        self._send_param(conn, name, names.index(name), len(names))

    def _send_param(self, conn: Connection, name: str, index: int, count: int) -> None:
        conn.send(mavlink.MAVLink_param_value_message(name.encode(), float(self.params[name]),
                                                      mavlink.MAV_PARAM_TYPE_REAL32, count, index))

    # ------------------------------------------------------------------ commands
    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if custom_mode not in MODE_NAMES:
            return mavlink.MAV_RESULT_FAILED
        try:
            self.world.set_mode(int(custom_mode))
        except ModeError as exc:
            reason = "refused" if "refused" in str(exc) else "needs position"
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {MODE_NAMES[custom_mode]} failed: {reason}")
            return mavlink.MAV_RESULT_FAILED
        return mavlink.MAV_RESULT_ACCEPTED

    def _command(self, conn: Connection, msg, command: int, p: list[float]) -> None:
        if any(not math.isfinite(v) for v in p[:4]) and command in (400, 176, 183, 511, 512):
            self._ack(conn, msg, command, mavlink.MAV_RESULT_DENIED)
            return
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                try:
                    self.world.arm(force=p[1] == FORCE_ARM_MAGIC)
                    result = mavlink.MAV_RESULT_ACCEPTED
                except ArmingError as exc:
                    # ArduPilot: the failing check as STATUSTEXT first, then the refusal
                    self.counters["arming_refused"] += 1
                    self._statustext(mavlink.MAV_SEVERITY_CRITICAL, str(exc))
                    result = mavlink.MAV_RESULT_FAILED
            elif p[0] == 0.0:
                self.world.disarm()
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            if not 0 <= p[1] <= 2**32 - 1:
                result = mavlink.MAV_RESULT_FAILED
            else:
                result = self._set_mode(int(p[0]), int(p[1]))
        elif command == mavlink.MAV_CMD_DO_SET_SERVO:
            result = self._set_servo(int(p[0]), p[1])
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1])
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            name = MESSAGE_NAMES.get(int(p[0]))
            if name is None:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            elif name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION") and not self.origin_known:
                result = mavlink.MAV_RESULT_FAILED   # nothing to send yet: the estimator has no origin
            elif not self._available(name):
                result = mavlink.MAV_RESULT_FAILED   # no position estimate / no bottom lock now
            else:
                result = mavlink.MAV_RESULT_ACCEPTED
        elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            name = "AUTOPILOT_VERSION"
            result = mavlink.MAV_RESULT_ACCEPTED
        else:
            self.counters["unsupported_command"] += 1
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._ack(conn, msg, command, result)
        if result == mavlink.MAV_RESULT_ACCEPTED and command in (mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                                 mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            conn.send(self._build(name))

    def _set_servo(self, servo: int, pwm: float) -> int:
        if not 9 <= servo <= 16:
            # servo1..8 are the thrusters: ArduSub refuses to hand a motor output to a GCS
            return mavlink.MAV_RESULT_FAILED
        if not 800 <= pwm <= 2200:
            return mavlink.MAV_RESULT_FAILED
        self.servo_pwm[servo] = int(pwm)
        if servo == self.config.pump_servo:
            self.world.set_pump(pwm > 1500)
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_interval(self, message_id: int, interval_us: float) -> int:
        name = MESSAGE_NAMES.get(message_id)
        if name is None or name in ON_REQUEST_ONLY:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == -1:
            self.intervals[name] = 0.0
        elif interval_us == 0:
            self.intervals[name] = 1.0 / DEFAULT_RATES_HZ[name]
        elif interval_us > 0:
            self.intervals[name] = interval_us / 1e6
        else:
            return mavlink.MAV_RESULT_DENIED
        self.next_due[name] = self.world.time_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _ack(self, conn: Connection, msg, command: int, result: int) -> None:
        conn.send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    def _statustext(self, severity: int, text: str) -> None:
        self.transports.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))

    # ------------------------------------------------------------------ outbound
    def tick(self) -> None:
        """Send the status texts of new events and every stream that is due (simulated time)."""
        for event in self.world.autopilot.drain_events():
            severity = mavlink.MAV_SEVERITY_CRITICAL if ("failsafe" in event.lower() or "lost" in event.lower()) \
                else mavlink.MAV_SEVERITY_INFO
            self._statustext(severity, event)
        now = self.world.time_s
        if self.origin_set_s is None and self.config.origin_delay_s is not None and now >= self.config.origin_delay_s:
            self._set_origin()
        conns = self.transports.connections()
        for name, interval in self.intervals.items():
            if interval <= 0 or now + 1e-9 < self.next_due[name]:
                continue
            # keep the schedule on its grid so the rate is exact on average
            self.next_due[name] = max(self.next_due[name] + interval, now - interval)
            if conns and self._available(name):
                msg = self._build(name)
                for conn in conns:
                    conn.send(msg)

    def account_energy(self, dt: float) -> None:
        thrust = self.world.vehicle.commands
        # T200 at 16 V draws up to ~24 A at full command, roughly quadratic; electronics ~20 W
        power_w = 20.0 + float((thrust ** 2).sum()) * 350.0
        self.energy_used_wh += power_w * dt / 3600.0

    def _available(self, name: str) -> bool:
        """False for the messages that have nothing to say now (no DVL, no lock, no origin)."""
        if name == "LOCAL_POSITION_NED":
            estimate = self.world.position_estimate
            return self.origin_known and estimate is not None and estimate.valid
        if name in ("DISTANCE_SENSOR", "RANGEFINDER"):
            return self.world.dvl_altitude_m is not None
        return True

    def _lat_lon_e7(self) -> tuple[int, int]:
        """The origin moved by the position estimate (flat earth, as ArduPilot's Location::offset)."""
        lat0, lon0 = self.config.origin_lat_lon
        lat, lon = lat0 * 1e7, lon0 * 1e7
        estimate = self.world.position_estimate
        if estimate is not None:
            lat += estimate.north_m / LOCATION_SCALING_FACTOR
            lon += estimate.east_m / (LOCATION_SCALING_FACTOR * math.cos(math.radians(lat0)))
        return int(round(lat)), int(round(lon))

    def _build(self, name: str):
        w = self.world
        ap = w.autopilot
        t_ms = int(w.time_s * 1000) & 0xFFFFFFFF
        readings = w.sensors.readings
        if name == "HEARTBEAT":
            base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
            if ap.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
            if ap.failsafe or w.time_s < self.config.boot_critical_s:
                status = mavlink.MAV_STATE_CRITICAL   # a failsafe, or the first seconds after boot
            return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     base, ap.custom_mode, status, 3)
        if name == "ATTITUDE":
            gx, gy, gz = readings.gyro
            return mavlink.MAVLink_attitude_message(t_ms, readings.roll, readings.pitch, readings.yaw, gx, gy, gz)
        if name == "VFR_HUD":
            speed = float(math.hypot(*w.velocity_ned[:2]))
            throttle = int(round((ap.axes[2] + 1.0) * 50.0)) if ap.armed else 50
            # without an origin ArduSub's EKF altitude reads exactly 0, whatever the depth
            alt = -readings.depth_m if self.origin_known else 0.0
            return mavlink.MAVLink_vfr_hud_message(0.0, speed, int(round(readings.heading_deg)) % 360, throttle,
                                                   alt, readings.climb_mps)
        if name == "GLOBAL_POSITION_INT":
            depth_mm = int(round(readings.depth_m * 1000)) if self.origin_known else 0
            lat, lon = self._lat_lon_e7() if self.origin_known else (0, 0)
            vz = int(round(-readings.climb_mps * 100))
            estimate = w.position_estimate
            vx = int(round((estimate.vn_mps or 0.0) * 100)) if estimate is not None and self.origin_known else 0
            vy = int(round((estimate.ve_mps or 0.0) * 100)) if estimate is not None and self.origin_known else 0
            return mavlink.MAVLink_global_position_int_message(t_ms, lat, lon, -depth_mm, -depth_mm, vx, vy, vz,
                                                               int(round(readings.heading_deg * 100)) % 36000)
        if name == "LOCAL_POSITION_NED":
            e = w.position_estimate
            return mavlink.MAVLink_local_position_ned_message(t_ms, e.north_m, e.east_m, e.down_m, e.vn_mps or 0.0,
                                                              e.ve_mps or 0.0, e.vd_mps or 0.0)
        if name == "DISTANCE_SENSOR":
            c = w.dvl.config
            return mavlink.MAVLink_distance_sensor_message(
                t_ms, int(c.min_altitude_m * 100), int(c.max_altitude_m * 100),
                int(round(w.dvl_altitude_m * 100)), mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
                mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255)
        if name == "RANGEFINDER":
            return mavlink.MAVLink_rangefinder_message(w.dvl_altitude_m, 0.0)
        if name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
            lat, lon = (int(round(v * 1e7)) for v in self.config.origin_lat_lon)
            usec = int(w.time_s * 1e6)
            if name == "GPS_GLOBAL_ORIGIN":
                return mavlink.MAVLink_gps_global_origin_message(lat, lon, 0, usec)
            return mavlink.MAVLink_home_position_message(lat, lon, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                         0.0, 0.0, 0.0, usec)
        if name == "SCALED_PRESSURE":
            # the enclosure's internal barometer: roughly one atmosphere, warming slowly
            return mavlink.MAVLink_scaled_pressure_message(t_ms, SURFACE_PRESSURE_PA / 100.0 + 2.0, 0.0, 2500, 0)
        if name == "SCALED_PRESSURE2":
            press = readings.pressure_pa / 100.0
            return mavlink.MAVLink_scaled_pressure2_message(t_ms, press, press - SURFACE_PRESSURE_PA / 100.0,
                                                            int(readings.temperature_c * 100), 0)
        if name == "RAW_IMU":
            ax, ay, az = (int(round(a / 9.80665 * 1000)) for a in readings.accel)
            gx, gy, gz = (int(round(g * 1000)) for g in readings.gyro)
            return mavlink.MAVLink_raw_imu_message(int(w.time_s * 1e6), ax, ay, az, gx, gy, gz, 0, 0, 0, 0, 0)
        if name == "SYS_STATUS":
            cells = self.config.battery_cells
            frac = max(0.0, 1.0 - self.energy_used_wh / self.config.battery_capacity_wh)
            voltage = cells * (3.3 + 0.9 * frac)
            current = 1.3 + float((w.vehicle.commands ** 2).sum()) * 22.0
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                       | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                       | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
            return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 150, int(voltage * 1000),
                                                      int(current * 100), int(frac * 100), 0, 0, 0, 0, 0, 0)
        if name == "SERVO_OUTPUT_RAW":
            pwm = [1500] * 8
            if ap.armed:
                for i, c in enumerate(w.vehicle.commands[:8]):
                    pwm[i] = int(round(1500 + 400 * float(c)))
            aux = [self.servo_pwm[i] for i in range(9, 17)]
            return mavlink.MAVLink_servo_output_raw_message(int(w.time_s * 1e6) & 0xFFFFFFFF, 0, *pwm, *aux)
        if name == "RC_CHANNELS":
            # ArduSub's RC mapping: 1 pitch, 2 roll, 3 throttle, 4 yaw, 5 forward, 6 lateral
            gain = ap.config.joystick_gain
            p = ap.pilot
            chans = [1500, 1500, int(1500 + 400 * gain * p.heave), int(1500 + 400 * gain * p.yaw),
                     int(1500 + 400 * gain * p.surge), int(1500 + 400 * gain * p.sway), 1500, 1500]
            chans += [0] * 10
            return mavlink.MAVLink_rc_channels_message(t_ms, 8, *chans, 255)
        if name == "SYSTEM_TIME":
            return mavlink.MAVLink_system_time_message(w.stamp_ns // 1000, t_ms)
        if name == "AUTOPILOT_VERSION":
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
            return mavlink.MAVLink_autopilot_version_message(caps, ARDUSUB_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                             [0] * 8, 0, 0, 0, [0] * 18)
        raise KeyError(name)
