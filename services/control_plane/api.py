"""The REST and WebSocket API, versioned under ``/api/v1`` (OpenAPI at ``/docs``).

This module knows nothing of Zenoh: it talks to a :class:`Backend` that
``service.py`` implements over the bus (and tests may implement otherwise).

Status codes: 401 without a valid token on a mutating call; 409 for a
transition or command the current state does not allow (the reason is in
``detail``); 422 for a bad body (FastAPI names the field); 503 when the process
that must act (the vehicle gateway) is not running; 504 when it does not answer
in time. The goto and gaze-selection routes are in :mod:`.tasking_routes`.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any, Protocol

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.control_plane.auth import token_matches
from services.control_plane.modes import ModeMachine, TransitionRefused, VehicleReadiness
from services.control_plane.tasking_routes import add_routes as add_tasking_routes
from shared.schemas import (Command, CommandSource, ModeEvent, ModeRequest, ModeState, TaskingReply, TaskingRequest,
                            Telemetry, VehicleReply, VehicleRequest)

API = "/api/v1"
# where a degraded service's stats say why (the model services' model_error, the gaze tracker's problem)
DEGRADED_REASON_KEYS = ("model_error", "problem")


class PilotInput(BaseModel):
    """One pilot command: each axis in [-1, 1]."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    surge: float = Field(default=0.0, ge=-1.0, le=1.0, description="forward +")
    sway: float = Field(default=0.0, ge=-1.0, le=1.0, description="right +")
    heave: float = Field(default=0.0, ge=-1.0, le=1.0, description="up +")
    yaw: float = Field(default=0.0, ge=-1.0, le=1.0, description="turn right +")
    pump: bool = False


class VehicleUnavailable(Exception):
    """The gateway is not there or did not answer."""

    def __init__(self, message: str, timeout: bool = False) -> None:
        super().__init__(message)
        self.timeout = timeout


class Backend(Protocol):
    def telemetry(self) -> tuple[Telemetry | None, float]: ...
    def alive(self) -> list[dict[str, Any]]: ...
    def dropped(self) -> dict[str, int]: ...
    def publish_mode(self, state: ModeState) -> None: ...
    def publish_pilot(self, command: Command) -> None: ...
    def vehicle_request(self, request: VehicleRequest) -> VehicleReply: ...
    def tasking_request(self, request: TaskingRequest) -> TaskingReply: ...   # raises TaskingUnavailable
    def count_drop(self, key: str, reason: str) -> None: ...
    def extra_routes(self, app: FastAPI, require_token) -> None: ...


class ControlPlane:
    """State shared by the routes: the mode machine and the backend."""

    def __init__(self, backend: Backend, token: str, telemetry_stale_s: float = 2.0) -> None:
        self.backend = backend
        self.token = token
        self.telemetry_stale_s = telemetry_stale_s
        self.modes = ModeMachine()

    def vehicle_readiness(self) -> VehicleReadiness:
        tele, age = self.backend.telemetry()
        if tele is None or age > self.telemetry_stale_s:
            return VehicleReadiness()
        return VehicleReadiness(link_up=tele.link.value == "up", armed=tele.armed, depth_m=tele.depth_m,
                                heading_deg=tele.heading_deg)

    def alive_names(self) -> set[str]:
        return {a["service"] for a in self.backend.alive()}

    def degraded(self) -> dict[str, str]:
        """Services whose every live instance reports state ``degraded`` in its stats, each
        with the reason its stats give (``model_error``, ``problem``). An instance without
        stats yet counts as ready: stats come once a second, the health token at once."""
        rows: dict[str, list[dict[str, Any]]] = {}
        for row in self.backend.alive():
            rows.setdefault(row["service"], []).append(row)
        out = {}
        for name, instances in rows.items():
            if all(r.get("state") == "degraded" for r in instances):
                detail = instances[0].get("detail") or {}
                out[name] = next((str(detail[k]) for k in DEGRADED_REASON_KEYS if detail.get(k)),
                                 "no reason in its stats")
        return out

    def link_state(self) -> str:
        tele, age = self.backend.telemetry()
        if tele is None:
            return "no_gateway"
        if age > self.telemetry_stale_s:
            return "gateway_silent"
        return tele.link.value

    def observe(self) -> None:
        changed = self.modes.observe(self.vehicle_readiness(), self.alive_names(), self.degraded())
        if changed is not None:
            self.backend.publish_mode(changed)

    def vehicle_event(self, event: ModeEvent) -> ModeState | None:
        """Apply a mode change the gateway made itself; publish and return the new state, if any."""
        changed = self.modes.external(event, self.vehicle_readiness().heading_deg)
        if changed is not None:
            self.backend.publish_mode(changed)
        return changed


def _encodable(value: Any) -> bool:
    try:
        json.dumps(jsonable_encoder(value), allow_nan=False)
        return True
    except (TypeError, ValueError):
        return False


def create_app(plane: ControlPlane) -> FastAPI:
    """The API app: routes for state, vehicle commands, pilot input, the goto and the gaze
    selection, the telemetry stream and the console, then the backend's own routes."""
    app = FastAPI(title="Trepang control plane", version="1",
                  description="Modes, arming, pilot input, telemetry and health of one Trepang vehicle. "
                              "Mutating calls need `Authorization: Bearer <token>`.")
    app.add_exception_handler(RequestValidationError, _invalid_body)
    require_token = _token_check(plane)
    _add_state_routes(app, plane, require_token)
    _add_vehicle_routes(app, plane, require_token)
    _add_pilot_routes(app, plane, require_token)
    add_tasking_routes(app, plane, require_token)
    _add_telemetry_stream(app, plane)
    _add_console(app)
    _add_blueos_registration(app)
    plane.backend.extra_routes(app, require_token)
    return app


async def _invalid_body(_request: Request, exc: RequestValidationError) -> JSONResponse:
    # FastAPI's own handler echoes the input, and a NaN in it cannot be encoded
    # as JSON (it would turn a 422 into a 500): echo it as text instead.
    errors = []
    for error in exc.errors():
        error = dict(error)
        for field in ("input", "ctx"):
            if field in error and not _encodable(error[field]):
                error[field] = repr(error[field])
        errors.append(error)
    return JSONResponse(status_code=422, content={"detail": jsonable_encoder(errors)})


def _token_check(plane: ControlPlane):
    """The dependency that guards mutating routes: 401 without the bearer token."""
    bearer = HTTPBearer(auto_error=False)

    def require_token(creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if creds is None or creds.scheme.lower() != "bearer" or not token_matches(plane.token, creds.credentials):
            raise HTTPException(status_code=401, detail="missing or wrong bearer token: send "
                                "'Authorization: Bearer <token>' (the token is in the state directory)",
                                headers={"WWW-Authenticate": "Bearer"})
    return require_token


def _add_state_routes(app: FastAPI, plane: ControlPlane, require_token) -> None:
    """GET /status, GET and PUT /mode."""

    @app.get(f"{API}/status", summary="mode, arming, vehicle link, service health, dropped bad messages")
    def status() -> dict[str, Any]:
        plane.observe()
        tele, age = plane.backend.telemetry()
        alive = plane.backend.alive()
        dropped = plane.backend.dropped()
        return {
            "mode": plane.modes.state.model_dump(mode="json"),
            "armed": bool(tele.armed) if tele is not None and age <= plane.telemetry_stale_s else False,
            "vehicle_link": plane.link_state(),
            "telemetry_age_s": None if tele is None else round(age, 3),
            "telemetry": None if tele is None else tele.model_dump(mode="json"),
            "services": alive,
            "dropped": dropped,
            "dropped_total": sum(dropped.values()),
        }

    @app.get(f"{API}/mode", response_model=ModeState, summary="the current operating mode")
    def get_mode() -> ModeState:
        plane.observe()
        return plane.modes.state

    @app.put(f"{API}/mode", response_model=ModeState, dependencies=[Depends(require_token)],
             summary="request a mode: pilot, hybrid (depth + heading held) or autonomous (target any, or "
                     "gaze: the pilot's gaze selection only); clears a goto's waypoint",
             responses={409: {"description": "transition not allowed now (no link, not armed, a required "
                                             "service such as gaze_tasking for target gaze not running); "
                                             "detail says why"}})
    def put_mode(request: ModeRequest) -> ModeState:
        try:
            state = plane.modes.request(request, plane.vehicle_readiness(), plane.alive_names(), plane.degraded())
        except TransitionRefused as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from exc
        plane.backend.publish_mode(state)
        return state


def _vehicle_call(plane: ControlPlane, request: VehicleRequest) -> VehicleReply:
    """A request to the gateway: 503/504 when it is not there or silent, 409 when the vehicle refuses."""
    try:
        reply = plane.backend.vehicle_request(request)
    except VehicleUnavailable as exc:
        raise HTTPException(status_code=504 if exc.timeout else 503, detail=str(exc)) from exc
    if not reply.ok:
        raise HTTPException(status_code=409, detail=f"vehicle refused {request.action}: {reply.result}"
                            + (f" ({reply.message})" if reply.message else ""))
    return reply


def _add_vehicle_routes(app: FastAPI, plane: ControlPlane, require_token) -> None:
    """POST /arm and /disarm."""

    @app.post(f"{API}/arm", response_model=VehicleReply, dependencies=[Depends(require_token)],
              summary="arm the vehicle's thrusters")
    def arm() -> VehicleReply:
        return _vehicle_call(plane, VehicleRequest(action="arm"))

    @app.post(f"{API}/disarm", response_model=VehicleReply, dependencies=[Depends(require_token)],
              summary="disarm the vehicle; always returns control to the pilot")
    def disarm() -> VehicleReply:
        state = plane.modes.request(ModeRequest(mode="pilot"), plane.vehicle_readiness(), plane.alive_names())
        plane.backend.publish_mode(state)
        return _vehicle_call(plane, VehicleRequest(action="disarm"))


def _publish_pilot(plane: ControlPlane, command: PilotInput) -> None:
    plane.backend.publish_pilot(Command(**command.model_dump(), source=CommandSource.pilot))


async def _authenticate_ws(ws: WebSocket, plane: ControlPlane) -> bool:
    """The Authorization header, or a first text message {"token": "..."}; an unauthenticated
    socket is told why and closed (4401)."""
    header = ws.headers.get("authorization", "")
    if header.lower().startswith("bearer ") and token_matches(plane.token, header[7:].strip()):
        return True
    first = await asyncio.wait_for(ws.receive_text(), timeout=5.0)
    try:
        authed = token_matches(plane.token, json.loads(first).get("token"))
    except (ValueError, AttributeError):
        authed = False
    if not authed:
        await ws.send_json({"error": "unauthorized: send {\"token\": ...} first"})
        await ws.close(code=4401)
        return False
    await ws.send_json({"ok": True, "authenticated": True})
    return True


def _add_pilot_routes(app: FastAPI, plane: ControlPlane, require_token) -> None:
    """PUT /pilot (one command) and the /pilot/ws stream."""

    @app.put(f"{API}/pilot", dependencies=[Depends(require_token)], summary="one pilot command")
    def put_pilot(command: PilotInput) -> dict[str, Any]:
        _publish_pilot(plane, command)
        return {"ok": True}

    @app.websocket(f"{API}/pilot/ws")
    async def pilot_ws(ws: WebSocket) -> None:
        """A stream of pilot commands (a gamepad page). Authenticate with the
        Authorization header, or with a first text message {"token": "..."} (browsers
        cannot set headers on a WebSocket; a token in the URL would end up in logs)."""
        await ws.accept()
        try:
            if not await _authenticate_ws(ws, plane):
                return
            while True:
                text = await ws.receive_text()
                try:
                    command = PilotInput.model_validate_json(text)
                except ValidationError as exc:
                    plane.backend.count_drop("api/pilot/ws", str(exc.errors()[0]["msg"]))
                    await ws.send_json({"error": exc.errors(include_url=False, include_input=False)[0]})
                    continue
                _publish_pilot(plane, command)
        except (WebSocketDisconnect, asyncio.TimeoutError):
            return


def _add_telemetry_stream(app: FastAPI, plane: ControlPlane) -> None:
    @app.websocket(f"{API}/telemetry")
    async def telemetry_ws(ws: WebSocket) -> None:
        """Telemetry as it arrives (at most 50 Hz), JSON of the Telemetry model."""
        await ws.accept()
        last_seq = None
        try:
            while True:
                tele, _age = plane.backend.telemetry()
                if tele is not None and (tele.seq, tele.stamp_ns) != last_seq:
                    last_seq = (tele.seq, tele.stamp_ns)
                    await ws.send_text(tele.model_dump_json())
                await asyncio.sleep(0.02)
        except (WebSocketDisconnect, RuntimeError):
            return


def blueos_registration() -> dict[str, Any]:
    """What BlueOS's web interface reads at ``GET /register_service`` of a page it finds on
    a port (the Trepang BlueOS extension, docs/deploy.md): the sidebar entry of the console."""
    from importlib import metadata

    try:
        version = metadata.version("trepang")
    except metadata.PackageNotFoundError:
        version = "0.0.0"
    return {"name": "Trepang", "description": "Autonomous capture of sea cucumbers, urchins and scallops: "
            "modes, arming, the pilot's console", "icon": "mdi-fish", "company": "Trepang",
            "version": version, "new_page": False, "works_in_relative_paths": False, "webpage": "",
            "api": "/docs"}


def _add_blueos_registration(app: FastAPI) -> None:
    @app.get("/register_service", include_in_schema=False)
    def register_service() -> dict[str, Any]:
        return blueos_registration()


def _add_console(app: FastAPI) -> None:
    console = Path(__file__).with_name("console.html")

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> str:
        return console.read_text() if console.exists() else "<h1>Trepang</h1><a href='/docs'>API</a>"
