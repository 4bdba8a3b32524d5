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
  fuzzy servo, ``policy`` needs the gaze encoder and the policy. A process
  alive in state ``degraded`` (its stats say so: no model loaded, say) is not
  ready; the refusal names it and says why (``degraded``: service -> reason).

While autonomous, the machine falls back to pilot by itself when the vehicle
disarms, the link is lost, or a required process disappears or degrades; the
gateway's own hand-backs (pilot override, failsafes) arrive as :class:`ModeEvent`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

from shared.schemas import Controller, ModeEvent, ModeRequest, ModeState, OperatingMode

REQUIRED_SERVICES: dict[Controller, tuple[str, ...]] = {
    Controller.fuzzy: ("detector", "fuzzy_servo"),
    Controller.policy: ("gaze_encoder", "policy"),
}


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
        if req.mode is OperatingMode.pilot:
            return self._set(mode=OperatingMode.pilot, reason="requested")
        if not vehicle.link_up:
            raise TransitionRefused(f"{req.mode.value} needs the vehicle link, which is down "
                                    "(is the vehicle gateway running and the vehicle connected?)")
        if req.mode is OperatingMode.hybrid:
            depth = req.depth_m if req.depth_m is not None else vehicle.depth_m
            if depth is None:
                raise TransitionRefused("hybrid needs a depth setpoint: give depth_m (the vehicle reports no depth)")
            heading = req.heading_deg if req.heading_deg is not None else vehicle.heading_deg
            return self._set(mode=OperatingMode.hybrid, depth_m=depth, heading_deg=heading, reason="requested")
        controller = req.controller or self.state.controller
        if not vehicle.armed:
            raise TransitionRefused("autonomous needs an armed vehicle: POST /api/v1/arm first")
        missing = [name for name in REQUIRED_SERVICES[controller] if name not in alive]
        if missing:
            raise TransitionRefused(f"autonomous with the {controller.value} controller needs "
                                    f"{' and '.join(missing)} running; none alive")
        unready = [name for name in REQUIRED_SERVICES[controller] if name in degraded]
        if unready:
            raise TransitionRefused(f"autonomous with the {controller.value} controller needs "
                                    f"{' and '.join(unready)} ready; "
                                    + "; ".join(f"{name} is degraded: {degraded[name]}" for name in unready))
        depth = req.depth_m if req.depth_m is not None else self.state.depth_m
        heading = req.heading_deg if req.heading_deg is not None else self.state.heading_deg
        return self._set(mode=OperatingMode.autonomous, controller=controller, depth_m=depth,
                         heading_deg=heading, reason="requested")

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
        if mode is OperatingMode.autonomous:
            if not vehicle.armed:
                return self._set(mode=OperatingMode.pilot, reason="vehicle disarmed")
            missing = [n for n in REQUIRED_SERVICES[self.state.controller] if n not in alive]
            if missing:
                return self._set(mode=OperatingMode.pilot, reason=f"{' and '.join(missing)} stopped")
            unready = [n for n in REQUIRED_SERVICES[self.state.controller] if n in degraded]
            if unready:
                return self._set(mode=OperatingMode.pilot,
                                 reason="; ".join(f"{n} degraded: {degraded[n]}" for n in unready))
        return None

    def external(self, event: ModeEvent) -> ModeState | None:
        """A change the gateway made by itself (pilot override, failsafe)."""
        with self.lock:
            if event.to_mode is self.state.mode:
                return None
            return self._set(mode=event.to_mode, reason=event.reason)
