"""Frame sharing between identical detector processes (no bus imports).

Zenoh delivers every camera frame to every subscriber and does not round-robin
identical queryables, so N detector processes on one stream must agree among
themselves which frame each one takes, without a coordinator:

* **membership** is the set of detector instances whose liveliness token is
  present (``bus.watch_health(service="detector")``), plus this instance
  itself, minus those whose latest :class:`~shared.schemas.ServiceStats` says
  ``degraded`` (an instance without a usable model must not take a share it
  cannot process);
* **assignment**: the members sorted by instance id; the instance of rank r
  of n takes the frames whose camera sequence number satisfies
  ``seq % n == r``.

Every member computes the same assignment from the same token set, so each
frame is processed by exactly one of them while the membership is stable.
While it changes (a process starts or dies; liveliness news takes a few
milliseconds to a second to reach everyone) a frame can be taken twice or by
nobody; the next frames are assigned right again. This is the documented
trade-off of coordinator-free sharing: no process is a single point of failure,
and a dead detector's share moves to the others as soon as its token vanishes.
"""

from __future__ import annotations

import threading


class FrameSharing:
    def __init__(self, me: str, enabled: bool = True) -> None:
        self.me = me
        self.enabled = enabled
        self._alive: set[str] = set()
        self._degraded: set[str] = set()
        self._lock = threading.Lock()
        self._members: tuple[str, ...] = (me,)
        self.self_ready = True

    def _recompute(self) -> None:
        members = {i for i in self._alive if i not in self._degraded}
        if self.self_ready:
            members.add(self.me)
        else:
            members.discard(self.me)
        self._members = tuple(sorted(members))

    def set_alive(self, instance: str, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(instance)
            if not alive:
                self._degraded.discard(instance)
            self._recompute()

    def set_state(self, instance: str, ready: bool) -> None:
        """From another instance's stats: ``ready`` False (degraded) takes it out of the share."""
        with self._lock:
            if instance == self.me:
                return
            changed = (instance in self._degraded) == ready
            if not changed:
                return
            (self._degraded.discard if ready else self._degraded.add)(instance)
            self._recompute()

    def set_self_ready(self, ready: bool) -> None:
        with self._lock:
            self.self_ready = ready
            self._recompute()

    @property
    def members(self) -> tuple[str, ...]:
        return self._members

    def owns(self, seq: int) -> bool:
        """Whether this instance processes the frame with camera sequence ``seq``."""
        if not self.enabled:
            return self.self_ready
        members = self._members
        if self.me not in members:
            return False
        return seq % len(members) == members.index(self.me)
