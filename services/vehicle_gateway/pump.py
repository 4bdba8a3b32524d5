"""The pump (suction sampler / gripper): what to drive and when to (re)send it. Pure logic:
no bus, no MAVLink; the service sends what this decides.

Two demands meet here: the controller's ``Command.pump`` every control period, and the
operator's ``set_pump`` request, a latch that holds until it is changed or the vehicle is
disarmed. The pump runs if either asks for it.

ArduSub drives an accessory in one of two ways (docs/vehicle_gateway.md, "pump / gripper"):

* ``button``: a MANUAL_CONTROL button held while the pump runs (ArduSub ``BTNn_FUNCTION``
  ``servo_1_max_momentary`` / ``relay_1_momentary``); it rides on every MANUAL_CONTROL, so
  nothing has to be retried;
* ``servo``: ``MAV_CMD_DO_SET_SERVO`` (channel, PWM) sent when the demand changes. The
  command can be refused or lost: then the servo's state is unknown and the command is sent
  again, at most once every :data:`SERVO_RETRY_S`, until the vehicle accepts it.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Literal

SERVO_RETRY_S = 1.0   # a refused DO_SET_SERVO is sent again after this long (host seconds)


@dataclass(frozen=True)
class PumpConfig:
    method: Literal["button", "servo", "none"] = "servo"
    button: int = 9            # MANUAL_CONTROL button index (method "button")
    servo_channel: int = 9     # servo output (method "servo")
    pwm_on: int = 1900
    pwm_off: int = 1100


class PumpDriver:
    """The operator's latch, the merged demand, and the DO_SET_SERVO retry state.

    ``sent`` is what the servo was last set to (or is being set to); None while unknown
    (never set, or the last command was refused). Thread-safe: the control loop claims a
    send, a worker thread reports its outcome."""

    def __init__(self, config: PumpConfig) -> None:
        self.config = config
        self.latched: bool | None = None
        self.sent: bool | None = None
        self.attempt_at = -math.inf
        self._lock = threading.Lock()

    def latch(self, on: bool | None) -> None:
        """The operator's ``set_pump`` (None releases the latch: the dive ended)."""
        self.latched = on

    def demand(self, commanded: bool) -> bool:
        """The pump state to drive: the controller's demand, or the operator's latch on top."""
        return commanded if self.latched is None else (commanded or self.latched)

    def buttons(self, on: bool) -> int:
        """The MANUAL_CONTROL button mask that holds the pump (0 unless method ``button``)."""
        return (1 << self.config.button) if on and self.config.method == "button" else 0

    def servo_pwm(self, on: bool) -> tuple[float, float]:
        """DO_SET_SERVO's (channel, PWM) for ``on``."""
        c = self.config
        return float(c.servo_channel), float(c.pwm_on if on else c.pwm_off)

    def claim_servo_send(self, on: bool, link_up: bool, now: float) -> bool:
        """True if DO_SET_SERVO for ``on`` should be sent now (and marks it sent): the demand
        differs from what the servo was set to, at once; after a refusal, again once
        :data:`SERVO_RETRY_S` has passed since the last attempt. Never while the link is down."""
        if self.config.method != "servo" or not link_up:
            return False
        with self._lock:
            wait = SERVO_RETRY_S if self.sent is None else 0.0
            if self.sent is on or now - self.attempt_at < wait:
                return False
            self.sent, self.attempt_at = on, now
            return True

    def servo_result(self, on: bool, accepted: bool) -> None:
        """The vehicle's answer to DO_SET_SERVO for ``on``: accepted, or unknown (retry)."""
        with self._lock:
            self.sent = on if accepted else None
