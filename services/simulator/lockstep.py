"""Lockstep: the simulated world waits for its slowest consumer of camera frames (no bus imports).

ArduPilot's SITL runs in lockstep with its physics backend: the simulation does not advance
until the controller has answered the last step. Trepang's controller reads camera frames
through a detector (a CPU-bound neural network); paced on the wall clock alone, a detector
that falls behind (a loaded machine, ``--speedup K``) would describe frames that are old in
simulated time and the servo would act on stale detections: the run would be *different*,
not just slower. So the world never runs more than ``lead_s`` of simulated time ahead of the
newest frame a consumer has answered:

* before stepping the world to time ``t``, the runner asks :meth:`Lockstep.may_advance`; it
  is True once an answer for a frame stamped at ``>= t - lead_s`` has arrived (or, when frames
  are sparser than the lead, for the newest frame published);
* any answer counts (several detectors sharing the frames: whichever answers);
* a consumer that goes silent must not freeze the world: with no answer for ``timeout_s`` of
  host (wall) time the gate opens and the world free-runs, once logged and counted, until
  answers come again. Before the first answer (a detector still loading its model) the world
  free-runs too;
* answers stamped after the newest published frame (a restarted simulator hearing a
  detector's answers to the previous run's frames) are ignored.

Times: frame stamps are simulated seconds on the runner's clock (world time); "host" times are
this host's monotonic clock, injectable for tests.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

# The gate's states, as reported in the stats
WAITING_FOR_CONSUMER = "waiting for the first answer"   # free-running: nobody has answered yet
LOCKED = "locked"                                        # paced on the consumer's answers
FREE_RUNNING = "free-running"                            # the consumer went silent


@dataclass
class LockstepConfig:
    lead_s: float = 0.15          # simulated s the world may run ahead of the newest answered frame
    timeout_s: float = 2.0        # host s without an answer after which the world free-runs

    def __post_init__(self) -> None:
        if not (self.lead_s > 0 and math.isfinite(self.lead_s)):
            raise ValueError(f"lockstep lead must be > 0 simulated s, got {self.lead_s}")
        if not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise ValueError(f"lockstep timeout must be > 0 s, got {self.timeout_s}")


class Lockstep:
    """The gate between the world's clock and its consumer's answers. Thread-safe: answers
    arrive on a bus thread (:meth:`answered`), the runner's loop asks and waits."""

    def __init__(self, config: LockstepConfig, host: Callable[[], float] = time.monotonic,
                 on_state: Callable[[str, str], None] | None = None) -> None:
        self.config = config
        self._host = host
        self._on_state = on_state
        self._cond = threading.Condition()
        self._newest_frame_s = -math.inf     # stamp of the newest published frame (simulated s)
        self._answered_s = -math.inf         # stamp of the newest answered frame (simulated s)
        self._answered_host = -math.inf      # host time of the last answer
        self.state = WAITING_FOR_CONSUMER
        self.answers = 0
        self.ignored = 0                     # answers to frames this world never published
        self.free_runs = 0                   # times the consumer went silent
        self.pauses = 0                      # times the world had to wait
        self.wait_s = 0.0                    # host seconds spent waiting, in all
        self.longest_pause_s = 0.0
        self._paused_at: float | None = None

    # ------------------------------------------------------------------ inputs
    def published(self, stamp_s: float) -> None:
        """The runner published a frame stamped ``stamp_s`` (simulated s)."""
        with self._cond:
            self._newest_frame_s = max(self._newest_frame_s, stamp_s)

    def answered(self, stamp_s: float) -> None:
        """A consumer answered the frame stamped ``stamp_s`` (simulated s)."""
        with self._cond:
            if not math.isfinite(stamp_s) or stamp_s > self._newest_frame_s + 1e-6:
                self.ignored += 1
                return
            self.answers += 1
            self._answered_s = max(self._answered_s, stamp_s)
            self._answered_host = self._host()
            if self.state != LOCKED:
                self._set_state(LOCKED)
            self._cond.notify_all()

    # ------------------------------------------------------------------ the gate
    def may_advance(self, t_s: float) -> bool:
        """Whether the world may step to simulated time ``t_s`` now."""
        with self._cond:
            return self._open(t_s)

    def wait(self, t_s: float, max_wait_s: float) -> bool:
        """Block up to ``max_wait_s`` host seconds for the gate to open for ``t_s`` (an answer
        arrives, or the consumer's silence reaches the timeout); True if it is open."""
        with self._cond:
            deadline = self._host() + max_wait_s
            while not self._open(t_s):
                now = self._host()
                if now >= deadline:
                    return False
                silence_ends = self._answered_host + self.config.timeout_s
                self._cond.wait(max(min(deadline, silence_ends) - now, 0.0) + 1e-4)
            return True

    def _open(self, t_s: float) -> bool:
        if self.state == LOCKED and self._answered_s < min(t_s - self.config.lead_s, self._newest_frame_s) - 1e-9:
            now = self._host()
            if now - self._answered_host <= self.config.timeout_s:
                if self._paused_at is None:
                    self._paused_at = now
                return False
            self.free_runs += 1
            self._set_state(FREE_RUNNING)
        if self._paused_at is not None:   # a pause ends: count it
            paused = self._host() - self._paused_at
            self._paused_at = None
            self.pauses += 1
            self.wait_s += paused
            self.longest_pause_s = max(self.longest_pause_s, paused)
        return True

    def _set_state(self, state: str) -> None:
        old, self.state = self.state, state
        if self._on_state is not None:
            self._on_state(old, state)

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict:
        with self._cond:
            lag = self._newest_frame_s - self._answered_s
            return {
                "state": self.state,
                "lead_s": self.config.lead_s,
                "timeout_s": self.config.timeout_s,
                "answers": self.answers,
                "ignored_answers": self.ignored,
                "answer_lag_s": round(lag, 3) if math.isfinite(lag) else None,
                "pauses": self.pauses,
                "wait_s": round(self.wait_s, 3),
                "longest_pause_s": round(self.longest_pause_s, 3),
                "free_runs": self.free_runs,
            }
