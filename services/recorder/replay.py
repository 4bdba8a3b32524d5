"""Replay: a recording's messages back onto the bus, byte for byte, with their timing.

No bus here: :func:`replay` calls ``put(key, payload, attachment)`` for each
message (``cli.py`` passes :meth:`shared.bus.Bus.put_raw`). What goes out is
what :func:`services.recorder.codec.decode_message` restores: the exact payload
and attachment bytes that were on the wire.

Timing: message *i* is sent at ``t0 + (log_time_i - base) / speed``, where
``log_time`` is the recorder's arrival stamp, ``base`` is the recording's first
message plus the start offset and ``t0`` the moment replay began. The sender
sleeps until about 0.3 ms before that instant and spins the rest, so on an idle
machine it is on time to well under a millisecond; when it falls behind it sends
at once and never skips. A reader thread decompresses ahead, so chunk
boundaries do not cost lateness. Each send's lateness is kept for the report.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from services.recorder import keyexpr
from services.recorder.reader import iter_messages

_END = object()
READ_AHEAD = 1024  # messages decoded ahead of the sender


@dataclass
class ReplayOptions:
    speed: float = 1.0
    loop: bool = False
    start_s: float = 0.0
    topics: tuple[str, ...] = ()
    vehicle: str | None = None
    max_loops: int | None = None      # with loop: stop after this many passes (None: until stopped)

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ValueError(f"speed must be > 0, not {self.speed}")
        if self.start_s < 0:
            raise ValueError(f"start offset must be >= 0 s, not {self.start_s}")


@dataclass
class ReplayStats:
    messages: int = 0
    passes: int = 0
    bad: int = 0
    lateness_ns: array = field(default_factory=lambda: array("q"))
    duration_s: float = 0.0

    def lateness_ms(self, quantile: float) -> float:
        if not self.lateness_ns:
            return 0.0
        values = sorted(self.lateness_ns)
        index = min(len(values) - 1, max(0, int(round(quantile * (len(values) - 1)))))
        return values[index] / 1e6

    def summary(self) -> dict:
        return {"messages": self.messages, "passes": self.passes, "bad": self.bad,
                "duration_s": round(self.duration_s, 3),
                "lateness_ms": {"p50": round(self.lateness_ms(0.5), 3), "p99": round(self.lateness_ms(0.99), 3),
                                "max": round(self.lateness_ms(1.0), 3)}}


def _reader(paths: list[Path], out: "queue.Queue", stop: threading.Event, errors: list,
            patterns: tuple[str, ...], start_s: float) -> None:
    base = None
    try:
        for message in iter_messages(paths):
            if base is None:
                base = message.log_time + int(start_s * 1e9)
                out.put(base)
            if message.log_time < base or (patterns and not keyexpr.matches_any(patterns, message.key)):
                continue
            try:
                item = (message.key, message.log_time, *message.wire())
            except Exception:
                item = (message.key, message.log_time, None, None)
            _put_unless_stopped(out, item, stop)
            if stop.is_set():
                return
    except Exception as exc:  # surfaced by replay()
        errors.append(exc)
    finally:
        _put_unless_stopped(out, _END, stop)


def _put_unless_stopped(out: "queue.Queue", item, stop: threading.Event) -> bool:
    """Put ``item`` on the bounded queue, waiting for room, unless ``stop`` is set first (the
    consumer is gone: a blocking put would never return); True if it was put."""
    while not stop.is_set():
        try:
            out.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _wait_until(target_ns: int, stop: threading.Event) -> None:
    while True:
        remaining = target_ns - time.perf_counter_ns()
        if remaining <= 0:
            return
        if remaining > 300_000:
            if stop.wait(min((remaining - 300_000) / 1e9, 0.1)):
                return
        # the last 0.3 ms: spin (a sleep this short would overshoot)


def replay(paths: Iterable[Path | str], put: Callable[[str, bytes, bytes | None], None],
           options: ReplayOptions | None = None, stop: threading.Event | None = None,
           on_message: Callable[[int], None] | None = None) -> ReplayStats:
    """Send the recording's messages through ``put``; returns counts and lateness."""
    options = options or ReplayOptions()
    stop = stop or threading.Event()
    paths = [Path(p) for p in paths]
    stats = ReplayStats()
    started = time.perf_counter()
    # The reader thread holds the GIL while it parses; a short switch interval lets the
    # sender take it back within ~1 ms of its due time instead of the default 5 ms.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    try:
        _passes(paths, put, options, stop, on_message, stats)
    finally:
        sys.setswitchinterval(switch)
    stats.duration_s = time.perf_counter() - started
    return stats


def _passes(paths, put, options, stop, on_message, stats) -> None:
    patterns = tuple(options.topics)
    while not stop.is_set():
        feed: queue.Queue = queue.Queue(maxsize=READ_AHEAD)
        errors: list = []
        reader_stop = threading.Event()
        thread = threading.Thread(target=_reader, args=(paths, feed, reader_stop, errors, patterns, options.start_s),
                                  daemon=True, name="replay-reader")
        thread.start()
        base = None
        t0 = 0
        sent_this_pass = 0
        try:
            while not stop.is_set():
                try:
                    item = feed.get(timeout=0.2)
                except queue.Empty:
                    continue
                if item is _END:
                    break
                if base is None:
                    base = item
                    # Start the clock once the read-ahead is full: the reader's burst of
                    # parsing then does not compete with the first sends.
                    deadline = time.monotonic() + 3.0
                    while feed.qsize() < feed.maxsize - 1 and thread.is_alive() and time.monotonic() < deadline:
                        time.sleep(0.01)
                    t0 = time.perf_counter_ns()
                    continue
                key, log_time, payload, attachment = item
                if payload is None:
                    stats.bad += 1
                    continue
                if options.vehicle:
                    key = keyexpr.with_vehicle(key, options.vehicle)
                target = t0 + int((log_time - base) / options.speed)
                _wait_until(target, stop)
                if stop.is_set():
                    break
                put(key, payload, attachment)
                stats.lateness_ns.append(time.perf_counter_ns() - target)
                stats.messages += 1
                sent_this_pass += 1
                if on_message is not None:
                    on_message(stats.messages)
        finally:
            reader_stop.set()
            thread.join(2.0)
        if errors:
            raise errors[0]
        stats.passes += 1
        if not options.loop or sent_this_pass == 0:
            break
        if options.max_loops is not None and stats.passes >= options.max_loops:
            break
