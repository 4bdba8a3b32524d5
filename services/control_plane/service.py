"""Control-plane service: wires the API (api.py) and the mode machine to the bus.

Run alone: ``python -m services.control_plane.service`` (or ``trepang run
control_plane``); it needs a Zenoh router (``trepang router``).
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import uvicorn
from fastapi import FastAPI
from pydantic import Field, SecretStr

from services.control_plane.api import ControlPlane, VehicleUnavailable, create_app
from services.control_plane.tasking_routes import NOT_RUNNING as TASKING_NOT_RUNNING, TaskingUnavailable
from services.control_plane.auth import load_or_create_token, read_token_file
from shared import topics
from shared.bus import Alive, BusError
from shared.runtime import Service, run_service
from shared.schemas import (Command, ModeEvent, ModeState, ServiceStats, TaskingReply, TaskingRequest, Telemetry,
                            VehicleReply, VehicleRequest)
from shared.settings import ServiceSettings


class ControlPlaneSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "control_plane"

    host: str = Field("127.0.0.1", description="address to serve on; keep loopback unless behind a firewall")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port")
    token: SecretStr | None = Field(None, description="bearer token for mutating calls; generated if unset")
    token_file: Path | None = Field(None, description="file holding the bearer token, e.g. a compose secret "
                                    "(/run/secrets/control_plane_token); used when token is unset")
    telemetry_stale_s: float = Field(2.0, gt=0, description="telemetry older than this means no vehicle link")
    mode_republish_s: float = Field(1.0, gt=0, description="the mode is republished this often for late joiners")
    vehicle_timeout_s: float = Field(5.0, gt=0, description="how long to wait for the gateway's answer")
    tasking_timeout_s: float = Field(2.0, gt=0, description="how long to wait for gaze tasking's answer "
                                                            "(goto from gaze, the selection)")


class BusBackend:
    def __init__(self, service: "ControlPlaneService") -> None:
        self.service = service
        bus = service.bus
        self.bus = bus
        self._telemetry = bus.input(topics.TELEMETRY)
        self._mode_pub = bus.publisher(topics.MODE)
        self._pilot_pub = bus.publisher(topics.CMD_PILOT)
        self._stats: dict[str, ServiceStats] = {}
        self._stats_lock = threading.Lock()
        bus.input(topics.STATS, self._on_stats)
        # Presence is pushed by a liveliness subscription, not polled with a liveliness query:
        # a query has a deadline, and on a loaded host it can end before every token answered,
        # which read as "the gateway is not running" while it was.
        self._present: dict[str, Alive] = {}
        self._present_lock = threading.Lock()
        bus.watch_health(self._on_presence)

    def _on_presence(self, alive: Alive, appeared: bool) -> None:
        with self._present_lock:
            if appeared:
                self._present[alive.key] = alive
            else:
                self._present.pop(alive.key, None)

    def _on_stats(self, stats: ServiceStats) -> None:
        with self._stats_lock:
            self._stats[stats.instance] = stats

    def telemetry(self) -> tuple[Telemetry | None, float]:
        return self._telemetry.get_with_age()

    def present(self, service: str) -> bool:
        """Whether an instance of ``service`` holds its liveliness token (the subscription's view)."""
        with self._present_lock:
            return any(a.service == service for a in self._present.values())

    def alive(self) -> list[dict[str, Any]]:
        rows = []
        with self._stats_lock:
            stats = dict(self._stats)
        with self._present_lock:
            present = sorted(self._present.values(), key=lambda a: (a.service, a.instance))
        for alive in present:
            row: dict[str, Any] = {"service": alive.service, "instance": alive.instance, "alive": True}
            st = stats.get(alive.instance)
            if st is not None:
                row.update(pid=st.pid, state=st.state, rss_mb=round(st.rss_mb, 1), cpu_pct=round(st.cpu_pct, 1),
                           dropped=st.dropped, detail=st.detail)
            rows.append(row)
        return rows

    def dropped(self) -> dict[str, int]:
        total: dict[str, int] = dict(self.bus.dropped())
        alive = {a["instance"] for a in self.alive()}
        with self._stats_lock:
            for instance, st in self._stats.items():
                if instance in alive and instance != self.bus.instance:
                    for key, count in st.dropped.items():
                        total[key] = total.get(key, 0) + count
        return total

    def publish_mode(self, state: ModeState) -> None:
        self._mode_pub.put(state.model_copy())

    def publish_pilot(self, command: Command) -> None:
        self._pilot_pub.put(command)

    def vehicle_request(self, request: VehicleRequest) -> VehicleReply:
        if not any(a["service"] == "vehicle_gateway" for a in self.alive()):
            raise VehicleUnavailable("the vehicle gateway is not running: start it (trepang up) and retry")
        try:
            return self.bus.request(topics.VEHICLE_REQUEST, request,
                                    timeout_s=min(self.service.settings.vehicle_timeout_s, request.timeout_s + 1.0))
        except BusError as exc:
            raise VehicleUnavailable(str(exc), timeout="no reply" in str(exc)) from exc

    def tasking_request(self, request: TaskingRequest) -> TaskingReply:
        if not any(a["service"] == "gaze_tasking" for a in self.alive()):
            raise TaskingUnavailable(TASKING_NOT_RUNNING)
        try:
            return self.bus.request(topics.TASKING_CONTROL, request, timeout_s=self.service.settings.tasking_timeout_s)
        except BusError as exc:
            raise TaskingUnavailable(f"gaze tasking did not answer: {exc}; is it overloaded? retry, or restart it",
                                     timeout=True) from exc

    def count_drop(self, key: str, reason: str) -> None:
        self.bus.count_drop(key, reason)

    def extra_routes(self, app: FastAPI, require_token) -> None:
        """Routes other capabilities add to the control plane (recording, servo state)."""
        from services.control_plane.recording_routes import add_routes as add_recording_routes

        add_recording_routes(app, require_token, self.bus, self.present)


class ControlPlaneService(Service):
    """FastAPI control plane: modes, arming, pilot input, telemetry, health."""

    Settings = ControlPlaneSettings

    def start(self) -> None:
        settings: ControlPlaneSettings = self.settings
        configured = settings.token.get_secret_value() if settings.token else None
        if configured is None and settings.token_file is not None:
            configured = read_token_file(settings.token_file)
        token, path, created = load_or_create_token(configured, settings.state_dir)
        if created:
            # Printed once, on the terminal: never logged, never on the bus.
            print(f"control-plane token (stored in {path}, mode 0600; shown this once):\n  {token}", flush=True)
        self.backend = BusBackend(self)
        self.plane = ControlPlane(self.backend, token, settings.telemetry_stale_s)
        self.bus.input(topics.VEHICLE_EVENT, self._on_vehicle_event)
        self.app = create_app(self.plane)
        config = uvicorn.Config(self.app, host=settings.host, port=settings.port, log_level="warning",
                                access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)

    def _on_vehicle_event(self, event: ModeEvent) -> None:
        changed = self.plane.vehicle_event(event)
        if changed is not None:
            self.log.warning("mode %s -> %s by the gateway: %s", event.from_mode.value, event.to_mode.value,
                             event.reason)

    def run(self, stop: threading.Event) -> None:
        thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)
        thread.start()
        while not self.server.started and thread.is_alive():
            time.sleep(0.02)
        if not thread.is_alive():
            raise RuntimeError(f"HTTP server could not start on {self.settings.host}:{self.settings.port}")
        self.log.info("control plane on http://%s:%d (API /api/v1, docs /docs)", self.settings.host,
                      self.settings.port)
        self.backend.publish_mode(self.plane.modes.state)
        while not stop.wait(self.settings.mode_republish_s):
            try:
                self.plane.observe()
                self.backend.publish_mode(self.plane.modes.state)
            except Exception:
                self.log.exception("mode publish failed")
        self.server.should_exit = True
        thread.join(timeout=1.5)

    def stats_detail(self) -> dict[str, Any]:
        return {"mode": self.plane.modes.state.mode.value} if hasattr(self, "plane") else {}


if __name__ == "__main__":
    sys.exit(run_service(ControlPlaneService))
