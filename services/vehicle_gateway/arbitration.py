"""Command arbitration by operating mode, the hold controllers of hybrid mode, and the
command failsafes (paper 002, section II.B). Pure logic: no bus, no MAVLink.

Paper 002 defines three operating modes; this module is how each one decides the
command that goes to the vehicle every control period (25 Hz):

* **pilot** ("pilot remotely operation"): the pilot's command passes through.
* **hybrid** ("autonomous orientation and depth controls ... in combination with
  pilot remote operation"): the pilot drives surge, sway and yaw; depth is held
  (ArduSub ALT_HOLD, plus a proportional approach to the mode's depth setpoint,
  below); heading is held whenever the pilot's yaw stick is centred.
* **autonomous** ("vision based autonomous capture"): the selected controller's
  command (``cmd/servo`` for the fuzzy servo, ``cmd/policy`` for the policy)
  drives the vehicle; a pilot command beyond the dead-band hands control back
  to the pilot at once.

The paper does not give the hold controllers. Our interpretation, stated once:

* depth: ArduSub's ALT_HOLD already holds the depth at which the heave stick is
  centred, so the gateway only has to bring the vehicle to the setpoint:
  ``heave = sign(e) * min(h_max, h_dz + k_d * |e|)`` with ``e = depth - depth_sp``
  (heave up +, depth down +), and 0 inside ``depth_tolerance_m`` so ArduSub's own
  loop holds. ``h_dz`` is ArduSub's throttle dead zone (THR_DZ): a smaller stick
  deflection is read as "hold here" and would stall the approach short of the
  setpoint.
* heading: ``yaw = clamp(k_h * wrap(heading_sp - heading), +-y_max)`` while the
  pilot's yaw is inside ``yaw_dead_band``. When the pilot turns and lets go, the
  new setpoint is the heading ``heading_capture_s`` after release (the turn has
  stopped by then), so the vehicle keeps the heading the pilot chose instead of
  swinging back.
* the pilot's heave is ignored in hybrid: depth belongs to the hold.
* goto (hybrid with ``ModeState.waypoint``, ``POST /api/v1/goto``): paper 001 (sec. V-C)
  says only that the robot "executes a maneuver to position itself along the human-gaze
  direction", paper 002's hybrid mode holds depth and heading; our choice is to keep both
  holds and let :mod:`.waypoint` drive surge and sway and move the heading setpoint. With a
  position estimate: heading towards the waypoint while farther than 1 m, each body axis
  ``sign(e) * min(0.5, 0.2 + 0.5 * (|e| - 0.08))`` minus a velocity damping, arrived within
  0.3 m, then the same law with an integral (a current's push) holds the place. Without
  one (a body-frame waypoint): turn to the bearing, surge 0.3 for ``(distance - 0.08 m) /
  0.172 m/s`` (measured on the simulator, :class:`.waypoint.WaypointConfig`), then hold
  depth and heading. The pilot owns the goto
  too: a pilot stick beyond ``override_dead_band`` ends it at once (a :class:`ModeChange`
  hybrid -> hybrid, "pilot took over the goto", which clears the waypoint at the control
  plane) and the pilot drives in hybrid from that period on; the heading setpoint becomes
  the heading of that moment. A pilot stick inside the band is ignored while the goto drives.

Failsafes (DESIGN.md "Safety rules"):

* a source silent for longer than its timeout (300 ms) is neutral on every axis,
  pump off: an old command is never repeated. The timeout is measured on the
  vehicle clock (DESIGN.md "Clocks"; :func:`command_age_s`), with a host-clock
  bound so that a frozen vehicle clock cannot keep an old command alive, and from
  when the command was sent: a command queued on the way (a link cut) is stale on
  arrival, never applied, and one on time ages by its lateness too (:mod:`.lateness`);
* the autonomous controller silent for ``autonomous_suspend_s`` (it crashed, it
  was killed) ends autonomous mode: control goes back to the pilot;
* the vehicle link lost ends hybrid and autonomous (they need the vehicle's
  depth and heading); when it returns the gateway stays in pilot;
* the control plane silent for ``mode_stale_s`` ends hybrid and autonomous too.

Mode changes the gateway makes by itself are returned as :class:`ModeChange`; the
service publishes them as ModeEvent and the control plane applies them. Until the
control plane's state reflects such a change, older ModeStates (same or lower
revision) are ignored, so a periodic republication cannot undo a hand-back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.vehicle_gateway.waypoint import WaypointConfig, WaypointController
from shared.angles import wrap_deg_180
from shared.schemas import Command, CommandSource, Controller, ModeState, OperatingMode, PositionEstimate, Waypoint


@dataclass
class ArbiterConfig:
    timeouts_s: dict[str, float] = field(default_factory=lambda: {"pilot": 0.3, "servo": 0.3, "policy": 0.3})
    override_dead_band: float = 0.15
    yaw_dead_band: float = 0.05
    autonomous_suspend_s: float = 1.0
    mode_stale_s: float = 3.5
    depth_gain: float = 0.6            # heave per metre of depth error
    depth_max_heave: float = 0.9
    depth_tolerance_m: float = 0.05
    heave_dead_zone: float = 0.25      # ArduSub THR_DZ (default 100 us of +-400) as a stick fraction
    heading_gain: float = 1.0 / 40.0   # yaw per degree of heading error
    heading_max_yaw: float = 0.5
    heading_tolerance_deg: float = 0.5
    heading_capture_s: float = 0.6
    waypoint: WaypointConfig = field(default_factory=WaypointConfig)


@dataclass
class Received:
    """A command as it arrived: the vehicle clock (s) and the host's monotonic clock at receipt,
    and how late it was then by its sender's stamp (:mod:`.lateness`): seconds it spent queued
    beyond the quickest path, already part of its age."""

    command: Command
    vehicle_s: float | None
    host_s: float
    late_s: float = 0.0


def command_age_s(received: Received | None, vehicle_now_s: float | None, host_now_s: float,
                  host_bound_s: float, vehicle_now_ns: int | None = None, stamped: bool = False) -> float:
    """A command's age for its source timeout, in seconds of vehicle time (DESIGN.md "Clocks").

    * The vehicle time elapsed since the command arrived (vehicle clock now minus the
      vehicle clock at receipt), whatever clock its sender stamps with: the operator's
      console stamps with its wall clock, which is not the simulator's clock at --speedup.
    * For a source that stamps on the vehicle clock (``stamped``: the autonomous
      controllers stamp each command with the vehicle time of the data it was computed
      from), also the stamp's age: a command computed from old data is old however
      recently it arrived.
    * The host-clock bound: a command the host received more than ``host_bound_s`` ago is
      stale (inf) whatever the vehicle clock says — a frozen clock, a silent bus or a
      stopped simulator can never keep the vehicle moving.
    * Without a vehicle clock (a vehicle that sends no ``time_boot_ms``), the host age.
    * Each starts at the command's lateness on arrival (``received.late_s``, on the sender's
      clock: a real vehicle's runs at the same rate), so a command queued on the way is as
      old as the time since it was sent, not since it arrived.
    """
    if received is None:
        return math.inf
    host_age = host_now_s - received.host_s + received.late_s
    if host_age > host_bound_s:
        return math.inf
    if vehicle_now_s is None or received.vehicle_s is None:
        return host_age
    age = vehicle_now_s - received.vehicle_s + received.late_s
    if stamped and vehicle_now_ns is not None and received.command.stamp_ns > 0:
        age = max(age, (vehicle_now_ns - received.command.stamp_ns) / 1e9)
    return age


@dataclass
class Inputs:
    """Latest command of each source with its age (seconds, inf if never)."""

    commands: dict[str, tuple[Command | None, float]]
    link_up: bool
    depth_m: float | None
    heading_deg: float | None
    mode_age_s: float = 0.0
    position: PositionEstimate | None = None   # the autopilot's estimate, only while it is valid


@dataclass
class ModeChange:
    from_mode: OperatingMode
    to_mode: OperatingMode
    reason: str


@dataclass
class Decision:
    command: Command
    source: str                      # which source drove it: pilot, servo, policy, hold, none
    failsafe: str = ""
    changes: list[ModeChange] = field(default_factory=list)
    depth_setpoint_m: float | None = None
    heading_setpoint_deg: float | None = None
    goto_state: str = "none"         # none, driving, arrived, holding, no_position (Telemetry.goto_state)
    goto_distance_m: float | None = None


NEUTRAL_AXES = {"surge": 0.0, "sway": 0.0, "heave": 0.0, "yaw": 0.0}


def _clamp(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-limit, min(limit, value))


def controller_source(controller: Controller) -> str:
    return "servo" if controller is Controller.fuzzy else "policy"


class Arbiter:
    def __init__(self, config: ArbiterConfig | None = None) -> None:
        self.config = config or ArbiterConfig()
        self.mode = OperatingMode.pilot
        self.controller = Controller.fuzzy
        self.revision = -1
        self.depth_setpoint: float | None = None
        self.heading_setpoint: float | None = None
        self.entered_at = 0.0
        self._ignore_upto: int | None = None   # revisions at or below are stale after our own change
        self._yaw_released_at: float | None = None
        self._pilot_was_yawing = False
        self.last_reason = ""
        self.guarded = 0                       # non-finite values replaced by neutral
        self.goto: WaypointController | None = None
        self._pending_waypoint: Waypoint | None = None   # taken up at the next hybrid period

    # ------------------------------------------------------------------ mode following
    def follow(self, state: ModeState, now: float, link_up: bool) -> bool:
        """Apply the control plane's ModeState if it is new. True if the mode changed."""
        if state.revision == self.revision and state.mode is self.mode:
            return False
        if self._ignore_upto is not None:
            if state.mode is not OperatingMode.pilot and state.revision <= self._ignore_upto:
                return False  # an older state republished before it saw our ModeEvent
            self._ignore_upto = None
        if state.mode is not OperatingMode.pilot and not link_up:
            # The control plane only grants these with the link up; if it went down
            # in between, stay in pilot and say so (the caller publishes the change).
            self.revision = state.revision
            self._ignore_upto = state.revision
            return False
        changed = state.mode is not self.mode or state.revision != self.revision
        mode_changed = state.mode is not self.mode
        self.revision = state.revision
        self.mode = state.mode
        self.controller = state.controller
        self.last_reason = state.reason
        if mode_changed:
            self.entered_at = now
        if state.mode is not OperatingMode.pilot:
            self.depth_setpoint = state.depth_m
            self.heading_setpoint = state.heading_deg
        else:
            self.depth_setpoint = self.heading_setpoint = None
        if state.mode is OperatingMode.hybrid and state.waypoint is not None:
            if self.goto is None or self.goto.waypoint != state.waypoint:
                self.goto, self._pending_waypoint = None, state.waypoint
        else:
            self.goto = self._pending_waypoint = None
        self._yaw_released_at = None
        self._pilot_was_yawing = False
        return changed and mode_changed

    def hand_back(self, reason: str, now: float) -> ModeChange:
        change = ModeChange(self.mode, OperatingMode.pilot, reason)
        self.mode = OperatingMode.pilot
        self._ignore_upto = self.revision
        self.depth_setpoint = self.heading_setpoint = None
        self.goto = self._pending_waypoint = None
        self.entered_at = now
        self.last_reason = reason
        return change

    def end_goto(self, reason: str, heading_deg: float | None) -> ModeChange:
        """The gateway ends the goto itself (the pilot took over): hybrid stays, the waypoint
        goes (the control plane clears it on the ModeEvent), the heading of now is held."""
        self.goto = self._pending_waypoint = None
        if heading_deg is not None:
            self.heading_setpoint = heading_deg
        self.last_reason = reason
        return ModeChange(OperatingMode.hybrid, OperatingMode.hybrid, reason)

    # ------------------------------------------------------------------ one control period
    def step(self, now: float, inputs: Inputs) -> Decision:
        cfg = self.config
        changes: list[ModeChange] = []
        if self.mode is not OperatingMode.pilot:
            if not inputs.link_up:
                changes.append(self.hand_back(f"vehicle link lost: {self.mode.value} suspended", now))
            elif inputs.mode_age_s > cfg.mode_stale_s:
                changes.append(self.hand_back(f"no mode from the control plane for {inputs.mode_age_s:.1f} s: "
                                               f"{self.mode.value} suspended", now))

        pilot, pilot_fresh = self._fresh("pilot", inputs)

        if self.mode is OperatingMode.autonomous:
            source = controller_source(self.controller)
            if pilot_fresh and not pilot.is_neutral(cfg.override_dead_band):
                axis, value = max(((k, getattr(pilot, k)) for k in NEUTRAL_AXES), key=lambda kv: abs(kv[1]))
                changes.append(self.hand_back(f"pilot override ({axis} {value:+.2f} beyond the "
                                               f"{cfg.override_dead_band:.2f} dead-band)", now))
            else:
                command, fresh = self._fresh(source, inputs)
                _, age = inputs.commands.get(source, (None, math.inf))
                # Silent since entry counts too: a controller that never spoke is not driving.
                silent_for = min(age, now - self.entered_at)
                if fresh:
                    return Decision(self._as(command, source), source, "", changes)
                if silent_for > cfg.autonomous_suspend_s:
                    changes.append(self.hand_back(f"{source} command silent for {silent_for:.1f} s: "
                                                   "autonomous suspended", now))
                else:
                    return Decision(self._neutral(), "none", f"{source}_silent", changes)

        if self.mode is OperatingMode.hybrid:
            return self._hybrid(now, inputs, pilot if pilot_fresh else None, changes)

        # pilot mode (also right after a hand-back: the pilot's command applies at once)
        if not inputs.link_up:
            failsafe = "link_lost"
        else:
            failsafe = "pilot_silent" if pilot is not None and not pilot_fresh else ""
        if pilot_fresh:
            return Decision(self._as(pilot, "pilot"), "pilot", failsafe, changes)
        return Decision(self._neutral(), "none", failsafe, changes)

    def _hybrid(self, now: float, inputs: Inputs, pilot: Command | None, changes: list[ModeChange]) -> Decision:
        cfg = self.config
        failsafe = "" if pilot is not None else "pilot_silent"
        depth, heading = inputs.depth_m, inputs.heading_deg
        if self.depth_setpoint is None and depth is not None:
            self.depth_setpoint = depth
        if self.heading_setpoint is None and heading is not None:
            self.heading_setpoint = heading

        heave = 0.0
        if depth is not None and self.depth_setpoint is not None:
            error = depth - self.depth_setpoint   # too deep -> positive -> heave up
            if abs(error) > cfg.depth_tolerance_m:
                magnitude = min(cfg.depth_max_heave, cfg.heave_dead_zone + cfg.depth_gain * abs(error))
                heave = _clamp(math.copysign(magnitude, error), 1.0)

        position = inputs.position
        position_ne = (position.north_m, position.east_m) if position is not None else None
        if self._pending_waypoint is not None:
            self.goto = WaypointController(self._pending_waypoint, cfg.waypoint, now, heading, position_ne)
            self._pending_waypoint = None
        if self.goto is not None and pilot is not None and not pilot.is_neutral(cfg.override_dead_band):
            axis, value = max(((k, getattr(pilot, k)) for k in NEUTRAL_AXES), key=lambda kv: abs(kv[1]))
            changes.append(self.end_goto(f"pilot took over the goto ({axis} {value:+.2f} beyond the "
                                         f"{cfg.override_dead_band:.2f} dead-band)", heading))
            self._yaw_released_at, self._pilot_was_yawing = None, False
        if self.goto is not None:
            velocity_ne = None
            if position is not None and position.vn_mps is not None and position.ve_mps is not None:
                velocity_ne = (position.vn_mps, position.ve_mps)
            out = self.goto.step(now, heading, position_ne, velocity_ne)
            if out.heading_deg is not None:
                self.heading_setpoint = out.heading_deg
            yaw = 0.0
            if heading is not None and self.heading_setpoint is not None:
                error = wrap_deg_180(self.heading_setpoint - heading)
                if abs(error) > cfg.heading_tolerance_deg:
                    yaw = _clamp(cfg.heading_gain * error, cfg.heading_max_yaw)
            command = Command(surge=self._guard(out.surge), sway=self._guard(out.sway), heave=self._guard(heave),
                              yaw=self._guard(yaw), pump=pilot.pump if pilot is not None else False,
                              source=CommandSource.gateway)
            return Decision(command, "goto", failsafe, changes, self.depth_setpoint, self.heading_setpoint,
                            out.state, out.distance_m)

        pilot_yaw = pilot.yaw if pilot is not None else 0.0
        if abs(pilot_yaw) > cfg.yaw_dead_band:
            yaw = pilot_yaw
            self._pilot_was_yawing = True
            self._yaw_released_at = None
        else:
            yaw = 0.0
            if self._pilot_was_yawing:
                self._pilot_was_yawing = False
                self._yaw_released_at = now
            if self._yaw_released_at is not None:
                if now - self._yaw_released_at >= cfg.heading_capture_s and heading is not None:
                    self.heading_setpoint = heading     # keep the heading the pilot turned to
                    self._yaw_released_at = None
            elif heading is not None and self.heading_setpoint is not None:
                error = wrap_deg_180(self.heading_setpoint - heading)
                if abs(error) > cfg.heading_tolerance_deg:
                    yaw = _clamp(cfg.heading_gain * error, cfg.heading_max_yaw)

        surge = pilot.surge if pilot is not None else 0.0
        sway = pilot.sway if pilot is not None else 0.0
        pump = pilot.pump if pilot is not None else False
        command = Command(surge=self._guard(surge), sway=self._guard(sway), heave=self._guard(heave),
                          yaw=self._guard(yaw), pump=pump, source=CommandSource.pilot)
        return Decision(command, "pilot+hold" if pilot is not None else "hold", failsafe, changes,
                        self.depth_setpoint, self.heading_setpoint)

    # ------------------------------------------------------------------ helpers
    def _fresh(self, source: str, inputs: Inputs) -> tuple[Command | None, bool]:
        command, age = inputs.commands.get(source, (None, math.inf))
        return command, command is not None and age <= self.config.timeouts_s.get(source, 0.3)

    def _guard(self, value: float) -> float:
        if not math.isfinite(value):
            self.guarded += 1
            return 0.0
        return max(-1.0, min(1.0, value))

    def _as(self, command: Command, source: str) -> Command:
        return Command(surge=self._guard(command.surge), sway=self._guard(command.sway),
                       heave=self._guard(command.heave), yaw=self._guard(command.yaw), pump=command.pump,
                       source=CommandSource(source))

    @staticmethod
    def _neutral() -> Command:
        return Command(source=CommandSource.gateway)
