"""Logging for Trepang processes: to stderr, and to the bus as ``foxglove.Log``.

Every record a service logs goes to stderr (for the launcher and journald) and is
published on ``trepang/<vehicle>/log/<service>`` as a :class:`LogRecord`, whose
fields are those of Foxglove's ``foxglove.Log``, so the recorder can write them
and Foxglove show them as they are.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

from shared import topics
from shared.schemas import FoxgloveTime, LogLevel, LogRecord

_LEVELS = {
    logging.DEBUG: LogLevel.DEBUG,
    logging.INFO: LogLevel.INFO,
    logging.WARNING: LogLevel.WARNING,
    logging.ERROR: LogLevel.ERROR,
    logging.CRITICAL: LogLevel.FATAL,
}


def foxglove_level(levelno: int) -> LogLevel:
    for threshold in (logging.CRITICAL, logging.ERROR, logging.WARNING, logging.INFO, logging.DEBUG):
        if levelno >= threshold:
            return _LEVELS[threshold]
    return LogLevel.UNKNOWN


class BusLogHandler(logging.Handler):
    """Publishes log records on the bus. Never raises, never recurses."""

    def __init__(self, bus, service: str, level: int = logging.INFO) -> None:
        super().__init__(level)
        self._publisher = bus.publisher(topics.LOG, service)
        self._busy = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "active", False):
            return
        self._busy.active = True
        try:
            stamp = int(record.created * 1e9)
            self._publisher.put(LogRecord(
                stamp_ns=stamp,
                timestamp=FoxgloveTime(sec=stamp // 1_000_000_000, nsec=stamp % 1_000_000_000),
                level=foxglove_level(record.levelno),
                message=self.format(record)[:65536],
                name=record.name,
                file=record.pathname or "",
                line=max(record.lineno or 0, 0),
            ))
        except Exception:
            pass  # the bus may be closing; stderr still has the line
        finally:
            self._busy.active = False


def setup_logging(service: str, level: str = "INFO") -> logging.Logger:
    """Configure the root logger for one service process: stderr with the service name."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    stderr = logging.StreamHandler(sys.stderr)
    stderr.setFormatter(logging.Formatter(f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s"))
    root.addHandler(stderr)
    root.setLevel(level)
    logging.Formatter.converter = time.gmtime
    return logging.getLogger(f"trepang.{service}")


def attach_bus(bus, service: str, level: str = "INFO") -> BusLogHandler:
    handler = BusLogHandler(bus, service, logging.getLevelName(level))
    handler.setFormatter(logging.Formatter("%(message)s"))
    logging.getLogger().addHandler(handler)
    return handler


def detach(handler: logging.Handler) -> None:
    logging.getLogger().removeHandler(handler)
