"""The autonomous capture mission of `make demo`: through the control
plane's API, switch the armed vehicle to autonomous capture with the fuzzy
controller and count the capture events until ``min_captures`` organisms are
in, printing progress; then hand control back to the pilot.

The caller has the stack up (simulator, vehicle gateway, control plane,
detector, fuzzy servo) and a bus session on the vehicle. Everything goes
through the real parts: ``PUT /api/v1/mode`` with the bearer token, the
``capture/event`` stream, the servo's ``servo/state``, the telemetry. If the
gateway or the control plane drops the vehicle out of autonomous mode (a
failsafe, a pilot override), the reason is recorded and autonomous capture is
requested again, at most ``max_resumes`` times.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from shared import topics
from shared.api_client import call_api


def run_capture_mission(api_base_url: str, token: str, bus, timeout_s: float, min_captures: int = 3,
                        say: Callable[[str], None] | None = None, max_resumes: int = 5,
                        progress_every_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> dict:
    """Fly autonomous capture until ``min_captures`` capture events or ``timeout_s``.

    Returns a summary dict: ``success``, ``captured``, ``captures`` (label, object
    id, seconds into the mission), ``time_s``, ``failsafes`` (reasons the vehicle
    left autonomous mode), ``resumes``, ``phases`` (seconds per servo phase),
    ``error`` (why it stopped early, or None).

    ``clock`` (seconds) times the mission: its limit, the capture times and the phases.
    The demo and the stack tests pass the simulated clock (DESIGN.md "Clocks"), so a
    slow machine gets more wall time for the same simulated limit.
    """
    say = say or (lambda text: print(f"[capture] {text}", flush=True))
    started = clock()
    lock = threading.Lock()
    captures: list[dict] = []
    mode_changes: list[str] = []

    def on_capture(event) -> None:
        with lock:
            captures.append({"label": event.label, "object_id": event.object_id, "by": event.by,
                             "t_s": round(clock() - started, 1)})

    def on_event(event) -> None:
        with lock:
            mode_changes.append(f"{event.from_mode.value}->{event.to_mode.value}: {event.reason}")

    bus.subscribe(topics.CAPTURE, on_capture)
    bus.subscribe(topics.VEHICLE_EVENT, on_event)
    servo_state = bus.latest(topics.SERVO_STATE)
    mode_state = bus.latest(topics.MODE)
    telemetry = bus.latest(topics.TELEMETRY)
    result: dict[str, Any] = {"success": False, "captured": 0, "min_captures": min_captures, "captures": [],
                              "failsafes": [], "resumes": 0, "phases": {}, "error": None}

    def request_autonomous() -> tuple[bool, str]:
        deadline = time.monotonic() + 30.0  # services may still be starting (the detector loads a model)
        detail = ""
        while time.monotonic() < deadline:
            tele, age = telemetry.get_with_age()
            if tele is not None and age < 2.0 and not tele.armed:
                status, reply = call_api(api_base_url, token, "POST", "arm")
                if status != 200:
                    detail = f"arm -> {status}: {reply.get('detail', reply)}"
                    time.sleep(1.0)
                    continue
            status, reply = call_api(api_base_url, token, "PUT", "mode", {"mode": "autonomous", "controller": "fuzzy"})
            if status == 200:
                return True, "autonomous (fuzzy)"
            detail = f"PUT mode -> {status}: {reply.get('detail', reply)}"
            time.sleep(1.0)
        return False, detail

    ok, detail = request_autonomous()
    if not ok:
        result["error"] = f"could not enter autonomous capture: {detail}"
        say(result["error"])
        result["time_s"] = round(clock() - started, 1)
        return result
    say(f"mode {detail}; capturing {min_captures} organisms (limit {timeout_s:.0f} s)")
    last_progress = clock()
    last_tick = clock()
    seen_captures = 0
    phases: dict[str, float] = {}
    try:
        while True:
            now = clock()
            with lock:
                count = len(captures)
                new = captures[seen_captures:]
            for c in new:
                say(f"captured {c['label']} (object {c['object_id']}) at {c['t_s']:.1f} s — {count}/{min_captures}")
            seen_captures = count
            state = servo_state.fresh(1.0)
            if state is not None:
                phases[state.phase] = phases.get(state.phase, 0.0) + (now - last_tick)
            last_tick = now
            if count >= min_captures:
                result["success"] = True
                break
            if now - started > timeout_s:
                result["error"] = f"only {count} of {min_captures} captures in {timeout_s:.0f} s"
                break
            mode = mode_state.fresh(3.0)
            if mode is not None and (mode.mode.value != "autonomous" or mode.controller.value != "fuzzy"):
                reason = mode.reason or "mode changed"
                tele = telemetry.get()
                if tele is not None and tele.failsafe:
                    reason = f"{reason} (failsafe {tele.failsafe})"
                result["failsafes"].append(reason)
                say(f"left autonomous mode: {reason}")
                if result["resumes"] >= max_resumes:
                    result["error"] = f"left autonomous mode {result['resumes'] + 1} times; giving up"
                    break
                result["resumes"] += 1
                ok, detail = request_autonomous()
                if not ok:
                    result["error"] = f"could not resume autonomous capture: {detail}"
                    break
                say("resumed autonomous capture")
            if now - last_progress >= progress_every_s:
                last_progress = now
                tele = telemetry.get()
                where = f", depth {tele.depth_m:.2f} m, heading {tele.heading_deg:.0f} deg" \
                    if tele is not None and tele.depth_m is not None and tele.heading_deg is not None else ""
                phase = state.phase if state is not None else "no servo state"
                err = f", pixel error ({state.error_x_px:+.0f}, {state.error_y_px:+.0f})" \
                    if state is not None and state.error_x_px is not None else ""
                cues = ""
                if state is not None and state.seabed_depth_m is not None:
                    cues = f", seabed {state.seabed_depth_m:.2f} m"
                    if state.depth_error_m is not None:
                        cues += f", e_d {state.depth_error_m:+.2f} m"
                say(f"{now - started:5.1f} s: {count}/{min_captures} captured, servo {phase}{err}{where}{cues}")
            time.sleep(0.1)
    finally:
        status, reply = call_api(api_base_url, token, "PUT", "mode", {"mode": "pilot"})
        if status != 200:
            say(f"could not hand back to the pilot: {status} {reply}")
    with lock:
        result["captures"] = list(captures)
        result["captured"] = len(captures)
        result["mode_events"] = list(mode_changes)
    result["phases"] = {k: round(v, 1) for k, v in phases.items()}
    result["time_s"] = round(clock() - started, 1)
    say(f"{'done' if result['success'] else 'stopped'}: {result['captured']} captured in {result['time_s']:.0f} s"
        + (f"; {result['error']}" if result["error"] else ""))
    return result
