"""Control-plane routes for the goto and the gaze selection: ``POST`` / ``DELETE /api/v1/goto``,
``GET`` / ``DELETE /api/v1/selection``.

Paper 001 (sec. V-C) turns a fixation on the seabed into a waypoint and has the robot go there;
gaze tasking (``services/gaze_tasking``) computes the candidate and answers the
``tasking/control`` query, the pilot confirms it here, and the vehicle gateway drives to it in
hybrid mode (``ModeState.waypoint``; the controller is in ``services/vehicle_gateway/waypoint.py``).
A goto with ``source`` api takes the place from the request instead (forward/right of the
vehicle now). The routes talk to a backend (``tasking_request``) and to the mode machine, so
they know nothing of Zenoh either.

Status codes:

* ``POST /goto``: 200 with the new :class:`~shared.schemas.ModeState`; 401 without the token;
  409 when the state does not allow it (no vehicle link, a disarmed vehicle, no heading or
  depth, no waypoint candidate, a NED candidate without a valid position estimate, gaze
  tasking not running; ``detail`` says what to do); 422 for a bad body (source api without
  forward_m or right_m among them); 503 when gaze tasking does not answer in time.
* ``DELETE /goto``: 200 with the ModeState (unchanged when there was no goto); 401.
* ``GET /selection``: 200 with the :class:`~shared.schemas.GazeSelection`; 503 when gaze
  tasking is not running or does not answer.
* ``DELETE /selection``: 200 with gaze tasking's :class:`~shared.schemas.TaskingReply`; 401;
  409 when it refuses; 503 as above.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import Depends, FastAPI, HTTPException

from services.control_plane.modes import HOW_TO_START, TransitionRefused
from shared.schemas import GazeSelection, GotoRequest, ModeState, Telemetry, TaskingReply, TaskingRequest, Waypoint

API = "/api/v1"
NOT_RUNNING = f"gaze tasking is not running: {HOW_TO_START['gaze_tasking']}"


class TaskingUnavailable(Exception):
    """Gaze tasking is not there (``timeout`` False) or did not answer in time (True)."""

    def __init__(self, message: str, timeout: bool = False) -> None:
        super().__init__(message)
        self.timeout = timeout


def api_waypoint(request: GotoRequest, telemetry: Telemetry) -> Waypoint:
    """The place ``forward_m``/``right_m`` from the vehicle now: in the position estimator's NED
    frame while the estimate is valid, else in the vehicle's body frame at its heading now (the
    gateway then dead-reckons). Raises :class:`TransitionRefused` without a heading."""
    heading = telemetry.heading_deg
    if heading is None:
        raise TransitionRefused("goto needs the vehicle's heading; its telemetry has none yet")
    forward, right = request.forward_m or 0.0, request.right_m or 0.0
    heading = heading % 360.0
    common = dict(set_stamp_ns=telemetry.stamp_ns, distance_m=round(math.hypot(forward, right), 3), source="api")
    position = telemetry.position
    if position is not None and position.valid:
        yaw = math.radians(heading)
        return Waypoint(frame="ned", north_m=position.north_m + forward * math.cos(yaw) - right * math.sin(yaw),
                        east_m=position.east_m + forward * math.sin(yaw) + right * math.cos(yaw),
                        heading_deg=heading, **common)
    return Waypoint(frame="body", north_m=forward, east_m=right, heading_deg=heading, **common)


def add_routes(app: FastAPI, plane: Any, require_token: Any) -> None:
    """``plane``: the API's :class:`~services.control_plane.api.ControlPlane` (its mode machine,
    the vehicle's readiness, the backend's ``telemetry`` and ``tasking_request``)."""

    def ask(request: TaskingRequest, not_running_status: int) -> TaskingReply:
        try:
            return plane.backend.tasking_request(request)
        except TaskingUnavailable as exc:
            status = 503 if exc.timeout else not_running_status
            raise HTTPException(status_code=status, detail=str(exc)) from exc

    def fresh_telemetry() -> Telemetry | None:
        tele, age = plane.backend.telemetry()
        return tele if tele is not None and age <= plane.telemetry_stale_s else None

    @app.post(f"{API}/goto", response_model=ModeState, dependencies=[Depends(require_token)], tags=["goto"],
              summary="drive to a place and hold there (hybrid mode): gaze tasking's newest waypoint candidate "
                      "(source gaze) or forward/right of the vehicle now (source api)",
              responses={401: {"description": "missing or wrong bearer token"},
                         409: {"description": "not possible now: no vehicle link, vehicle disarmed, no waypoint "
                                              "candidate (look at a spot on the seabed first), gaze tasking not "
                                              "running; detail says what to do"},
                         422: {"description": "bad body (a field out of range, unknown or missing: source api "
                                              "needs forward_m and/or right_m)"},
                         503: {"description": "gaze tasking did not answer in time"}})
    def goto(request: GotoRequest) -> ModeState:
        readiness = plane.vehicle_readiness()
        tele = fresh_telemetry()
        if not readiness.link_up or tele is None:
            raise HTTPException(status_code=409, detail="goto needs the vehicle link, which is down (is the "
                                                        "vehicle gateway running and the vehicle connected?)")
        try:
            if request.source == "api":
                if request.forward_m is None and request.right_m is None:
                    raise HTTPException(status_code=422, detail="a goto with source api needs forward_m and/or "
                                                                "right_m (metres ahead of and right of the vehicle)")
                waypoint = api_waypoint(request, tele)
                reason = f"goto {waypoint.distance_m:.1f} m (api, {waypoint.frame} frame)"
            else:
                reply = ask(TaskingRequest(action="waypoint"), 409)
                if not reply.ok or reply.waypoint is None:
                    raise TransitionRefused(reply.message or "gaze tasking has no waypoint: look at a spot on the "
                                                             "seabed first")
                waypoint = reply.waypoint.waypoint.model_copy(update={"source": "gaze"})
                position = tele.position
                if waypoint.frame == "ned" and (position is None or not position.valid):
                    raise TransitionRefused("the gaze waypoint is in the position estimator's frame, and the "
                                            "vehicle has no valid position estimate now: wait for it (a DVL's "
                                            "bottom lock) or look at the spot again")
                reason = f"goto {waypoint.distance_m:.1f} m (gaze, {waypoint.frame} frame)"
            state = plane.modes.goto(waypoint, readiness, reason)
        except TransitionRefused as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from exc
        plane.backend.publish_mode(state)
        return state

    @app.delete(f"{API}/goto", response_model=ModeState, dependencies=[Depends(require_token)], tags=["goto"],
                summary="cancel the goto: hybrid stays, holding the depth and the heading of now",
                responses={401: {"description": "missing or wrong bearer token"}})
    def cancel_goto() -> ModeState:
        state = plane.modes.cancel_goto(plane.vehicle_readiness())
        if state is None:
            return plane.modes.state
        plane.backend.publish_mode(state)
        return state

    @app.get(f"{API}/selection", response_model=GazeSelection, tags=["goto"],
             summary="the organism the pilot selected by looking (gaze tasking's selection)",
             responses={503: {"description": "gaze tasking is not running or did not answer in time"}})
    def selection() -> GazeSelection:
        reply = ask(TaskingRequest(action="status"), 503)
        return reply.selection if reply.selection is not None else GazeSelection(reason=reply.message)

    @app.delete(f"{API}/selection", response_model=TaskingReply, dependencies=[Depends(require_token)],
                tags=["goto"], summary="release the gaze selection (the controllers stop going for it)",
                responses={401: {"description": "missing or wrong bearer token"},
                           409: {"description": "gaze tasking refused; detail says why"},
                           503: {"description": "gaze tasking is not running or did not answer in time"}})
    def release() -> TaskingReply:
        reply = ask(TaskingRequest(action="release"), 503)
        if not reply.ok:
            raise HTTPException(status_code=409, detail=reply.message or "gaze tasking refused to release")
        return reply
