"""The control plane as a real uvicorn process on a real bus."""

from __future__ import annotations

import json
import stat
import time

import httpx
import pytest
from websockets.sync.client import connect

from shared import schemas as s, topics as t
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until

TOKEN = "test-token-not-a-secret"


@pytest.fixture
def plane(spawn, make_bus):
    port = free_port()
    proc = spawn(["services.control_plane.service"],
                 env={"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": TOKEN})
    wait_port("127.0.0.1", port, 20)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1", timeout=10)
    yield client, port, proc
    client.close()


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def vehicle_state(bus, stop_after: float = 0.0, **fields):
    """Publish telemetry as the gateway would (the control plane's input)."""
    bus.publish(t.TELEMETRY, s.Telemetry(link=s.LinkState.up, **fields))


def test_read_only_calls_need_no_token_and_status_lists_services(plane):
    client, _, _ = plane
    body = wait_until(lambda: (r := client.get("/status")).status_code == 200
                      and any(x["service"] == "control_plane" for x in r.json()["services"]) and r.json(), 10)
    assert body["mode"]["mode"] == "pilot" and body["armed"] is False and body["vehicle_link"] == "no_gateway"
    assert body["dropped_total"] == 0
    assert client.get("/mode").json()["mode"] == "pilot"
    assert client.get("/../../docs").status_code == 200
    assert "paths" in client.get("/../../openapi.json").json()
    assert "operator console" in client.get("/../../").text
    blueos = client.get("/../../register_service").json()     # BlueOS's sidebar entry (docs/deploy.md)
    assert blueos["name"] == "Trepang" and blueos["api"] == "/docs" and blueos["version"]


@pytest.mark.parametrize("method,path,body", [
    ("PUT", "/mode", {"mode": "pilot"}), ("POST", "/arm", None), ("POST", "/disarm", None),
    ("PUT", "/pilot", {"surge": 0.1}),
])
def test_mutating_calls_need_the_token(plane, method, path, body):
    client, _, _ = plane
    assert client.request(method, path, json=body).status_code == 401
    wrong = client.request(method, path, json=body, headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401 and wrong.headers["www-authenticate"] == "Bearer"


def test_bad_bodies_get_422_naming_the_field(plane):
    client, _, _ = plane
    for body, field in [({"mode": "fly"}, "mode"), ({"mode": "hybrid", "depth_m": -3}, "depth_m"),
                        ({"mode": "hybrid", "heading_deg": 400}, "heading_deg"),
                        ({"mode": "autonomous", "controller": "magic"}, "controller"), ({}, "mode"),
                        ({"mode": "pilot", "extra": 1}, "extra")]:
        r = client.put("/mode", json=body, headers=AUTH)
        assert r.status_code == 422, body
        assert field in [str(p) for p in r.json()["detail"][0]["loc"]], r.json()
    r = client.put("/pilot", json={"surge": 2.0}, headers=AUTH)
    assert r.status_code == 422 and "surge" in r.json()["detail"][0]["loc"]
    for raw in (b'{"surge": NaN}', b'{"yaw": Infinity}', b'{"surge": 0.1'):
        r = client.put("/pilot", content=raw, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 422, (raw, r.status_code, r.text)


def test_mode_transitions_refused_with_409_and_reasons_then_allowed(plane, make_bus):
    client, _, _ = plane
    bus = make_bus("gateway_stand_in")
    modes = []
    bus.subscribe(t.MODE, modes.append)
    r = client.put("/mode", json={"mode": "autonomous"}, headers=AUTH)
    assert r.status_code == 409 and "link" in r.json()["detail"]
    r = client.put("/mode", json={"mode": "hybrid"}, headers=AUTH)
    assert r.status_code == 409
    vehicle_state(bus, armed=False, depth_m=1.5, heading_deg=10.0)
    time.sleep(0.3)
    r = client.put("/mode", json={"mode": "autonomous", "controller": "fuzzy"}, headers=AUTH)
    assert r.status_code == 409 and "armed" in r.json()["detail"]
    r = client.put("/mode", json={"mode": "hybrid", "depth_m": 2.0}, headers=AUTH)
    assert r.status_code == 200 and r.json()["depth_m"] == 2.0 and r.json()["heading_deg"] == 10.0
    wait_until(lambda: any(m.mode == s.OperatingMode.hybrid and m.depth_m == 2.0 for m in modes), 5,
               message="hybrid mode on the bus")
    vehicle_state(bus, armed=True, depth_m=2.0, heading_deg=10.0)
    time.sleep(0.3)
    r = client.put("/mode", json={"mode": "autonomous", "controller": "fuzzy"}, headers=AUTH)
    assert r.status_code == 409 and "detector and fuzzy_servo" in r.json()["detail"]
    detector, servo = make_bus("detector"), make_bus("fuzzy_servo")
    detector.declare_health()
    servo.declare_health()
    time.sleep(0.5)
    vehicle_state(bus, armed=True, depth_m=2.0, heading_deg=10.0)
    r = client.put("/mode", json={"mode": "autonomous", "controller": "fuzzy"}, headers=AUTH)
    assert r.status_code == 200, r.text
    wait_until(lambda: any(m.mode == s.OperatingMode.autonomous for m in modes), 5)
    # The controller dies: the mode falls back to pilot by itself, with the reason.
    servo.close()
    vehicle_state(bus, armed=True, depth_m=2.0, heading_deg=10.0)
    time.sleep(0.6)
    mode = client.get("/mode").json()
    assert mode["mode"] == "pilot" and "fuzzy_servo" in mode["reason"]


def test_gateway_handback_event_returns_the_mode_to_pilot(plane, make_bus):
    client, _, _ = plane
    bus = make_bus("vehicle_gateway")
    vehicle_state(bus, armed=True, depth_m=2.0, heading_deg=0.0)
    time.sleep(0.3)
    assert client.put("/mode", json={"mode": "hybrid"}, headers=AUTH).status_code == 200
    bus.publish(t.VEHICLE_EVENT, s.ModeEvent(from_mode=s.OperatingMode.hybrid, to_mode=s.OperatingMode.pilot,
                                             reason="pilot override"))
    wait_until(lambda: client.get("/mode").json()["reason"] == "pilot override", 5)


def test_pilot_commands_reach_the_bus_by_rest_and_websocket(plane, make_bus):
    client, port, _ = plane
    bus = make_bus("listener")
    cmds = []
    bus.subscribe(t.CMD_PILOT, cmds.append)
    time.sleep(0.3)
    assert client.put("/pilot", json={"surge": 0.5, "yaw": -0.25}, headers=AUTH).status_code == 200
    wait_until(lambda: cmds, 5)
    assert (cmds[0].surge, cmds[0].yaw, cmds[0].source) == (0.5, -0.25, s.CommandSource.pilot)
    url = f"ws://127.0.0.1:{port}/api/v1/pilot/ws"
    with connect(url) as ws:
        ws.send(json.dumps({"token": "wrong"}))
        assert "unauthorized" in json.loads(ws.recv())["error"]
    with connect(url) as ws:
        ws.send(json.dumps({"token": TOKEN}))
        assert json.loads(ws.recv())["authenticated"] is True
        ws.send(json.dumps({"surge": 3}))
        assert "surge" in json.loads(ws.recv())["error"]["loc"]
        for i in range(5):
            ws.send(json.dumps({"sway": i / 10}))
    wait_until(lambda: [c.sway for c in cmds[1:]] == [0.0, 0.1, 0.2, 0.3, 0.4], 5)
    with connect(url, additional_headers=AUTH) as ws:
        ws.send(json.dumps({"heave": 0.7}))
    wait_until(lambda: cmds[-1].heave == 0.7, 5)
    wait_until(lambda: client.get("/status").json()["dropped_total"] >= 1, 5, message="bad WS command counted")


def test_telemetry_websocket_streams(plane, make_bus):
    _, port, _ = plane
    bus = make_bus("vehicle_gateway")
    with connect(f"ws://127.0.0.1:{port}/api/v1/telemetry") as ws:
        time.sleep(0.3)
        vehicle_state(bus, armed=True, depth_m=3.25)
        frame = json.loads(ws.recv(timeout=5))
        assert frame["depth_m"] == 3.25 and frame["armed"] is True


def test_arm_without_gateway_503_and_refusal_409(plane, make_bus):
    client, _, _ = plane
    r = client.post("/arm", headers=AUTH)
    assert r.status_code == 503 and "gateway is not running" in r.json()["detail"]
    gw = make_bus("vehicle_gateway")
    gw.serve(t.VEHICLE_REQUEST, lambda req, blob: s.VehicleReply(ok=False, result="MAV_RESULT_DENIED",
                                                                 message="pre-arm check failed"))
    gw.declare_health()
    time.sleep(0.5)
    r = client.post("/arm", headers=AUTH)
    assert r.status_code == 409
    assert "MAV_RESULT_DENIED" in r.json()["detail"] and "pre-arm" in r.json()["detail"]


def test_token_generated_once_stored_0600(spawn, service_env, tmp_path):
    state = tmp_path / "state"
    for run in range(2):
        port = free_port()
        proc = spawn(["services.control_plane.service"], env={"TREPANG_CONTROL_PLANE_PORT": str(port)},
                     name=f"cp{run}")
        wait_port("127.0.0.1", port, 20)
        token_file = state / "control_plane.token"
        token = token_file.read_text().strip()
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600 and len(token) >= 32
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1") as client:
            assert client.put("/mode", json={"mode": "pilot"},
                              headers={"Authorization": f"Bearer {token}"}).status_code == 200
        proc.terminate()
        proc.wait(5)
        printed = proc.log_path.read_text()
        assert printed.count(token) == (1 if run == 0 else 0), "the token is printed once, at creation"


def test_token_from_a_file_as_a_compose_secret_gives_it(spawn, tmp_path):
    secret = tmp_path / "control_plane_token"
    secret.write_text("token-from-the-secret-file\n")
    port = free_port()
    proc = spawn(["services.control_plane.service"],
                 env={"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN_FILE": str(secret)})
    wait_port("127.0.0.1", port, 20)
    with httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1") as client:
        good = {"Authorization": "Bearer token-from-the-secret-file"}
        assert client.put("/mode", json={"mode": "pilot"}, headers=good).status_code == 200
        assert client.put("/mode", json={"mode": "pilot"}, headers=AUTH).status_code == 401
    proc.terminate()
    proc.wait(5)
    assert "token-from-the-secret-file" not in proc.log_path.read_text()
    assert not (tmp_path / "state" / "control_plane.token").exists(), "no token generated beside the secret"


def test_a_missing_token_file_stops_it_saying_which(spawn, tmp_path):
    proc = spawn(["services.control_plane.service"],
                 env={"TREPANG_CONTROL_PLANE_PORT": str(free_port()),
                      "TREPANG_CONTROL_PLANE_TOKEN_FILE": str(tmp_path / "absent")})
    assert proc.wait(30) != 0
    assert f"the token file {tmp_path / 'absent'} cannot be read" in proc.log_path.read_text()
