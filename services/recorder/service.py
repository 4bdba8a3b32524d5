"""Recorder service: wires :class:`~services.recorder.writer.McapRecorder` to the bus.

Run alone: ``python -m services.recorder.service`` (or ``trepang run recorder``);
``trepang up`` starts it. It records nothing until asked:

* ``POST /api/v1/recording/start`` / ``/stop`` on the control plane, or
  ``trepang record start`` / ``stop`` / ``status``, send a
  :class:`~shared.schemas.RecorderRequest` on ``trepang/<vehicle>/recorder/control``;
* ``TREPANG_RECORDER_AUTOSTART=true`` starts a recording when the service starts.

While recording it holds one raw subscription per topic filter (every key of the
vehicle by default) and publishes :class:`~shared.schemas.RecordingStatus` on
``recorder/status`` once a second and at every change. Files go to
``TREPANG_RECORDER_DIRECTORY`` (default ``<state_dir>/recordings``). A write
error (disk full, file-size limit) stops the recording, is logged, published in
the status and answered to the next request; the service itself keeps running,
as does everything else on the bus.

Queries (``recorder/control`` and other query topics) are not publications and
are not recorded; nor are liveliness tokens.
"""

from __future__ import annotations

import json
import os
import re
import socket
import sys
import threading
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field

from services.recorder import keyexpr
from services.recorder.writer import McapRecorder, MiB, RecorderConfig, RecorderError, trepang_version
from shared import topics
from shared.bus import Bus, RawSample
from shared.runtime import Service, run_service
from shared.schemas import RecorderReply, RecorderRequest, RecordingStatus
from shared.settings import ServiceSettings

_SECRET = re.compile(r"TOKEN|SECRET|PASSW|KEY|CREDENTIAL", re.IGNORECASE)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class RecorderSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "recorder"

    directory: Path | None = Field(None, description="where recordings are written; default <state_dir>/recordings")
    topics: list[str] = Field(default_factory=list,
                              description="default key-expression filters (camera/**, trepang/*/gaze/*); "
                                          "empty = every topic of the vehicle")
    autostart: bool = Field(False, description="start recording as soon as the service starts")
    max_part_mb: float | None = Field(1024.0, gt=0, description="start a new file part above this size (MB)")
    max_part_duration_s: float | None = Field(None, gt=0, description="start a new file part after this long")
    flush_interval_s: float = Field(0.5, gt=0, le=1.0,
                                    description="chunks are written at least this often (what a kill -9 can lose)")
    queue_max_mb: float = Field(256.0, gt=0, description="write queue bound; beyond it messages are counted lost")
    fsync: bool = Field(False, description="fsync at every flush (survives power loss, costs I/O)")
    status_interval_s: float = Field(1.0, gt=0, description="how often the status is published")

    def recordings_dir(self) -> Path:
        return Path(self.directory) if self.directory else Path(self.state_dir) / "recordings"


def safe_file_name(name: str) -> str:
    """A recording name from a request: one plain file name, ``.mcap`` added if missing."""
    name = name.strip()
    if not _NAME.match(name) or ".." in name:
        raise ValueError(f"recording name {name!r} must be a plain file name (letters, digits, '_', '-', '.'; "
                         "no directories)")
    return name if name.endswith(".mcap") else name + ".mcap"


def default_file_name(vehicle: str) -> str:
    return f"{vehicle}_{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%S')}.mcap"


def environment_snapshot() -> dict[str, str]:
    """TREPANG_* variables of this process, secrets left out (they never go into a recording)."""
    return {k: v for k, v in sorted(os.environ.items()) if k.startswith("TREPANG_") and not _SECRET.search(k)}


def recording_metadata(vehicle: str, patterns: list[str], recorder: str, config: dict[str, Any]) -> dict[str, str]:
    return {
        "vehicle": vehicle,
        "trepang_version": trepang_version(),
        "recording_id": uuid.uuid4().hex,
        "started_at": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        "hostname": socket.gethostname(),
        "recorder": recorder,
        "topics": json.dumps(patterns),
        "configuration": json.dumps(config, default=str, sort_keys=True),
        "environment": json.dumps(environment_snapshot(), sort_keys=True),
    }


class BusRecording:
    """One recording fed from raw bus subscriptions (used by the service and ``trepang record``)."""

    def __init__(self, bus: Bus, config: RecorderConfig, patterns: list[str],
                 on_error=None, on_raw=None) -> None:
        self.bus = bus
        self.patterns = patterns or [topics.all_keys(bus.vehicle)]
        self.recorder = McapRecorder(config, on_error=on_error, on_raw=on_raw)
        self._subs: list[Any] = []
        self.deadline: float | None = None

    def start(self) -> None:
        self.recorder.start()
        add = self.recorder.add
        for index, pattern in enumerate(self.patterns):
            earlier = tuple(self.patterns[:index])

            def on_sample(sample: RawSample, earlier: tuple[str, ...] = earlier) -> None:
                # Overlapping filters each receive the sample: the first filter that matches records it.
                if earlier and any(keyexpr.matches(p, sample.key) for p in earlier):
                    return
                add(sample.key, sample.payload, sample.attachment, sample.received_ns)

            self._subs.append(self.bus.subscribe_raw(pattern, on_sample))

    def detach(self) -> None:
        subs, self._subs = self._subs, []
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:
                pass

    def stop(self) -> dict[str, Any]:
        self.detach()
        return self.recorder.stop()

    def status(self) -> dict[str, Any]:
        return self.recorder.status()


class RecorderService(Service):
    """Records bus traffic to MCAP on request; publishes its status."""

    Settings = RecorderSettings
    description = "MCAP recorder: start/stop by the control plane or `trepang record start`"

    def start(self) -> None:
        self._lock = threading.RLock()
        self._recording: BusRecording | None = None
        self._last: dict[str, Any] | None = None
        self._raw_logged: dict[str, float] = {}
        self._status_pub = self.bus.publisher(topics.RECORDING)
        self.bus.serve(topics.RECORDER_CONTROL, self._on_request)
        settings: RecorderSettings = self.settings
        if settings.autostart:
            try:
                self.begin(None, list(settings.topics), None)
            except (RecorderError, ValueError) as exc:
                self.log.error("autostart failed: %s", exc)

    # ------------------------------------------------------------------ control
    def begin(self, name: str | None, patterns: list[str], duration_s: float | None) -> BusRecording:
        settings: RecorderSettings = self.settings
        with self._lock:
            if self._recording is not None and self._recording.recorder.active:
                raise RecorderError(f"already recording to {self._recording.status()['path']}; stop it first")
            if self._recording is not None:  # stopped by a write error: close its books first
                self._recording.stop()
            full = [keyexpr.full_pattern(p, self.bus.vehicle) for p in patterns]
            directory = settings.recordings_dir()
            file_name = safe_file_name(name) if name else default_file_name(self.bus.vehicle)
            path = directory / file_name
            if not name:
                n = 1
                while path.exists():
                    path = directory / f"{Path(file_name).stem}-{n}.mcap"
                    n += 1
            config = RecorderConfig(
                path=path,
                max_part_bytes=int(settings.max_part_mb * MiB) if settings.max_part_mb else None,
                max_part_duration_s=settings.max_part_duration_s,
                flush_interval_s=settings.flush_interval_s,
                queue_max_bytes=int(settings.queue_max_mb * MiB),
                fsync=settings.fsync,
                metadata=recording_metadata(self.bus.vehicle, full, f"service {self.bus.instance}",
                                            settings.model_dump(mode="json", exclude={"bus"})),
            )
            recording = BusRecording(self.bus, config, full, on_error=self._on_error, on_raw=self._on_raw)
            recording.start()
            recording.deadline = time.monotonic() + duration_s if duration_s else None
            self._recording = recording
            self._last = None
        self.log.info("recording %s to %s", ", ".join(recording.patterns), path)
        self.publish_status()
        return recording

    def end(self) -> dict[str, Any] | None:
        with self._lock:
            recording, self._recording = self._recording, None
            if recording is None:
                return self._last
        # Outside the lock: stopping joins the writer thread, which must never wait for us.
        summary = recording.stop()
        with self._lock:
            self._last = summary
        self.log.info("recording stopped: %s, %d messages, %.1f MB in %d file(s)%s", summary["path"],
                      summary["messages"], summary["bytes_written"] / 1e6, len(summary["files"]),
                      f"; error: {summary['error']}" if summary["error"] else "")
        self.publish_status()
        return summary

    def _on_error(self, message: str) -> None:
        # Writer thread: the recording has stopped itself. Drop the subscriptions and say so.
        # No lock here: end() or begin() may hold it while joining this very thread.
        self.log.error("%s", message)
        recording = self._recording
        if recording is not None:
            recording.detach()
        self.publish_status()

    def _on_raw(self, key: str, reason: str) -> None:
        now = time.monotonic()
        if now - self._raw_logged.get(key, -1e9) >= 1.0:
            self._raw_logged[key] = now
            self.log.warning("malformed message on %s recorded as raw bytes (%s)", key, reason)

    # ------------------------------------------------------------------ status
    def current(self) -> dict[str, Any] | None:
        # Plain attribute reads, no lock: the writer thread calls this (via _on_error) too.
        recording = self._recording
        if recording is not None:
            return recording.status()
        return self._last

    def status_model(self) -> RecordingStatus:
        st = self.current()
        if st is None:
            return RecordingStatus(active=False)
        return RecordingStatus(active=st["active"], path=st["path"], messages=st["messages"],
                               bytes_written=st["bytes_written"], error=st["error"])

    def reply(self, ok: bool, message: str) -> RecorderReply:
        st = self.current() or {}
        return RecorderReply(ok=ok, message=message, status=self.status_model(), files=st.get("files", []),
                             raw=st.get("raw", 0), overflow=st.get("overflow", 0),
                             duration_s=st.get("duration_s", 0.0))

    def publish_status(self) -> None:
        try:
            self._status_pub.put(self.status_model())
        except Exception:
            self.log.exception("status publish failed")

    def _on_request(self, request: RecorderRequest, _blob: bytes | None) -> RecorderReply:
        if request.action == "start":
            try:
                recording = self.begin(request.name, list(request.topics) or list(self.settings.topics),
                                       request.duration_s)
            except (RecorderError, ValueError) as exc:
                return self.reply(False, str(exc))
            return self.reply(True, f"recording to {recording.recorder.config.path}")
        if request.action == "stop":
            with self._lock:
                was_active = self._recording is not None
            summary = self.end()
            if not was_active:
                return self.reply(True, "not recording")
            return self.reply(True, f"stopped; {summary['messages']} messages in {len(summary['files'])} file(s)"
                              if summary else "stopped")
        st = self.current()
        if st is None:
            return self.reply(True, "not recording")
        return self.reply(True, "recording" if st["active"] else
                          ("stopped by an error: " + st["error"] if st["error"] else "not recording"))

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        next_status = 0.0
        while not stop.wait(0.1):
            with self._lock:
                recording = self._recording
            if recording is not None and recording.deadline is not None and time.monotonic() >= recording.deadline:
                self.log.info("recording reached its duration")
                self.end()
            if time.monotonic() >= next_status:
                self.publish_status()
                next_status = time.monotonic() + self.settings.status_interval_s

    def close(self) -> None:
        if getattr(self, "_recording", None) is not None:
            self.end()

    def stats_detail(self) -> dict[str, Any]:
        st = self.current()
        if not st:
            return {"active": False}
        return {k: st[k] for k in ("active", "path", "messages", "raw", "overflow", "bytes_written", "error")}


if __name__ == "__main__":
    sys.exit(run_service(RecorderService))
