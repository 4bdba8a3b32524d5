"""One whole stack per test module: simulator (ArduSub MAVLink over TCP), a wire tap
between it and the vehicle gateway, the gateway, and the control plane — real
processes on the session's Zenoh router, on a vehicle id of their own.

The tap (tests.vehicle_gateway.wiretap) is a TCP relay: it lets the tests see
when each MANUAL_CONTROL left the gateway, cut the cable, and inject bytes, with
the real simulator behind it.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from shared import topics
from shared.bus import open_bus
from shared.launcher import Launcher, free_port
from shared.registry import discover
from shared.settings import BusSettings
from tests.vehicle_gateway.wiretap import WireTap
from tests.helpers import wait_port, wait_until

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Stack:
    vehicle: str
    api: httpx.Client
    bus: object
    tap: WireTap
    launcher: Launcher
    env: dict
    log_path: Path
    telemetry: object = None
    truth: object = None
    gateway_stats: object = None
    events: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    modes: list = field(default_factory=list)
    children: list = field(default_factory=list)

    def tele(self):
        value, age = self.telemetry.get_with_age()
        assert value is not None and age < 2.0, "no telemetry from the gateway"
        return value

    def status(self) -> dict:
        response = self.api.get("/api/v1/status")
        response.raise_for_status()
        return response.json()

    def pilot(self, **axes) -> httpx.Response:
        return self.api.put("/api/v1/pilot", json=axes)

    def mode(self, mode: str, **extra) -> httpx.Response:
        return self.api.put("/api/v1/mode", json={"mode": mode, **extra})

    def arm(self) -> None:
        response = self.api.post("/api/v1/arm")
        assert response.status_code == 200, response.text
        wait_until(lambda: self.tele().armed, 3, message="armed in telemetry")

    def reset(self) -> None:
        """Pilot mode, disarmed, link up: the state every test starts from."""
        self.tap.restore()
        wait_until(lambda: self.status()["vehicle_link"] == "up", 15, message="vehicle link up")
        self.api.post("/api/v1/disarm")
        wait_until(lambda: self.tele().mode == "pilot" and not self.tele().armed, 5, message="pilot, disarmed")

    def spawn_controller(self, *args: str) -> subprocess.Popen:
        log = open(self.log_path.with_name(f"controller-{len(self.children)}.log"), "ab")
        proc = subprocess.Popen([sys.executable, "-m", "tests.stack.controller", *args], env=self.env,
                                stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        self.children.append((proc, log))
        return proc

    def gateway_detail(self) -> dict:
        stats = self.gateway_stats.get()
        return {} if stats is None else {**stats.detail, "dropped": stats.dropped}


@pytest.fixture(scope="module")
def stack(router_endpoint, tmp_path_factory):
    specs = discover()
    for name in ("simulator", "vehicle_gateway", "control_plane"):
        assert name in specs, f"the whole-stack tests need the {name} service"
    tmp = tmp_path_factory.mktemp("stack")
    vehicle = f"s{uuid.uuid4().hex[:10]}"
    sim_port, api_port = free_port(), free_port()
    token = secrets.token_urlsafe(16)
    tap = WireTap(("127.0.0.1", sim_port))
    env = {
        "PYTHONUNBUFFERED": "1",
        "TREPANG_STATE_DIR": str(tmp / "state"),
        "TREPANG_CONTROL_PLANE_PORT": str(api_port),
        "TREPANG_CONTROL_PLANE_TOKEN": token,
        "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{sim_port}"]),
        "TREPANG_SIMULATOR_CAMERA": "false",
        "TREPANG_SIMULATOR_CURRENTS": "false",
        "TREPANG_VEHICLE_GATEWAY_MAVLINK": tap.url,
        "TREPANG_VEHICLE_GATEWAY_WATER": "sea",
    }
    log_path = tmp / "stack.log"
    log = open(log_path, "w")
    launcher = Launcher([specs["simulator"], specs["vehicle_gateway"], specs["control_plane"]], router_endpoint,
                        start_router=False, env=env, output=log, vehicle=vehicle)
    launcher.start()
    bus = open_bus(BusSettings(connect=[router_endpoint]), vehicle, "stack_test")
    api = httpx.Client(base_url=f"http://127.0.0.1:{api_port}", headers={"Authorization": f"Bearer {token}"},
                       timeout=10.0)
    child_env = dict(launcher.env)
    s = Stack(vehicle, api, bus, tap, launcher, child_env, log_path)
    s.telemetry = bus.latest(topics.TELEMETRY)
    s.truth = bus.latest(topics.SIM_TRUTH)
    s.gateway_stats = bus.latest(topics.STATS, "vehicle_gateway", "**")
    bus.subscribe(topics.VEHICLE_EVENT, s.events.append)
    bus.subscribe(topics.VEHICLE_WARNING, s.warnings.append)
    bus.subscribe(topics.MODE, s.modes.append)
    try:
        wait_port("127.0.0.1", api_port, timeout=30)
        wait_until(lambda: s.telemetry.get() is not None and s.telemetry.get().link.value == "up"
                   and s.telemetry.get().heading_deg is not None, 30, message="the stack's vehicle link")
        yield s
    finally:
        for proc, child_log in s.children:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            child_log.close()
        try:
            api.post("/api/v1/disarm")
        except httpx.HTTPError:
            pass
        api.close()
        bus.close()
        launcher.stop()
        tap.close()
        log.close()
        if os.environ.get("TREPANG_TEST_SHOW_STACK_LOG"):
            print(log_path.read_text())


@pytest.fixture
def fresh(stack):
    stack.reset()
    stack.events.clear()
    stack.warnings.clear()
    yield stack
    for proc, _ in stack.children:
        if proc.poll() is None:
            proc.kill()
    stack.pilot()


def wire_times(tap: WireTap, since: float) -> list[tuple[float, object]]:
    return tap.sent("MANUAL_CONTROL", since)


def first_neutral_after(tap: WireTap, since: float, timeout: float = 2.0) -> float:
    """Time the first neutral MANUAL_CONTROL crossed the tap after ``since``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for t, m in tap.sent("MANUAL_CONTROL", since):
            if m.x == 0 and m.y == 0 and m.r == 0 and m.z == 500:
                return t
        time.sleep(0.01)
    raise AssertionError("no neutral MANUAL_CONTROL at the wire")
