"""Whole-stack autonomous capture: simulator (ArduSub MAVLink, rendered camera), vehicle
gateway, control plane, the shipped detector and the fuzzy servo as real processes; the
mission switches to autonomous capture through the API and counts capture events."""

from __future__ import annotations

import secrets
import time

import httpx
import pytest

from services.detector.inference import DEFAULT_MODEL
from services.fuzzy_servo.controller import ServoConfig
from missions.capture import run_capture_mission
from shared import topics
from shared.bus import open_bus
from missions.demo import STACK_ENV
from shared.launcher import Launcher, free_port
from shared.registry import discover
from shared.settings import BusSettings
from tests.helpers import capture_stack_env, disarm_quietly, wait_until

SERVICES = ("simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo")


def test_the_stack_publishes_every_box_the_servo_would_track():
    # a detector threshold above the servo's tracking score would cut its hysteresis off
    assert float(STACK_ENV["TREPANG_DETECTOR_SCORE_THRESHOLD"]) <= ServoConfig.track_score < ServoConfig.min_score


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_autonomous_capture_through_the_whole_stack(router_endpoint, tmp_path, vehicle):
    if not DEFAULT_MODEL.exists():
        pytest.skip(f"the shipped detector model {DEFAULT_MODEL} is not there (the detector area ships it)")
    specs = discover()
    port, mav = free_port(), free_port()
    token = secrets.token_urlsafe(16)
    # the servo acquires at 0.5 and keeps tracking down to 0.25 (hysteresis): let those boxes through
    env = capture_stack_env(port, mav, token, tmp_path / "state", 8,
                            STACK_ENV["TREPANG_DETECTOR_SCORE_THRESHOLD"])
    launcher = Launcher([specs[n] for n in SERVICES], router_endpoint, start_router=False, env=env,
                        vehicle=vehicle, quiet=True, output=open(tmp_path / "stack.log", "w"))
    launcher.start()
    bus = open_bus(BusSettings(connect=[router_endpoint]), vehicle, "capture-test")
    base = f"http://127.0.0.1:{port}"
    try:
        api = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=10)
        telemetry = bus.latest(topics.TELEMETRY)

        def ready():
            try:
                status = api.get("/api/v1/status").json()
            except httpx.HTTPError:
                return False
            alive = {s["service"] for s in status["services"]}
            return status["vehicle_link"] == "up" and {"detector", "fuzzy_servo"} <= alive

        wait_until(ready, 90, 0.5, message="vehicle link and the detector + servo alive")
        assert api.post("/api/v1/arm").status_code == 200
        wait_until(lambda: telemetry.get() is not None and telemetry.get().armed, 5, message="armed")
        result = run_capture_mission(base, token, bus, timeout_s=240.0, min_captures=1)
        assert result["success"], result
        assert result["captured"] >= 1 and result["captures"][0]["by"] == "simulator"
        # handed back to the pilot at the end
        wait_until(lambda: api.get("/api/v1/mode").json()["mode"] == "pilot", 5, message="pilot mode after")
    finally:
        disarm_quietly(base, token)
        bus.close()
        launcher.stop()
