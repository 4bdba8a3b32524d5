"""ArduSub's flight mode made to follow Trepang's operating mode. Pure logic: no bus, no
MAVLink; the service sends what this decides.

Each Trepang mode has an ArduSub mode (``pilot_ardusub_mode``, ``hybrid_ardusub_mode``,
``autonomous_ardusub_mode``; docs/vehicle_gateway.md, "Modes"). When the vehicle reports
another one, the gateway sets it with ``MAV_CMD_DO_SET_MODE`` (one attempt in flight, the
next at most every :data:`RETRY_S`). An operator's explicit ``set_ardusub_mode`` overrides
the table until Trepang's mode changes. The outcome of an attempt decides what follows:

* accepted: done;
* no answer (TIMEOUT): for a vehicle that does not acknowledge the command, the
  fire-and-forget SET_MODE message is sent instead;
* refused: the operator is warned, and hybrid or autonomous, which need that ArduSub mode
  (ALT_HOLD's depth hold), is suspended: control goes back to the pilot.
"""

from __future__ import annotations

import math
import threading
from typing import Literal

from shared.schemas import OperatingMode

RETRY_S = 2.0   # host seconds between two attempts to set the same mode

Outcome = Literal["set", "resend_set_mode", "refused"]


class ArduSubModeFollower:
    """Which ArduSub mode to ask for, when, and what a refusal means.

    ``modes`` maps each Trepang mode to its ArduSub mode name. Thread-safe: the control
    loop asks :meth:`due`, a worker thread reports :meth:`outcome`."""

    def __init__(self, modes: dict[OperatingMode, str], enabled: bool = True) -> None:
        self.modes = dict(modes)
        self.enabled = enabled
        self.override: str | None = None
        self.attempt_at = -math.inf
        self._refused: str | None = None
        self._lock = threading.Lock()

    def desired(self, mode: OperatingMode) -> str:
        """The ArduSub mode for Trepang's ``mode`` (the operator's override first)."""
        return self.override or self.modes[mode]

    def set_override(self, ardusub_mode: str) -> None:
        """The operator set ``ardusub_mode`` explicitly: keep it until Trepang's mode changes."""
        self.override = ardusub_mode

    def mode_changed(self) -> None:
        """Trepang's mode changed: the table's mode again, and at once (no retry pause)."""
        self.override = None
        self.attempt_at = -math.inf

    def due(self, now: float, mode: OperatingMode, link_up: bool, vehicle_mode: str | None,
            attempt_in_flight: bool) -> str | None:
        """The ArduSub mode to set now, or None: following is off, the link is down, the
        vehicle's mode is not known yet (``vehicle_mode`` None) or already right, an attempt
        is in flight, or the last one was less than :data:`RETRY_S` ago. A returned mode
        counts as an attempt."""
        if not self.enabled or not link_up or vehicle_mode is None:
            return None
        desired = self.desired(mode)
        if vehicle_mode == desired or attempt_in_flight or now - self.attempt_at < RETRY_S:
            return None
        self.attempt_at = now
        return desired

    def outcome(self, desired: str, mode: OperatingMode, accepted: bool, result: str) -> Outcome:
        """Fold in the vehicle's answer to DO_SET_MODE ``desired`` asked for in ``mode``."""
        if accepted:
            return "set"
        if result == "TIMEOUT":
            return "resend_set_mode"
        if mode is not OperatingMode.pilot:
            with self._lock:
                self._refused = f"the vehicle refused {desired} ({result}): {mode.value} suspended"
        return "refused"

    def take_refusal(self) -> str | None:
        """The reason to suspend hybrid/autonomous after a refusal (once), else None."""
        with self._lock:
            refused, self._refused = self._refused, None
            return refused
