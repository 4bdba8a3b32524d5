"""The operating-mode state machine (paper 002, section II.B: pilot, hybrid, autonomous).

Pure logic: it knows nothing of the bus or HTTP. The control plane feeds it the
vehicle's state and which services are alive, and publishes what it decides.

Transitions:

* to ``pilot`` — always allowed: the pilot always wins.
* to ``hybrid`` — needs the vehicle link (depth and heading are held on the
  vehicle, ArduSub ALT_HOLD) and a depth: the requested one, or the current
  depth; the heading setpoint defaults to the current heading.
* to ``autonomous`` — needs the link, an armed vehicle, and the chosen
  controller's processes alive and ready: ``fuzzy`` needs a detector and the
  fuzzy servo, ``policy`` needs the gaze encoder and the policy; ``target`` gaze
  (the controller goes for the organism the pilot selected by looking, paper 001)
  needs gaze tasking too. A process alive in state ``degraded`` (its stats say
  so: no model loaded, say) is not ready; the refusal names it and says why
  (``degraded``: service -> reason). ``target`` is kept across requests that do
  not give it.
* goto (:meth:`ModeMachine.goto`, ``POST /api/v1/goto``) — hybrid with a
  ``waypoint`` the gateway drives to and holds (paper 001 sec. V-C: the robot
  positions itself where the gaze points): needs the link and an armed vehicle
  (a disarmed one would set off by itself at the next arming); the depth
  setpoint is the hybrid one when already hybrid, else the current depth, the
  heading the current one. Every requested transition clears the waypoint;
  :meth:`ModeMachine.cancel_goto` clears it and stays hybrid.

While autonomous, the machine falls back to pilot by itself when the vehicle
disarms, the link is lost, or a required process disappears or degrades; the
gateway's own hand-backs (pilot override, failsafes) arrive as :class:`ModeEvent`,
and so does its end of a goto the pilot took over (hybrid -> hybrid: the waypoint
is cleared). The waypoint lives only in hybrid: any other mode clears it.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

from shared.schemas import Controller, ModeEvent, ModeRequest, ModeState, OperatingMode, Waypoint

REQUIRED_SERVICES: dict[Controller, tuple[str, ...]] = {
    Controller.fuzzy: ("detector", "fuzzy_servo"),
    Controller.policy: ("gaze_encoder", "policy"),
}
# what each autonomous target needs besides the controller's own processes
TARGET_SERVICES: dict[str, tuple[str, ...]] = {"any": (), "gaze": ("gaze_tasking",)}
# how to start a service a refusal names, where `trepang up` alone does not start it
HOW_TO_START: dict[str, str] = {
    "gaze_tasking": "start it beside a gaze tracker: `trepang up --only ... gaze_tracker gaze_tasking`, "
                    "or `trepang run gaze_tasking`",
}


def required_services(controller: Controller, target: str) -> tuple[str, ...]:
    """The processes autonomous mode needs alive and ready with this controller and target."""
    return REQUIRED_SERVICES[controller] + TARGET_SERVICES[target]


class TransitionRefused(Exception):
    """A transition not allowed now; the message says why and what to do."""


@dataclass
class VehicleReadiness:
    """What a mode transition checks about the vehicle, from its newest telemetry: hybrid and
    autonomous need the link up; autonomous needs the vehicle armed; hybrid takes the depth and
    heading as setpoints when the request gives none."""

    link_up: bool = False
    armed: bool = False
    depth_m: float | None = None
    heading_deg: float | None = None


class ModeMachine:
    def __init__(self) -> None:
        self.state = ModeState()
        # The API's worker threads and bus callbacks both drive the machine.
        self.lock = threading.RLock()

    def _set(self, **changes) -> ModeState:
        data = self.state.model_dump(exclude={"seq", "stamp_ns", "schema_version"})
        data.update(changes)
        if data["mode"] is not OperatingMode.hybrid:
            data["waypoint"] = None   # a goto is a hybrid-mode thing
        data["revision"] = self.state.revision + 1
        self.state = ModeState(**data)
        return self.state

    def request(self, req: ModeRequest, vehicle: VehicleReadiness, alive: set[str],
                degraded: Mapping[str, str] | None = None) -> ModeState:
        """Apply a requested transition, or raise :class:`TransitionRefused`. ``degraded``:
        the services alive but not ready, each with its reason."""
        with self.lock:
            return self._request(req, vehicle, alive, degraded or {})

    def _request(self, req: ModeRequest, vehicle: VehicleReadiness, alive: set[str],
                 degraded: Mapping[str, str]) -> ModeState:
        target = req.target or self.state.target
        if req.mode is OperatingMode.pilot:
            return self._set(mode=OperatingMode.pilot, target=target, reason="requested")
        if not vehicle.link_up:
            raise TransitionRefused(f"{req.mode.value} needs the vehicle link, which is down "
                                    "(is the vehicle gateway running and the vehicle connected?)")
        if req.mode is OperatingMode.hybrid:
            depth = req.depth_m if req.depth_m is not None else vehicle.depth_m
            if depth is None:
                raise TransitionRefused("hybrid needs a depth setpoint: give depth_m (the vehicle reports no depth)")
            heading = req.heading_deg if req.heading_deg is not None else vehicle.heading_deg
            return self._set(mode=OperatingMode.hybrid, depth_m=depth, heading_deg=heading, target=target,
                             waypoint=None, reason="requested")
        controller = req.controller or self.state.controller
        if not vehicle.armed:
            raise TransitionRefused("autonomous needs an armed vehicle: POST /api/v1/arm first")
        what = f"autonomous with the {controller.value} controller" + (" and target gaze" if target == "gaze" else "")
        needed = required_services(controller, target)
        missing = [name for name in needed if name not in alive]
        if missing:
            hints = "".join(f" ({name}: {HOW_TO_START[name]})" for name in missing if name in HOW_TO_START)
            raise TransitionRefused(f"{what} needs {' and '.join(missing)} running; none alive{hints}")
        unready = [name for name in needed if name in degraded]
        if unready:
            raise TransitionRefused(f"{what} needs {' and '.join(unready)} ready; "
                                    + "; ".join(f"{name} is degraded: {degraded[name]}" for name in unready))
        depth = req.depth_m if req.depth_m is not None else self.state.depth_m
        heading = req.heading_deg if req.heading_deg is not None else self.state.heading_deg
        return self._set(mode=OperatingMode.autonomous, controller=controller, depth_m=depth,
                         heading_deg=heading, target=target, reason="requested")

    def goto(self, waypoint: Waypoint, vehicle: VehicleReadiness, reason: str) -> ModeState:
        """Hybrid mode driving to ``waypoint`` (module docstring), or :class:`TransitionRefused`."""
        with self.lock:
            if not vehicle.link_up:
                raise TransitionRefused("goto needs the vehicle link, which is down "
                                        "(is the vehicle gateway running and the vehicle connected?)")
            if not vehicle.armed:
                raise TransitionRefused("goto needs an armed vehicle: POST /api/v1/arm first")
            hybrid = self.state.mode is OperatingMode.hybrid
            depth = self.state.depth_m if hybrid and self.state.depth_m is not None else vehicle.depth_m
            if depth is None:
                raise TransitionRefused("goto needs a depth to hold: the vehicle reports no depth")
            heading = vehicle.heading_deg if vehicle.heading_deg is not None else self.state.heading_deg
            return self._set(mode=OperatingMode.hybrid, depth_m=depth, heading_deg=heading, waypoint=waypoint,
                             reason=reason)

    def cancel_goto(self, vehicle: VehicleReadiness) -> ModeState | None:
        """Clear the waypoint: hybrid stays, holding the depth setpoint and the heading of now.
        None when there is no goto (nothing changes)."""
        with self.lock:
            if self.state.waypoint is None:
                return None
            heading = vehicle.heading_deg if vehicle.heading_deg is not None else self.state.heading_deg
            return self._set(waypoint=None, heading_deg=heading, reason="goto cancelled")

    def observe(self, vehicle: VehicleReadiness, alive: set[str],
                degraded: Mapping[str, str] | None = None) -> ModeState | None:
        """Fall back to pilot when autonomous (or hybrid) can no longer hold.
        Returns the new state if it changed."""
        with self.lock:
            return self._observe(vehicle, alive, degraded or {})

    def _observe(self, vehicle: VehicleReadiness, alive: set[str], degraded: Mapping[str, str]) -> ModeState | None:
        mode = self.state.mode
        if mode is OperatingMode.pilot:
            return None
        if not vehicle.link_up:
            return self._set(mode=OperatingMode.pilot, reason="vehicle link lost")
        if mode is OperatingMode.hybrid and self.state.waypoint is not None and not vehicle.armed:
            # a disarmed vehicle would set off for the waypoint by itself at the next arming
            return self._set(waypoint=None, heading_deg=vehicle.heading_deg if vehicle.heading_deg is not None
                             else self.state.heading_deg, reason="vehicle disarmed: goto cancelled")
        if mode is OperatingMode.autonomous:
            if not vehicle.armed:
                return self._set(mode=OperatingMode.pilot, reason="vehicle disarmed")
            needed = required_services(self.state.controller, self.state.target)
            missing = [n for n in needed if n not in alive]
            if missing:
                return self._set(mode=OperatingMode.pilot, reason=f"{' and '.join(missing)} stopped")
            unready = [n for n in needed if n in degraded]
            if unready:
                return self._set(mode=OperatingMode.pilot,
                                 reason="; ".join(f"{n} degraded: {degraded[n]}" for n in unready))
        return None

    def external(self, event: ModeEvent, heading_deg: float | None = None) -> ModeState | None:
        """A change the gateway made by itself (pilot override, failsafe). Hybrid -> hybrid is the
        gateway ending a goto (the pilot took over): the waypoint goes, and the heading of now
        (``heading_deg``, from the telemetry) becomes the setpoint, as the gateway holds it."""
        with self.lock:
            if event.to_mode is OperatingMode.hybrid and event.from_mode is OperatingMode.hybrid:
                if self.state.mode is not OperatingMode.hybrid or self.state.waypoint is None:
                    return None
                heading = heading_deg if heading_deg is not None else self.state.heading_deg
                return self._set(waypoint=None, heading_deg=heading, reason=event.reason)
            if event.to_mode is self.state.mode:
                return None
            return self._set(mode=event.to_mode, reason=event.reason)
