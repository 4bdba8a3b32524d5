"""Vehicle gateway service: the one process that speaks MAVLink to the ROV.

Wires :mod:`.link` (MAVLink connection), :mod:`.vehicle_state` (telemetry),
:mod:`.arbitration` (modes, holds, failsafes; the goto of :mod:`.waypoint`), :mod:`.pump`
(the pump's demand and retries), :mod:`.mode_follow` (ArduSub's mode following Trepang's)
and :mod:`.ardusub` (ranges and modes) to the bus:

* in: ``control/mode`` (the control plane's ModeState), ``cmd/pilot``,
  ``cmd/servo``, ``cmd/policy`` (latest value with age), ``vehicle/request``
  (arm, disarm, ArduSub mode, pump; Zenoh query);
* out: ``vehicle/telemetry`` (as vehicle messages arrive, at most
  ``telemetry_max_hz``, and at least every ``telemetry_idle_s``),
  ``vehicle/event`` (mode changes the gateway made itself), ``vehicle/warning``;
* to the vehicle: a GCS heartbeat at 1 Hz and MANUAL_CONTROL at a fixed 25 Hz.

Clocks (DESIGN.md "Clocks", docs/vehicle_gateway.md): the vehicle clock is the
autopilot's ``time_boot_ms`` (:class:`shared.clock.VehicleClock`). Source timeouts and
the hold timers run on it (:func:`.arbitration.command_age_s`), bounded by the host
clock (``host_timeout_s``); telemetry is stamped with it. A command's age starts when
its sender stamped it, not when it arrived: one queued on the way (a tether cut) is
stale on arrival and dropped (:mod:`.lateness`, ``sender_clock_window_s``). The control loop runs
``output_hz`` times per vehicle second (``TREPANG_SPEEDUP`` times faster on the host
when the simulator runs faster). The link's heartbeat and loss detection stay on the host
clock: they watch the wire, not the vehicle.

Run alone: ``python -m services.vehicle_gateway.service`` (``--help`` lists every
setting), or ``trepang gateway --mavlink tcp:127.0.0.1:5760``.
"""

from __future__ import annotations

import math
from argparse import ArgumentParser, ArgumentTypeError, Namespace
import sys
import threading
import time
from typing import Any, ClassVar, Literal

from pydantic import AliasChoices, Field, field_validator

from services.vehicle_gateway import ardusub
from services.vehicle_gateway.arbitration import (Arbiter, ArbiterConfig, Decision, Inputs, ModeChange, Received,
                                                  command_age_s)
from services.vehicle_gateway.lateness import ON_TIME, Lateness, LatenessFilter
from services.vehicle_gateway.link import MavlinkLink, mavlink2
from services.vehicle_gateway.mode_follow import ArduSubModeFollower
from services.vehicle_gateway.pump import PumpConfig, PumpDriver
from services.vehicle_gateway.vehicle_state import SecondSourceDetector, VehicleState
from services.vehicle_gateway.waypoint import WaypointConfig
from shared import topics
from shared.cli_options import mavlink_address
from shared.clock import FixedRateLoop, VehicleClock
from shared.runtime import Service, run_service
from shared.schemas import (Command, LinkState, ModeEvent, OperatingMode, OperatorWarning, Telemetry, VehicleReply,
                            VehicleRequest)
from shared.settings import ServiceSettings

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_SET_SERVO = 183
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511


class GatewaySettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "vehicle_gateway"

    mavlink: str = Field("tcp:127.0.0.1:5760", validation_alias=AliasChoices(
        "TREPANG_VEHICLE_GATEWAY_MAVLINK", "TREPANG_VEHICLE_GATEWAY_CONNECTION"), description=(
        "the vehicle's MAVLink address (--mavlink; TREPANG_VEHICLE_GATEWAY_CONNECTION is its older name): "
        "tcp:HOST:PORT (ArduSub SITL, Trepang's simulator), udpin:0.0.0.0:14550 (BlueOS MAVLink endpoint), "
        "udpout:HOST:PORT, or a serial device /dev/ttyACM0"))

    @field_validator("mavlink")
    @classmethod
    def _is_mavlink_address(cls, value: str) -> str:
        try:
            return mavlink_address(value)
        except ArgumentTypeError as exc:
            raise ValueError(str(exc)) from None
    baud: int = Field(115200, gt=0, description="serial baud rate (serial connections only)")
    source_system: int = Field(255, ge=1, le=255, description=(
        "our MAVLink system id; ArduSub obeys MANUAL_CONTROL only from its SYSID_MYGCS (255 by default)"))
    source_component: int = Field(190, ge=1, le=255, description="our MAVLink component id (190: ground station)")
    target_system: int = Field(0, ge=0, le=255, description="the vehicle's system id; 0 = the first vehicle heard")
    heartbeat_hz: float = Field(1.0, gt=0, le=10, description="GCS heartbeat rate")
    link_lost_s: float = Field(3.0, gt=0, description="the link is lost after this long without a vehicle heartbeat")
    reconnect_after_s: float = Field(5.0, gt=0, description="reopen a silent TCP connection after this long")
    output_hz: float = Field(25.0, gt=0, le=100, description="MANUAL_CONTROL rate (Cockpit: every 40 ms)")
    pilot_timeout_s: float = Field(0.3, gt=0, description="pilot command older than this is neutral")
    servo_timeout_s: float = Field(0.3, gt=0, description="fuzzy servo command older than this is neutral")
    policy_timeout_s: float = Field(0.3, gt=0, description="policy command older than this is neutral")
    host_timeout_s: float = Field(1.0, gt=0, description=(
        "host-clock bound on every source timeout (which runs on the vehicle clock): a command the host "
        "received longer ago than this is neutral whatever the vehicle clock says (a frozen clock)"))
    vehicle_stamped_sources: list[Literal["pilot", "servo", "policy"]] = Field(
        default_factory=lambda: ["servo", "policy"], description=(
            "sources that stamp commands on the vehicle clock: their stamp's age counts too"))
    sender_clock_window_s: float = Field(5.0, gt=0, le=600, description=(
        "how much of a source's recent traffic the estimate of its clock's offset spans (the least arrival "
        "minus stamp in it): a command later than that by more than its timeout (queued during a link cut) "
        "is dropped; a sender whose clock steps back is refused for at most this long of its traffic"))
    override_dead_band: float = Field(0.15, ge=0, lt=1, description=(
        "pilot input beyond this (any axis) in autonomous mode hands control back to the pilot"))
    yaw_dead_band: float = Field(0.05, ge=0, lt=1, description="hybrid: yaw stick inside this is centred (hold)")
    autonomous_suspend_s: float = Field(1.0, gt=0, description=(
        "the autonomous controller silent this long ends autonomous mode (back to pilot)"))
    mode_stale_s: float = Field(3.5, gt=0, description="no ModeState from the control plane this long ends "
                                                       "hybrid/autonomous")
    pilot_ardusub_mode: Literal["MANUAL", "STABILIZE"] = Field("MANUAL", description="ArduSub mode in pilot mode")
    hybrid_ardusub_mode: Literal["ALT_HOLD", "POSHOLD"] = Field("ALT_HOLD", description="ArduSub mode in hybrid")
    autonomous_ardusub_mode: Literal["ALT_HOLD", "STABILIZE", "MANUAL", "POSHOLD"] = Field(
        "ALT_HOLD", description="ArduSub mode in autonomous mode")
    manage_ardusub_mode: bool = Field(True, description="set ArduSub's flight mode to follow Trepang's mode")
    water: str = Field("sea", description="water density for pressure depth: sea (1025), fresh (997) or kg/m^3")
    surface_pressure_hpa: float = Field(1013.25, gt=500, lt=1200, description=(
        "air pressure at the surface, hPa (pressure depth = (p - this) / (rho g))"))
    depth_gain: float = Field(0.6, gt=0, description="hybrid: heave per metre of depth error")
    heading_gain: float = Field(0.025, gt=0, description="hybrid: yaw per degree of heading error")
    heave_dead_zone: float = Field(0.25, ge=0, lt=1, description=(
        "hybrid: ArduSub's throttle dead zone as a fraction of half the stick travel (THR_DZ/400; "
        "default THR_DZ 100 -> 0.25); the depth approach commands at least this much heave"))
    goto_arrive_m: float = Field(0.3, gt=0, le=10, description=(
        "hybrid goto: the vehicle has arrived within this distance of the waypoint (with a position estimate)"))
    goto_max_stick: float = Field(0.5, gt=0, le=1, description=(
        "hybrid goto: the most surge and sway the goto commands together (with a position estimate)"))
    goto_body_surge: float = Field(0.3, gt=0, le=1, description=(
        "hybrid goto without a position estimate: the surge of the dead-reckoned run"))
    goto_body_speed_mps: float = Field(0.172, gt=0, le=5, description=(
        "hybrid goto without a position estimate: the vehicle's speed at goto_body_surge, m/s (0.172 measured "
        "on Trepang's simulator at surge 0.3; measure your vehicle's)"))
    pump_method: Literal["button", "servo", "none"] = Field("servo", description=(
        "how the pump/gripper is driven: 'button' holds a MANUAL_CONTROL button (ArduSub BTNn_FUNCTION, "
        "e.g. servo_1_max_momentary or relay_1_momentary), 'servo' sends MAV_CMD_DO_SET_SERVO"))
    pump_button: int = Field(9, ge=0, le=15, description="MANUAL_CONTROL button index of the pump")
    pump_servo_channel: int = Field(9, ge=1, le=16, description="servo output of the pump (pump_method=servo)")
    pump_pwm_on: int = Field(1900, ge=800, le=2200)
    pump_pwm_off: int = Field(1100, ge=800, le=2200)
    passthrough: str | None = Field(None, description=(
        "optional MAVLink endpoint for QGroundControl / MAVProxy, e.g. udpout:127.0.0.1:14550"))
    passthrough_control: Literal["block", "allow"] = Field("block", description=(
        "MANUAL_CONTROL / RC_CHANNELS_OVERRIDE from the pass-through GCS: block (warn) or allow (warn)"))
    command_retries: int = Field(3, ge=1, le=10, description="COMMAND_LONG attempts before TIMEOUT")
    stream_rates_hz: dict[str, float] = Field(
        default_factory=lambda: {"ATTITUDE": 25.0, "VFR_HUD": 4.0, "GLOBAL_POSITION_INT": 5.0,
                                 "SCALED_PRESSURE2": 5.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0,
                                 "LOCAL_POSITION_NED": 10.0, "DISTANCE_SENSOR": 5.0},
        description=("telemetry the gateway asks the vehicle for (MAV_CMD_SET_MESSAGE_INTERVAL, per link, each "
                     "time the link comes up): ArduSub's stream rates on a fresh port may be 0; {} asks nothing. "
                     "ATTITUDE's time_boot_ms is the vehicle clock's tick: at 25 Hz a 300 ms timeout is "
                     "resolved to 40 ms"))
    telemetry_max_hz: float = Field(50.0, gt=0, description="telemetry publish rate cap")
    telemetry_idle_s: float = Field(0.25, gt=0, description="telemetry is republished at least this often")

    @field_validator("water")
    @classmethod
    def _water(cls, value: str) -> str:
        ardusub.water_density(value)
        return value


class VehicleGatewayService(Service):
    """MAVLink link to ArduSub: telemetry, command arbitration by mode, failsafes."""

    Settings = GatewaySettings
    description = ("The vehicle gateway: the only process that talks MAVLink to the ROV (ArduSub on a BlueROV2, "
                   "ArduSub SITL, or Trepang's simulator).")

    @classmethod
    def add_arguments(cls, parser: ArgumentParser) -> None:
        parser.add_argument("--mavlink", type=mavlink_address, metavar="ADDRESS",
                            help="the vehicle's MAVLink address, e.g. tcp:127.0.0.1:5760 (TREPANG_VEHICLE_GATEWAY_MAVLINK)")

    @classmethod
    def settings_overrides(cls, args: Namespace) -> dict[str, Any]:
        return {"mavlink": args.mavlink} if args.mavlink else {}

    def start(self) -> None:
        cfg: GatewaySettings = self.settings
        self.vehicle = VehicleState(water_density=ardusub.water_density(cfg.water),
                                    surface_pressure_hpa=cfg.surface_pressure_hpa, vehicle_system=cfg.target_system)
        self.arbiter = Arbiter(ArbiterConfig(
            timeouts_s={"pilot": cfg.pilot_timeout_s, "servo": cfg.servo_timeout_s, "policy": cfg.policy_timeout_s},
            override_dead_band=cfg.override_dead_band, yaw_dead_band=cfg.yaw_dead_band,
            autonomous_suspend_s=cfg.autonomous_suspend_s, mode_stale_s=cfg.mode_stale_s,
            depth_gain=cfg.depth_gain, heading_gain=cfg.heading_gain,
            heave_dead_zone=cfg.heave_dead_zone,
            waypoint=WaypointConfig(arrive_m=cfg.goto_arrive_m, max_stick=cfg.goto_max_stick,
                                    body_surge=cfg.goto_body_surge, body_speed_mps=cfg.goto_body_speed_mps)))
        self.second_source = SecondSourceDetector(cfg.source_system, cfg.source_component)
        self._lock = threading.Lock()
        self._last_decision: Decision | None = None
        self._last_sent: Command | None = None
        self._last_telemetry = 0.0
        self.pump = PumpDriver(PumpConfig(cfg.pump_method, cfg.pump_button, cfg.pump_servo_channel,
                                          cfg.pump_pwm_on, cfg.pump_pwm_off))
        self.mode_follower = ArduSubModeFollower({OperatingMode.pilot: cfg.pilot_ardusub_mode,
                                                  OperatingMode.hybrid: cfg.hybrid_ardusub_mode,
                                                  OperatingMode.autonomous: cfg.autonomous_ardusub_mode},
                                                 enabled=cfg.manage_ardusub_mode)
        self._mode_worker: threading.Thread | None = None
        self.counters = {"mode_events": 0, "warnings": 0, "neutral_failsafes": 0, "requests": 0,
                         "stale_commands": 0, "unstamped_commands": 0}

        self.clock = VehicleClock()
        self._host_started = time.monotonic()
        self._received: dict[str, Received | None] = {"pilot": None, "servo": None, "policy": None}
        self._lateness = {name: LatenessFilter(timeout, cfg.sender_clock_window_s,
                                               same_clock=name in cfg.vehicle_stamped_sources)
                          for name, timeout in self.arbiter.config.timeouts_s.items()}
        self._lateness_lock = threading.Lock()
        bus = self.bus
        self._mode = bus.latest(topics.MODE)
        for name, topic in (("pilot", topics.CMD_PILOT), ("servo", topics.CMD_SERVO), ("policy", topics.CMD_POLICY)):
            bus.subscribe(topic, self._receiver(name))
        self._telemetry_pub = bus.publisher(topics.TELEMETRY)
        self._event_pub = bus.publisher(topics.VEHICLE_EVENT)
        self._warning_pub = bus.publisher(topics.VEHICLE_WARNING)
        bus.serve(topics.VEHICLE_REQUEST, self._on_request)

        self.link = MavlinkLink(cfg.mavlink, cfg.baud, cfg.source_system, cfg.source_component,
                                cfg.target_system, cfg.heartbeat_hz, cfg.link_lost_s, cfg.reconnect_after_s,
                                on_message=self._on_message, on_state=self._on_link_state,
                                passthrough=cfg.passthrough, on_passthrough_control=self._on_gcs_control)
        self.link.start()
        self.log.info("vehicle gateway: MAVLink %s, MANUAL_CONTROL at %.0f Hz as system %d/%d%s",
                      cfg.mavlink, cfg.output_hz, cfg.source_system, cfg.source_component,
                      f", GCS pass-through {cfg.passthrough}" if cfg.passthrough else "")

    # ------------------------------------------------------------------ clocks
    def _receiver(self, name: str):
        def receive(command: Command) -> None:  # on a Zenoh thread: stamp the arrival on both clocks
            host_s, vehicle_s = time.monotonic(), self.clock.now()
            lateness = self._lateness_of(name, command, host_s)
            if lateness is not None:  # the newest on-time command replaces the one held
                self._received[name] = Received(command, vehicle_s, host_s, lateness.late_s)
        return receive

    def _lateness_of(self, name: str, command: Command, host_s: float) -> Lateness | None:
        """The command's lateness by its stamp (:mod:`.lateness`), or None: stale on arrival or
        unstamped, so never applied (counted; logged once per burst)."""
        if command.stamp_ns <= 0:
            self.counters["unstamped_commands"] += 1
            if self.counters["unstamped_commands"] == 1:
                self.log.warning("%s: a command without stamp_ns dropped (it cannot be aged); "
                                 "publish commands through shared.bus, which stamps them", name)
            return None
        check = self._lateness[name]
        if check.same_clock:  # stamped on the vehicle clock: late by its stamp's age on arrival
            with self._lock:
                arrival_ns = self.vehicle.stamp_ns()
            if arrival_ns is None:
                return ON_TIME
        else:
            arrival_ns = round(host_s * 1e9)
        with self._lateness_lock:
            lateness = check.check(command.stamp_ns, arrival_ns)
        if lateness.stale:
            self.counters["stale_commands"] += 1
            if lateness.burst_started:
                self.log.warning("%s: a command %.2f s late on arrival by its stamp (timeout %.2f s): dropped, and "
                                 "the rest of this burst with it (queued during a link or bus outage, or the "
                                 "sender's clock stepped back); counted in stale_commands", name,
                                 lateness.late_s, check.timeout_s)
        return None if lateness.stale else lateness

    def _control_now(self) -> float:
        """The arbiter's clock: the vehicle clock once the vehicle has reported one, else the host's."""
        now = self.clock.now()
        return now if now is not None else time.monotonic() - self._host_started

    def _command_ages(self) -> dict[str, tuple[Command | None, float]]:
        cfg: GatewaySettings = self.settings
        host_now = time.monotonic()
        vehicle_now = self.clock.now()
        with self._lock:
            vehicle_now_ns = self.vehicle.stamp_ns()
        ages = {}
        for name, received in self._received.items():
            timeout = self.arbiter.config.timeouts_s.get(name, 0.3)
            age = command_age_s(received, vehicle_now, host_now, max(timeout, cfg.host_timeout_s), vehicle_now_ns,
                                stamped=name in cfg.vehicle_stamped_sources)
            ages[name] = (received.command if received is not None else None, age)
        return ages

    # ------------------------------------------------------------------ vehicle side (reader thread)
    def _on_message(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        warning = self.second_source.observe(kind, msg.get_srcSystem(), msg.get_srcComponent(), now)
        if warning:
            self._warn("second_control_source", warning)
        with self._lock:
            changed = self.vehicle.update(msg, now)
            boot_s = self.vehicle.boot_time_s
        self.clock.observe(boot_s)
        if changed and now - self._last_telemetry >= 1.0 / self.settings.telemetry_max_hz:
            self._publish_telemetry(now)

    def _on_link_state(self, old: str, new: str) -> None:
        if new == "lost":
            self._warn("link_lost", f"vehicle link lost: no heartbeat for {self.settings.link_lost_s:.1f} s "
                                    f"on {self.settings.mavlink}")
        elif new == "up" and old == "lost":
            self.log.info("vehicle link back; staying in pilot mode until told otherwise")
        if new == "up" and self.settings.stream_rates_hz:
            threading.Thread(target=self._request_streams, name="stream-rates", daemon=True).start()
        self._publish_telemetry(time.monotonic())

    def _request_streams(self) -> None:
        """Ask for the telemetry the holds and the operator need, at known rates."""
        refused = []
        for name, hz in self.settings.stream_rates_hz.items():
            message_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{name.upper()}", None)
            if message_id is None or hz <= 0:
                refused.append(f"{name} (unknown)")
                continue
            outcome = self.link.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), 1e6 / hz), 1.5, 2)
            if not outcome.ok:
                refused.append(f"{name} ({outcome.result})")
        if refused:
            self.log.warning("the vehicle did not set these stream rates: %s", ", ".join(refused))

    def _on_gcs_control(self, msg: Any) -> bool:
        warning = self.second_source.observe(msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(),
                                             time.monotonic(), via="GCS pass-through")
        if warning:
            self._warn("second_control_source", warning + (" (blocked by the gateway)"
                                                           if self.settings.passthrough_control == "block" else ""))
        return self.settings.passthrough_control == "allow"

    def _warn(self, code: str, message: str) -> None:
        self.counters["warnings"] += 1
        self.log.warning("%s: %s", code, message)
        try:
            self._warning_pub.put(OperatorWarning(code=code, message=message))
        except Exception:
            self.log.exception("warning publish failed")

    # ------------------------------------------------------------------ telemetry
    def _publish_telemetry(self, now: float) -> None:
        with self._lock:
            v = self.vehicle
            depth, source = v.depth
            decision = self._last_decision
            link = self.link.state(now)
            telemetry = Telemetry(
                link=LinkState(link), armed=v.armed, ardusub_mode=v.ardusub_mode, custom_mode=v.custom_mode,
                system_status=v.system_status, depth_m=depth, depth_source=source, roll_rad=v.roll_rad,
                pitch_rad=v.pitch_rad, yaw_rad=v.yaw_rad, heading_deg=v.heading_deg, battery_v=v.battery_v,
                battery_pct=v.battery_pct, pump_on=bool(self._last_sent.pump) if self._last_sent else False,
                mode=self.arbiter.mode.value, command_source=decision.source if decision else "none",
                last_command=self._last_sent, failsafe=decision.failsafe if decision else "",
                depth_setpoint_m=decision.depth_setpoint_m if decision else None,
                heading_setpoint_deg=decision.heading_setpoint_deg if decision else None,
                goto_state=decision.goto_state if decision else "none",
                goto_distance_m=(min(1e5, round(decision.goto_distance_m, 3))   # the schema's bound
                                 if decision and decision.goto_distance_m is not None else None),
                # aged on the host clock the link reader stamps messages with (VehicleState.update)
                position=v.position_estimate(time.monotonic()), altitude_m=v.altitude_m(time.monotonic()),
                vehicle_time_s=v.boot_time_s, stamp_ns=v.stamp_ns() or 0)
            self._last_telemetry = now
        try:
            self._telemetry_pub.put(telemetry)
        except Exception:
            self.log.exception("telemetry publish failed")

    # ------------------------------------------------------------------ requests (Zenoh query thread)
    def _on_request(self, request: VehicleRequest, _blob: bytes | None) -> VehicleReply:
        self.counters["requests"] += 1
        retries = self.settings.command_retries
        if request.action in ("arm", "disarm"):
            if request.action == "disarm":
                self.pump.latch(None)  # the operator's pump latch ends with the dive
            outcome = self.link.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if request.action == "arm" else 0.0,),
                                             request.timeout_s, retries)
        elif request.action == "set_ardusub_mode":
            try:
                number = ardusub.mode_number(request.ardusub_mode or "")
            except ValueError as exc:
                return VehicleReply(ok=False, result="BAD_REQUEST", message=str(exc))
            outcome = self.link.command_long(MAV_CMD_DO_SET_MODE, (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                                   float(number)), request.timeout_s, retries)
            if outcome.ok:
                self.mode_follower.set_override(ardusub.mode_name(number))
        else:  # set_pump
            if request.pump is None:
                return VehicleReply(ok=False, result="BAD_REQUEST", message="set_pump needs pump: true or false")
            self.pump.latch(request.pump)
            if self.settings.pump_method == "servo":
                outcome = self._send_pump_servo(request.pump, request.timeout_s)
            elif self.settings.pump_method == "none":
                return VehicleReply(ok=False, result="UNSUPPORTED", message="pump_method is none")
            else:
                return VehicleReply(ok=True, result="MAV_RESULT_ACCEPTED",
                                    message=f"pump {'on' if request.pump else 'off'} (button {self.settings.pump_button})")
        if outcome.ok and request.action in ("arm", "disarm"):
            # ACK first, then the heartbeat shows it: wait briefly so a status read right after agrees.
            want = request.action == "arm"
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline and self.vehicle.armed != want:
                time.sleep(0.02)
        if not outcome.ok:
            self.log.warning("vehicle refused %s: %s %s", request.action, outcome.result, outcome.message)
        return VehicleReply(ok=outcome.ok, result=outcome.result, message=outcome.message)

    def _send_pump_servo(self, on: bool, timeout_s: float = 2.0):
        outcome = self.link.command_long(MAV_CMD_DO_SET_SERVO, self.pump.servo_pwm(on), timeout_s,
                                         self.settings.command_retries)
        self.pump.servo_result(on, outcome.ok)
        if not outcome.ok:  # PumpDriver sends it again on a later tick
            self.log.warning("pump %s refused: %s %s", "on" if on else "off", outcome.result, outcome.message)
        return outcome

    # ------------------------------------------------------------------ ArduSub mode following
    def _reconcile_ardusub_mode(self, now: float) -> None:
        vehicle_mode = self.vehicle.ardusub_mode if self.vehicle.custom_mode >= 0 else None
        in_flight = self._mode_worker is not None and self._mode_worker.is_alive()
        mode = self.arbiter.mode
        desired = self.mode_follower.due(now, mode, self.link.state(now) == "up", vehicle_mode, in_flight)
        if desired is not None:
            self._mode_worker = threading.Thread(target=self._set_ardusub_mode, args=(desired, mode),
                                                 name="ardusub-mode", daemon=True)
            self._mode_worker.start()

    def _set_ardusub_mode(self, desired: str, trepang_mode: OperatingMode) -> None:
        number = ardusub.mode_number(desired)
        outcome = self.link.command_long(MAV_CMD_DO_SET_MODE, (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                               float(number)), 2.0, self.settings.command_retries)
        action = self.mode_follower.outcome(desired, trepang_mode, outcome.ok, outcome.result)
        if action == "set":
            self.log.info("ArduSub mode %s for %s mode", desired, trepang_mode.value)
        elif action == "resend_set_mode":
            self.link.send_set_mode(number)
        else:
            self._warn("ardusub_mode_refused", f"the vehicle refused {desired}: {outcome.result} {outcome.message}")

    # ------------------------------------------------------------------ the control loop
    def _tick(self, now: float) -> None:
        """One control period. ``now`` is the host clock (the link, telemetry and request pacing);
        the arbiter runs on the vehicle clock (:meth:`_control_now`)."""
        link_up = self.link.state(now) == "up"
        vnow = self._control_now()
        mode_age = self._follow_control_plane(now, vnow, link_up)
        decision = self._decide(now, vnow, link_up, mode_age)
        command = self._drive(decision.command, now, link_up)
        self._report_failsafe(decision)
        with self._lock:
            self._last_decision = decision
            self._last_sent = command
        self._publish_mode_changes(decision.changes, now)
        self._reconcile_ardusub_mode(now)
        if now - self._last_telemetry >= self.settings.telemetry_idle_s:
            self._publish_telemetry(now)

    def _follow_control_plane(self, now: float, vnow: float, link_up: bool) -> float:
        """Take the control plane's newest ModeState; returns its age (0 before the first)."""
        mode_state, mode_age = self._mode.get_with_age()
        previous = self.arbiter.mode
        if mode_state is not None and self.arbiter.follow(mode_state, vnow, link_up):
            self.log.info("mode %s (revision %d: %s)", self.arbiter.mode.value, mode_state.revision,
                          mode_state.reason or "requested")
            self._publish_telemetry(now)
        if self.arbiter.mode is not previous:
            self.mode_follower.mode_changed()
        return mode_age if mode_state is not None else 0.0

    def _decide(self, now: float, vnow: float, link_up: bool, mode_age: float) -> Decision:
        """The arbiter's decision for this period, after a refused ArduSub mode's hand-back."""
        changes: list[ModeChange] = []
        refusal = self.mode_follower.take_refusal()
        if refusal and self.arbiter.mode is not OperatingMode.pilot:
            changes.append(self.arbiter.hand_back(refusal, vnow))
        with self._lock:
            depth, _ = self.vehicle.depth
            heading = self.vehicle.heading_deg
            position = self.vehicle.position_estimate(time.monotonic())
        if position is not None and not position.valid:
            position = None   # the goto closes its loop only on a position the autopilot trusts now
        decision = self.arbiter.step(vnow, Inputs(self._command_ages(), link_up, depth, heading, mode_age,
                                                  position))
        decision.changes[:0] = changes
        if decision.failsafe == "link_lost" and self.link.state(now) == "never":
            decision.failsafe = "no_link"  # not lost: never heard yet
        return decision

    def _drive(self, command: Command, now: float, link_up: bool) -> Command:
        """Send ``command`` (the pump's latch merged in) as MANUAL_CONTROL, and the pump servo
        when due; returns the command as sent."""
        pump = self.pump.demand(command.pump)
        if pump != command.pump:
            command = command.model_copy(update={"pump": pump})
        self.link.send_manual_control(ardusub.to_manual_control(command, self.pump.buttons(pump)))
        if self.pump.claim_servo_send(pump, link_up, now):
            threading.Thread(target=self._send_pump_servo, args=(pump,), daemon=True).start()
        return command

    def _report_failsafe(self, decision: Decision) -> None:
        if decision.failsafe and (self._last_decision is None or self._last_decision.failsafe != decision.failsafe):
            self.counters["neutral_failsafes"] += 1
            # A pilot who lets go of the sticks is ordinary; a lost link or a silent controller is not.
            level = 20 if decision.failsafe in ("pilot_silent", "no_link") else 30
            self.log.log(level, "failsafe: %s (neutral on all axes)", decision.failsafe)

    def _publish_mode_changes(self, changes: list[ModeChange], now: float) -> None:
        for change in changes:
            self.counters["mode_events"] += 1
            self.log.warning("mode %s -> %s: %s", change.from_mode.value, change.to_mode.value, change.reason)
            if change.to_mode is not change.from_mode:   # a goto ended by the pilot keeps ArduSub's mode
                self.mode_follower.mode_changed()
            self._event_pub.put(ModeEvent(from_mode=change.from_mode, to_mode=change.to_mode, reason=change.reason))
        if changes:
            self._publish_telemetry(now)

    def run(self, stop: threading.Event) -> None:
        # output_hz per vehicle second: at --speedup K the host sends K times as often, so the
        # simulator sees the same 25 Hz of its own time (its 3 s pilot-input failsafe is on sim time).
        self.loop = FixedRateLoop(self.settings.output_hz)
        self.log.info("control loop at %.0f Hz of vehicle time (%.0f Hz on this host)", self.settings.output_hz,
                      1.0 / self.loop.host_period_s)

        def on_error(_exc: BaseException) -> None:
            self.log.exception("control tick failed; sending neutral")
            self.link.send_manual_control(ardusub.NEUTRAL)

        self.loop.run(stop, lambda: self._tick(time.monotonic()), on_error)

    def close(self) -> None:
        link = getattr(self, "link", None)
        if link is not None:
            link.send_manual_control(ardusub.NEUTRAL)
            link.stop()

    def stats_detail(self) -> dict[str, Any]:
        link = getattr(self, "link", None)
        if link is None:
            return {}
        detail: dict[str, Any] = {"link": link.state(), "mavlink": self.settings.mavlink,
                                  "mode": self.arbiter.mode.value, "link_lost_count": link.monitor.lost_count,
                                  "second_sources": self.second_source.count, "guarded_values": self.arbiter.guarded,
                                  "bad_vehicle_values": self.vehicle.bad_values}
        detail.update(link.stats)
        detail.update(self.counters)
        loop = getattr(self, "loop", None)
        detail.update(ticks=loop.ticks if loop else 0, late_ticks=loop.late if loop else 0,
                      vehicle_time_s=self.clock.now(), vehicle_clock_stalled_s=self.clock.stalled_for() if self.clock.now() is not None else None)
        return {k: (round(v, 3) if math.isfinite(v) else None) if isinstance(v, float) else v
                for k, v in detail.items()}


if __name__ == "__main__":
    sys.exit(run_service(VehicleGatewayService))
