"""The gateway process with the control plane, against a scripted MAVLink peer for what
the simulator never does: refuse arming, stay silent, start with a boot banner."""

from __future__ import annotations

import secrets

import httpx
import pytest

from shared.launcher import free_port
from tests.helpers import wait_port, wait_until
from tests.vehicle_gateway.peer import MavPeer

BANNER = b"Init ArduSub V4.7.0\r\nFree RAM: 4096\r\n"


@pytest.fixture
def peer():
    p = MavPeer(heartbeat_hz=4.0, banner=BANNER)
    yield p
    p.close()


@pytest.fixture
def plane(spawn, peer):
    port, token = free_port(), secrets.token_urlsafe(12)
    env = {"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": token,
           "TREPANG_VEHICLE_GATEWAY_CONNECTION": peer.url, "TREPANG_VEHICLE_GATEWAY_LINK_LOST_S": "1.0"}
    spawn(["services.vehicle_gateway.service"], env=env, name="gateway")
    spawn(["services.control_plane.service"], env=env, name="control_plane")
    wait_port("127.0.0.1", port, timeout=20)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"},
                      timeout=10.0) as client:
        wait_until(lambda: client.get("/api/v1/status").json()["vehicle_link"] == "up", 15,
                   message="link up through the banner")
        yield client


def test_a_vehicle_that_refuses_arming_is_a_clear_409(plane, peer):
    peer.ack_results[400] = 4  # MAV_RESULT_FAILED, with a "PreArm: ..." STATUSTEXT first
    response = plane.post("/api/v1/arm")
    assert response.status_code == 409
    detail = response.json()["detail"]
    assert "MAV_RESULT_FAILED" in detail and "PreArm: test refuses" in detail
    assert not peer.armed
    del peer.ack_results[400]
    assert plane.post("/api/v1/arm").status_code == 200
    assert peer.armed
    wait_until(lambda: plane.get("/api/v1/status").json()["armed"], 3, message="armed in status")


def test_no_ack_is_a_timeout_and_no_link_is_said_plainly(plane, peer):
    peer.ack_enabled = False
    response = plane.post("/api/v1/arm")
    assert response.status_code == 409 and "TIMEOUT" in response.json()["detail"]
    tries = [m for _, m in peer.messages("COMMAND_LONG") if m.command == 400]
    assert len(tries) == 3 and [m.confirmation for m in tries] == [0, 1, 2]
    peer.heartbeats.clear()
    wait_until(lambda: plane.get("/api/v1/status").json()["vehicle_link"] == "lost", 5, message="link lost")
    response = plane.post("/api/v1/arm")
    assert response.status_code == 409 and "NO_LINK" in response.json()["detail"]


def test_gateway_follows_the_mode_into_ardusub_modes(plane, peer):
    assert plane.post("/api/v1/arm").status_code == 200
    assert plane.put("/api/v1/mode", json={"mode": "hybrid", "depth_m": 1.5}).status_code == 200
    wait_until(lambda: peer.custom_mode == 2, 4, message="ALT_HOLD requested for hybrid")
    assert plane.put("/api/v1/mode", json={"mode": "pilot"}).status_code == 200
    wait_until(lambda: peer.custom_mode == 19, 4, message="MANUAL for pilot")


def test_gateway_asks_for_its_telemetry_streams_when_the_link_comes_up(plane, peer):
    wait_until(lambda: len({int(m.param1) for _, m in peer.messages("COMMAND_LONG") if m.command == 511}) >= 5, 5)
    requests = {int(m.param1): m.param2 for _, m in peer.messages("COMMAND_LONG") if m.command == 511}
    assert requests[30] == 100_000          # ATTITUDE at 10 Hz
    assert requests[137] == 200_000         # SCALED_PRESSURE2 at 5 Hz
