"""How late a command arrived, by its sender's stamp: a command queued on the way (a tether
cut, a stalled bus) is stale on arrival and never applied. Pure logic: no bus, no clocks of
its own (the caller gives every arrival time).

Why: Zenoh holds what is published while a link is down and delivers it when the link
returns. Aged from its arrival, the last command of such a burst would drive the vehicle for
a whole source timeout after the link came back, though the pilot sent it seconds before and
has been silent since (DESIGN.md "Safety rules": the vehicle never keeps going on an old
command). So a command is aged from when it was sent, and the sender's stamp says when.

The stamp is on the sender's clock (``stamp_ns``: the topside's wall clock for the pilot),
which may be another computer's, seconds away from the gateway's and drifting. We never
compare the two clocks directly. Per source we keep the *delay floor*: the least
``arrival - stamp`` over a sliding window of recent arrivals. That is the one-way delay of
the quickest command plus the offset between the clocks, the estimate NTP-style filters
take (the quickest sample is the one least disturbed by queueing). A command's *lateness*
is how far its own ``arrival - stamp`` lies above that floor: the time it spent queued
beyond the quickest path. A command later than its source's timeout is stale on arrival:
counted, never applied. One on time still has its lateness counted into its age (the
gateway backdates its arrival by it), so even the last command of a burst, sent just
before the link returned, ages from when it was sent.

The window, and why it is measured in *heard time*:

* The floor must be able to rise, or a sender whose clock steps back (an NTP step on the
  topside: every later command looks late by the step) would be locked out for ever. Old
  samples leave the window after ``window_s``, so after a step back the pilot is locked out
  (neutral, and said once in the log) for at most ``window_s`` of traffic, then drives
  again. A step forward makes the commands look early: the floor follows at once.
* A slowly drifting clock moves the floor by at most drift x ``window_s`` before the
  window catches up: 100 ppm over the default 5 s is 0.5 ms, against a 300 ms timeout.
* A cut must not empty the window, or the first command of the burst would set a new floor
  and pass as on time. So the window's clock is the source's own traffic: it advances with
  arrivals, and a silence (a cut, a pilot not touching the sticks) adds at most
  ``MAX_GAP_S`` to it. However long the cut, the burst is judged against the floor from
  before it, and the first fresh command after it is on time at once.
* The first command from a source has nothing to be compared with: it sets the floor and is
  on time. (A gateway started while the link is cut cannot tell a burst from traffic.)

Sources that stamp on the gateway's own vehicle clock (the autonomous controllers,
``same_clock``) need no floor: their lateness is ``arrival - stamp`` on that clock.

Zenoh delivers one publisher's messages in order, so a burst arrives oldest first and the
newest arrival is the newest command; the gateway holds only that one per source, so of a
burst only the newest command that is on time counts, and only for what is left of its
timeout.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

NS = 1_000_000_000
# A silence adds at most this to the window's clock: more than a sender's ordinary period
# (the console sends every 100 ms while the sticks move), far less than the window.
MAX_GAP_S = 1.0


@dataclass(frozen=True)
class Lateness:
    """One command's verdict: seconds beyond its source's delay floor, and whether that is
    more than the source's timeout (stale: never applied)."""

    late_s: float
    stale: bool
    burst_started: bool = False   # the first stale command after on-time ones: log it, once per burst


ON_TIME = Lateness(0.0, False)


class LatenessFilter:
    """One source's commands against its delay floor (the module's docstring says how).

    ``check(stamp_ns, arrival_ns)`` for every command, in arrival order; ``arrival_ns`` on a
    clock that never steps (the host's monotonic clock), or, with ``same_clock``, on the
    clock the sender stamps with."""

    def __init__(self, timeout_s: float, window_s: float = 5.0, same_clock: bool = False) -> None:
        if not (timeout_s > 0 and window_s > 0):
            raise ValueError(f"timeout_s and window_s must be positive, got {timeout_s} and {window_s}")
        self.timeout_s = timeout_s
        self.window_ns = int(window_s * NS)
        self.same_clock = same_clock
        # (heard_ns, delay_ns), delays increasing from the front: the front is the window's minimum
        self._floor: collections.deque[tuple[int, int]] = collections.deque()
        self._heard_ns = 0             # the window's clock: arrivals, with silences capped
        self._last_arrival_ns: int | None = None
        self._in_burst = False
        self.stale = 0                 # commands stale on arrival

    @property
    def floor_ns(self) -> int | None:
        """The least ``arrival - stamp`` in the window (None before the first command)."""
        return 0 if self.same_clock else (self._floor[0][1] if self._floor else None)

    def check(self, stamp_ns: int, arrival_ns: int) -> Lateness:
        """The lateness of one command, which also joins the window."""
        delay_ns = arrival_ns - stamp_ns
        if not self.same_clock:
            self._advance(arrival_ns)
            self._admit(delay_ns)
        late_s = max(0.0, (delay_ns - self.floor_ns) / NS)
        if late_s <= self.timeout_s:
            self._in_burst = False
            return Lateness(late_s, False)
        self.stale += 1
        started = not self._in_burst
        self._in_burst = True
        return Lateness(late_s, True, started)

    def _advance(self, arrival_ns: int) -> None:
        if self._last_arrival_ns is not None:
            gap = max(0, arrival_ns - self._last_arrival_ns)
            self._heard_ns += min(gap, int(MAX_GAP_S * NS))
        self._last_arrival_ns = arrival_ns
        while self._floor and self._heard_ns - self._floor[0][0] > self.window_ns:
            self._floor.popleft()

    def _admit(self, delay_ns: int) -> None:
        """Every command enters the window, stale ones too: after a clock step they are the
        new level, which the floor reaches once the older samples have left."""
        while self._floor and self._floor[-1][1] >= delay_ns:
            self._floor.pop()
        self._floor.append((self._heard_ns, delay_ns))

