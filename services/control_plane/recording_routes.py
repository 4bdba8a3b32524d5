"""Control-plane routes for recording: ``POST /api/v1/recording/start``, ``/stop``, ``GET /api/v1/recording``.

The control plane calls :func:`add_routes` from its ``extra_routes``; the routes
talk to the recorder service over the bus (the ``recorder/control`` query, with
the :class:`~shared.schemas.RecorderRequest` / ``RecorderReply`` schemas), so the
control plane holds no recording state of its own and imports nothing of the
recorder's.

Status codes: 200 with a :class:`~shared.schemas.RecorderReply`; 401 without the
bearer token on start/stop; 409 when the recorder refuses (already recording, a
file it cannot write, a bad name; ``detail`` says which); 422 for a bad body;
503 when no recorder service is running; 504 when it does not answer in time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import Depends, FastAPI, HTTPException
from pydantic import BaseModel, ConfigDict, Field

from shared import topics
from shared.bus import BusError
from shared.schemas import RecorderReply, RecorderRequest

API = "/api/v1"
NOT_RUNNING = ("the recorder service is not running: start it (`trepang up`, or `trepang run recorder`) "
               "and retry")


class RecordingStart(BaseModel):
    """Body of ``POST /api/v1/recording/start`` (every field optional)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str | None = Field(default=None, min_length=1, max_length=200,
                             description="file name in the recorder's directory; default: vehicle and UTC time")
    topics: list[str] = Field(default_factory=list, max_length=64,
                              description="key-expression filters, e.g. camera/**, gaze/*; empty = all topics")
    duration_s: float | None = Field(default=None, gt=0.0, le=7 * 86400.0, description="stop after this long")


def add_routes(app: FastAPI, require_token: Any, bus: Any, present: Callable[[str], bool],
               timeout_s: float = 5.0) -> None:
    """``present(service)``: whether a service's liveliness token is there, from the control
    plane's liveliness subscription (a liveliness query has a deadline, and on a loaded host it
    ended before the recorder's token answered: a running recorder read as not running)."""
    def ask(request: RecorderRequest) -> RecorderReply:
        if not present("recorder"):
            raise HTTPException(status_code=503, detail=NOT_RUNNING)
        try:
            return bus.request(topics.RECORDER_CONTROL, request, timeout_s=timeout_s)
        except BusError as exc:
            if "no reply" in str(exc):
                raise HTTPException(status_code=504, detail=f"the recorder did not answer: {exc}") from exc
            raise HTTPException(status_code=502, detail=f"the recorder failed: {exc}") from exc

    def refused(reply: RecorderReply) -> RecorderReply:
        if not reply.ok:
            raise HTTPException(status_code=409, detail=reply.message)
        return reply

    @app.get(f"{API}/recording", response_model=RecorderReply, tags=["recording"],
             summary="recording state: active, file(s), messages, bytes, error",
             responses={503: {"description": "no recorder service is running"}})
    def recording_status() -> RecorderReply:
        return ask(RecorderRequest(action="status"))

    @app.post(f"{API}/recording/start", response_model=RecorderReply, dependencies=[Depends(require_token)],
              tags=["recording"], summary="start recording the bus to an MCAP file",
              responses={409: {"description": "refused: already recording, or the file cannot be written"},
                         503: {"description": "no recorder service is running"}})
    def recording_start(body: RecordingStart | None = None) -> RecorderReply:
        body = body or RecordingStart()
        return refused(ask(RecorderRequest(action="start", name=body.name, topics=body.topics,
                                           duration_s=body.duration_s)))

    @app.post(f"{API}/recording/stop", response_model=RecorderReply, dependencies=[Depends(require_token)],
              tags=["recording"], summary="stop the recording (the file is closed and complete)",
              responses={503: {"description": "no recorder service is running"}})
    def recording_stop() -> RecorderReply:
        return refused(ask(RecorderRequest(action="stop")))
