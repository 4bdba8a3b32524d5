"""The goto, the gaze selection and the autonomous target: the routes in process, on a backend
that stands in for the bus (the API's Backend protocol), and the mode machine alone."""

from __future__ import annotations

import math
import warnings
from typing import Any

import pytest

from services.control_plane.api import ControlPlane, create_app
from services.control_plane.modes import ModeMachine, TransitionRefused, VehicleReadiness
from services.control_plane.tasking_routes import NOT_RUNNING, TaskingUnavailable
from shared import schemas as s

with warnings.catch_warnings():
    warnings.simplefilter("ignore")   # starlette's note on its httpx transport
    from fastapi.testclient import TestClient

TOKEN = "test-token-not-a-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
API = "/api/v1"
READY = VehicleReadiness(link_up=True, armed=True, depth_m=2.0, heading_deg=90.0)


class Backend:
    """What the control plane needs of the bus, held in memory: telemetry, who is alive, gaze
    tasking's answers (a reply, or an exception to raise), the published modes."""

    def __init__(self) -> None:
        self.tele: s.Telemetry | None = None
        self.services: set[str] = {"control_plane"}
        self.tasking: s.TaskingReply | Exception = TaskingUnavailable(NOT_RUNNING)
        self.asked: list[s.TaskingRequest] = []
        self.modes: list[s.ModeState] = []

    def telemetry(self) -> tuple[s.Telemetry | None, float]:
        return self.tele, 0.1

    def alive(self) -> list[dict[str, Any]]:
        return [{"service": name, "instance": name, "alive": True} for name in sorted(self.services)]

    def dropped(self) -> dict[str, int]:
        return {}

    def publish_mode(self, state: s.ModeState) -> None:
        self.modes.append(state)

    def publish_pilot(self, command: s.Command) -> None:
        pass

    def vehicle_request(self, request: s.VehicleRequest) -> s.VehicleReply:
        return s.VehicleReply(ok=True, result="MAV_RESULT_ACCEPTED")

    def tasking_request(self, request: s.TaskingRequest) -> s.TaskingReply:
        self.asked.append(request)
        if isinstance(self.tasking, Exception):
            raise self.tasking
        return self.tasking

    def count_drop(self, key: str, reason: str) -> None:
        pass

    def extra_routes(self, app, require_token) -> None:
        pass


@pytest.fixture
def api():
    backend = Backend()
    plane = ControlPlane(backend, TOKEN)
    with TestClient(create_app(plane), base_url="http://testserver") as client:
        yield client, backend, plane


def linked(backend: Backend, position: s.PositionEstimate | None = None, armed: bool = True,
           heading: float = 90.0) -> None:
    backend.tele = s.Telemetry(link=s.LinkState.up, armed=armed, depth_m=2.5, heading_deg=heading, position=position,
                               stamp_ns=1_800_000_000_000_000_000)


def test_the_new_calls_need_the_token_and_reads_do_not(api):
    client, backend, _ = api
    for method, path, body in [("POST", "/goto", {"source": "api", "forward_m": 1.0}), ("DELETE", "/goto", None),
                               ("DELETE", "/selection", None)]:
        assert client.request(method, API + path, json=body).status_code == 401, path
        wrong = client.request(method, API + path, json=body, headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401, path
    assert backend.asked == [] and backend.modes == []
    assert client.get(f"{API}/selection").status_code == 503   # read-only: no token; no gaze tasking here


def test_goto_without_the_vehicle_link_is_409_saying_so(api):
    client, backend, _ = api
    r = client.post(f"{API}/goto", json={"source": "api", "forward_m": 2.0}, headers=AUTH)
    assert r.status_code == 409 and "vehicle link" in r.json()["detail"]
    backend.tele = s.Telemetry(link=s.LinkState.lost, armed=True, depth_m=2.0, heading_deg=0.0)
    r = client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH)
    assert r.status_code == 409 and "vehicle link" in r.json()["detail"]
    linked(backend, armed=False)
    r = client.post(f"{API}/goto", json={"source": "api", "forward_m": 2.0}, headers=AUTH)
    assert r.status_code == 409 and "POST /api/v1/arm" in r.json()["detail"]
    assert backend.modes == []


def test_goto_from_the_api_without_a_position_is_a_body_frame_waypoint_in_hybrid(api):
    client, backend, plane = api
    linked(backend, heading=90.0)
    r = client.post(f"{API}/goto", json={"source": "api", "forward_m": 2.0, "right_m": -0.5}, headers=AUTH)
    assert r.status_code == 200, r.text
    state = s.ModeState.model_validate(r.json())
    assert state.mode is s.OperatingMode.hybrid and state.depth_m == 2.5 and state.heading_deg == 90.0
    wp = state.waypoint
    assert (wp.frame, wp.north_m, wp.east_m, wp.heading_deg, wp.source) == ("body", 2.0, -0.5, 90.0, "api")
    assert wp.distance_m == pytest.approx(math.hypot(2.0, 0.5), abs=1e-3) and wp.set_stamp_ns > 0
    assert backend.modes[-1] == plane.modes.state and plane.modes.state.waypoint == wp
    # DELETE cancels it: hybrid stays, holding; a second DELETE changes nothing
    revision = state.revision
    r = client.delete(f"{API}/goto", headers=AUTH)
    assert r.status_code == 200 and r.json()["mode"] == "hybrid" and r.json()["waypoint"] is None
    assert r.json()["revision"] == revision + 1 and r.json()["reason"] == "goto cancelled"
    again = client.delete(f"{API}/goto", headers=AUTH)
    assert again.status_code == 200 and again.json()["revision"] == revision + 1
    # source api without a place is a bad body
    r = client.post(f"{API}/goto", json={"source": "api"}, headers=AUTH)
    assert r.status_code == 422 and "forward_m" in r.json()["detail"]
    assert client.post(f"{API}/goto", json={"source": "api", "forward_m": 50}, headers=AUTH).status_code == 422


def test_goto_from_the_api_with_a_valid_position_is_placed_in_ned_and_keeps_the_hybrid_depth(api):
    client, backend, _ = api
    linked(backend, s.PositionEstimate(north_m=1.0, east_m=-1.0, down_m=2.5, source="dvl"), heading=90.0)
    assert client.put(f"{API}/mode", json={"mode": "hybrid", "depth_m": 1.5}, headers=AUTH).status_code == 200
    r = client.post(f"{API}/goto", json={"source": "api", "forward_m": 2.0, "right_m": 1.0}, headers=AUTH)
    state = s.ModeState.model_validate(r.json())
    assert state.depth_m == 1.5, "already hybrid: its depth setpoint stays"
    # heading 90 (east): forward is east, right is south
    assert state.waypoint.frame == "ned"
    assert (state.waypoint.north_m, state.waypoint.east_m) == (pytest.approx(0.0, abs=1e-9), pytest.approx(1.0))
    # any PUT /mode clears the waypoint
    r = client.put(f"{API}/mode", json={"mode": "hybrid"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["waypoint"] is None


def test_goto_from_gaze_asks_gaze_tasking_and_says_what_to_do_when_it_cannot(api):
    client, backend, _ = api
    linked(backend)
    r = client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH)
    assert r.status_code == 409 and "gaze tasking is not running" in r.json()["detail"]
    backend.tasking = TaskingUnavailable("gaze tasking did not answer: no reply", timeout=True)
    assert client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH).status_code == 503
    backend.tasking = s.TaskingReply(ok=False, message="no waypoint: look at a spot on the seabed first")
    r = client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH)
    assert r.status_code == 409 and "look at a spot on the seabed first" in r.json()["detail"]
    candidate = s.GazeWaypoint(waypoint=s.Waypoint(frame="ned", north_m=3.0, east_m=1.0, distance_m=3.2),
                               u=0.5, v=0.7, ray_range_m=3.5)
    backend.tasking = s.TaskingReply(ok=True, waypoint=candidate)
    r = client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH)
    assert r.status_code == 409 and "no valid position estimate" in r.json()["detail"]
    linked(backend, s.PositionEstimate(north_m=0.0, east_m=0.0, down_m=2.5))
    r = client.post(f"{API}/goto", json={"source": "gaze"}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["waypoint"]["north_m"] == 3.0 and r.json()["waypoint"]["source"] == "gaze"
    assert [a.action for a in backend.asked] == ["waypoint"] * 5


def test_the_selection_routes_ask_gaze_tasking(api):
    client, backend, _ = api
    assert client.get(f"{API}/selection").status_code == 503
    assert client.delete(f"{API}/selection", headers=AUTH).status_code == 503
    selected = s.GazeSelection(state="selected", track_id=3, label="sea_urchin", reason="fixation on it")
    backend.tasking = s.TaskingReply(ok=True, message="tracked", selection=selected)
    got = client.get(f"{API}/selection")
    assert got.status_code == 200 and got.json()["label"] == "sea_urchin" and got.json()["track_id"] == 3
    backend.tasking = s.TaskingReply(ok=True, message="released", selection=s.GazeSelection(reason="released"))
    released = client.delete(f"{API}/selection", headers=AUTH)
    assert released.status_code == 200 and released.json()["selection"]["state"] == "none"
    backend.tasking = TaskingUnavailable("gaze tasking did not answer", timeout=True)
    assert client.get(f"{API}/selection").status_code == 503
    assert [a.action for a in backend.asked] == ["status", "release", "status", "release", "status"]


def test_target_gaze_needs_gaze_tasking_alive_and_is_kept(api):
    client, backend, plane = api
    linked(backend)
    backend.services |= {"detector", "fuzzy_servo"}
    r = client.put(f"{API}/mode", json={"mode": "autonomous", "target": "gaze"}, headers=AUTH)
    assert r.status_code == 409, r.text
    assert "needs gaze_tasking running" in r.json()["detail"] and "trepang run gaze_tasking" in r.json()["detail"]
    backend.services.add("gaze_tasking")
    r = client.put(f"{API}/mode", json={"mode": "autonomous", "target": "gaze"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["target"] == "gaze"
    r = client.put(f"{API}/mode", json={"mode": "autonomous"}, headers=AUTH)
    assert r.json()["target"] == "gaze", "kept when unset"
    # gaze tasking stops: back to pilot, the way the controllers' processes do
    backend.services.discard("gaze_tasking")
    assert client.get(f"{API}/mode").json()["mode"] == "pilot"
    assert plane.modes.state.reason == "gaze_tasking stopped"
    r = client.put(f"{API}/mode", json={"mode": "autonomous", "target": "any"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["target"] == "any"
    assert client.put(f"{API}/mode", json={"mode": "autonomous", "target": "eyes"}, headers=AUTH).status_code == 422


def test_the_openapi_documents_the_new_status_codes(api):
    client, _, _ = api
    paths = client.get("/openapi.json").json()["paths"]
    assert {"401", "409", "422", "503"} <= set(paths[f"{API}/goto"]["post"]["responses"])
    assert "401" in paths[f"{API}/goto"]["delete"]["responses"]
    assert "503" in paths[f"{API}/selection"]["get"]["responses"]
    assert {"401", "409", "503"} <= set(paths[f"{API}/selection"]["delete"]["responses"])


# ---------------------------------------------------------------------- the mode machine alone

def test_the_gateway_ending_a_goto_clears_the_waypoint_and_holds_the_heading_of_then():
    machine = ModeMachine()
    wp = s.Waypoint(frame="body", north_m=2.0, east_m=0.0, heading_deg=90.0)
    state = machine.goto(wp, READY, "goto")
    assert state.mode is s.OperatingMode.hybrid and state.waypoint == wp and state.depth_m == 2.0
    took_over = s.ModeEvent(from_mode=s.OperatingMode.hybrid, to_mode=s.OperatingMode.hybrid,
                            reason="pilot took over the goto (surge +0.40 beyond the 0.15 dead-band)")
    changed = machine.external(took_over, heading_deg=123.0)
    assert changed.waypoint is None and changed.mode is s.OperatingMode.hybrid and changed.heading_deg == 123.0
    assert changed.reason.startswith("pilot took over the goto")
    assert machine.external(took_over) is None, "no goto left to end"
    # a hand-back to pilot clears it too, and so does a disarm while the goto is on
    machine.goto(wp, READY, "goto")
    assert machine.external(s.ModeEvent(from_mode=s.OperatingMode.hybrid, to_mode=s.OperatingMode.pilot,
                                        reason="vehicle link lost")).waypoint is None
    machine.goto(wp, READY, "goto")
    disarmed = machine.observe(VehicleReadiness(link_up=True, armed=False, depth_m=2.0, heading_deg=45.0), set())
    assert disarmed.mode is s.OperatingMode.hybrid and disarmed.waypoint is None and disarmed.heading_deg == 45.0
    with pytest.raises(TransitionRefused, match="arm"):
        machine.goto(wp, VehicleReadiness(link_up=True, armed=False, depth_m=2.0, heading_deg=0.0), "goto")
