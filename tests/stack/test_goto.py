"""Whole stack: ``POST /api/v1/goto`` drives the simulated vehicle to the place and holds it there
(simulator with its DVL, vehicle gateway, control plane: real processes, MAVLink over TCP)."""

from __future__ import annotations

import math
import time

import pytest

from tests.helpers import wait_until

pytestmark = pytest.mark.slow


def test_a_goto_two_metres_ahead_ends_there_and_stays(fresh):
    s = fresh
    s.arm()
    wait_until(lambda: s.tele().position is not None and s.tele().position.valid, 10,
               message="the DVL's position estimate")
    start, yaw = s.truth.get().position_m, s.truth.get().rpy_rad[2]
    target = (start[0] + 2.0 * math.cos(yaw), start[1] + 2.0 * math.sin(yaw))
    response = s.api.post("/api/v1/goto", json={"source": "api", "forward_m": 2.0})
    assert response.status_code == 200, response.text
    state = response.json()
    assert state["mode"] == "hybrid" and state["waypoint"]["frame"] == "ned"

    def off() -> float:
        here = s.truth.get().position_m
        return math.hypot(here[0] - target[0], here[1] - target[1])

    wait_until(lambda: s.tele().goto_state == "arrived", 20, message="arrived in the telemetry")
    worst, end = 0.0, time.monotonic() + 3.0
    while time.monotonic() < end:
        worst = max(worst, off())
        time.sleep(0.1)
    assert worst < 0.4, f"the vehicle strayed {worst:.2f} m from the place while holding"
    assert off() < 0.25, f"it settled {off():.2f} m from the place"
    assert s.tele().mode == "hybrid" and s.tele().command_source == "goto"
    # a pilot stick ends the goto at the gateway, and the control plane clears the waypoint
    s.pilot(sway=0.5)
    wait_until(lambda: s.api.get("/api/v1/mode").json()["waypoint"] is None, 5, message="the waypoint cleared")
    assert s.api.get("/api/v1/mode").json()["reason"].startswith("pilot took over the goto")
    print(f"\ngoto 2 m: held within {worst:.2f} m of the place (truth)")
