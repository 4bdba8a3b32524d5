"""The vehicle clock: time as the vehicle (or the simulator) reports it, not as this host counts it.

DESIGN.md, "Clocks": a real run's stamps are wall time; when the simulator runs faster
(or, on a loaded machine, slower) than real time, its stamps are the simulated clock, and
every controller takes its dt and its timeouts from them — as ArduPilot's autotest waits on
simulation time. So a loaded machine makes a run slower, never different.

* :class:`VehicleClock` maps a stream of stamps (seconds on the vehicle's clock, whatever
  its epoch) to "now" on that clock: the newest stamp seen. It never extrapolates with the
  host clock (that would put the host's timing back into control decisions); it never runs
  backwards, except that a jump back by more than ``reset_back_s`` (a rebooted vehicle, a
  restarted simulator) re-anchors it. Its host-clock backstop is :meth:`VehicleClock.stalled_for`:
  how long, on this host's monotonic clock, the vehicle clock has not advanced. A controller
  whose vehicle clock has stalled (link lost, a silent bus, a frozen simulator) commands
  neutral: a frozen clock can never keep the vehicle moving.
* :class:`FixedRateLoop` runs a function at a fixed rate *of vehicle time*: ``rate_hz``
  times per vehicle second, paced on the host at ``rate_hz * speedup`` (the nominal speedup
  the stack was started with, :func:`nominal_speedup`). It never bursts to catch up after a
  stall (a CPU-starved process skips the ticks it missed and counts them).
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Callable

SPEEDUP_ENV = "TREPANG_SPEEDUP"
# Pace used for loops when the simulator runs "as fast as possible" (speedup 0): its real
# rate is unknown, and ten times real time is more than this stack reaches on small machines.
AS_FAST_AS_POSSIBLE_PACE = 10.0


def nominal_speedup(env: dict[str, str] | None = None) -> float:
    """The speedup the stack was started with (``trepang up --speedup K`` sets ``TREPANG_SPEEDUP``):
    simulated seconds per wall second, 1 on a real vehicle. 0 ("as fast as possible") paces
    loops at :data:`AS_FAST_AS_POSSIBLE_PACE`. A value that is not a positive number is 1."""
    raw = (os.environ if env is None else env).get(SPEEDUP_ENV, "1")
    try:
        value = float(raw)
    except ValueError:
        return 1.0
    if value == 0.0:
        return AS_FAST_AS_POSSIBLE_PACE
    return value if math.isfinite(value) and value > 0 else 1.0


class VehicleClock:
    """"Now" on the vehicle's clock, from the stamps of the messages it sent.

    ``host`` is the host's monotonic clock (a parameter so tests can drive it). Thread-safe:
    stamps are observed on bus or link threads, ``now`` is read by a control loop."""

    def __init__(self, reset_back_s: float = 5.0, host: Callable[[], float] = time.monotonic) -> None:
        self.reset_back_s = reset_back_s
        self._host = host
        self._lock = threading.Lock()
        self._now: float | None = None
        self._advanced_at = -math.inf   # host time the clock last advanced
        self.resets = 0                 # re-anchorings after a jump back
        self.rejected = 0               # non-finite stamps ignored

    def observe(self, stamp_s: float | None) -> bool:
        """Fold in one stamp (vehicle seconds); True if the clock advanced."""
        if stamp_s is None:
            return False
        if not math.isfinite(stamp_s):
            self.rejected += 1
            return False
        with self._lock:
            if self._now is None or stamp_s > self._now:
                self._now, self._advanced_at = stamp_s, self._host()
                return True
            if stamp_s < self._now - self.reset_back_s:
                self._now, self._advanced_at = stamp_s, self._host()
                self.resets += 1
                return True
            return False

    def observe_ns(self, stamp_ns: int | None) -> bool:
        return False if not stamp_ns else self.observe(stamp_ns / 1e9)

    def now(self) -> float | None:
        """The newest vehicle time seen (seconds), None before the first stamp."""
        with self._lock:
            return self._now

    def stalled_for(self) -> float:
        """Host seconds since the vehicle clock last advanced (inf before the first stamp)."""
        with self._lock:
            return self._host() - self._advanced_at

    def age_of(self, stamp_s: float) -> float:
        """Vehicle seconds from ``stamp_s`` to now (inf when the clock is unknown)."""
        now = self.now()
        return math.inf if now is None else now - stamp_s


class FixedRateLoop:
    """Call ``tick()`` ``rate_hz`` times per second of vehicle time until ``stop`` is set.

    The host period is ``1 / (rate_hz * speedup)``. A tick that raises is passed to
    ``on_error`` (the loop goes on). If the loop falls more than one period behind (the
    process was starved), it re-bases instead of bursting and counts ``late``."""

    def __init__(self, rate_hz: float, speedup: float | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.speedup = nominal_speedup() if speedup is None else speedup
        self.host_period_s = 1.0 / (rate_hz * self.speedup)
        self.ticks = 0
        self.late = 0

    def run(self, stop: threading.Event, tick: Callable[[], None],
            on_error: Callable[[BaseException], None] | None = None) -> None:
        period = self.host_period_s
        next_tick = time.monotonic()
        while not stop.is_set():
            try:
                tick()
            except Exception as exc:  # one bad tick must not end the loop
                if on_error is None:
                    raise
                on_error(exc)
            self.ticks += 1
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:  # fell behind (CPU starved): do not burst to catch up
                self.late += 1
                next_tick = time.monotonic()
                delay = 0.0
            if delay > 0:
                stop.wait(delay)
