"""The servo service with target "gaze" on the real bus: a published GazeSelection makes the
selected box the servo's target, though a nearer, stronger organism is in view."""

from __future__ import annotations

import time

from shared import schemas as s, topics as t
from tests.helpers import wait_until


def square(u, v, size, label, score):
    return s.BoundingBox(x_min=u - size / 2, y_min=v - size / 2, x_max=u + size / 2, y_max=v + size / 2,
                         label=label, score=score)


SELECTED = square(420, 220, 30, "scallop", 0.6)
OTHER = square(320, 330, 60, "sea_cucumber", 0.95)    # nearer, stronger, central: what target "any" takes


def test_a_gaze_selection_is_the_servos_target(spawn, make_bus, vehicle):
    proc = spawn(["services.fuzzy_servo.service"], name="fuzzy_servo")
    bus = make_bus("tester")
    wait_until(lambda: bus.alive("fuzzy_servo"), 20, message="fuzzy_servo health token")
    states = []
    bus.subscribe(t.SERVO_STATE, lambda st: states.append((time.monotonic(), st)))
    mode_pub, tele_pub = bus.publisher(t.MODE), bus.publisher(t.TELEMETRY)
    det_pub, gaze_pub = bus.publisher(t.DETECTIONS), bus.publisher(t.GAZE_SELECTION)
    tele = s.Telemetry(link=s.LinkState.up, armed=True, depth_m=5.0, heading_deg=90.0, roll_rad=0.0, pitch_rad=0.0)
    seq = 0

    def feed(duration, select: bool, target="gaze"):
        nonlocal seq
        end = time.monotonic() + duration
        while time.monotonic() < end:
            stamp = s.now_ns()
            mode_pub.put(s.ModeState(mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy, target=target))
            tele_pub.put(tele.model_copy())
            det_pub.put(s.Detections(image_seq=seq, image_stamp_ns=stamp, width=640, height=480,
                                     boxes=[OTHER, SELECTED]))
            gaze_pub.put(s.GazeSelection(state="selected", track_id=3, label="scallop", box=SELECTED, image_seq=seq,
                                         image_stamp_ns=stamp, width=640, height=480, range_m=1.2, via="crop")
                         if select else s.GazeSelection(state="none", reason="nothing selected"))
            seq += 1
            time.sleep(0.1)

    t0 = time.monotonic()
    feed(1.5, select=False)
    waiting = [st for ts, st in states if ts >= t0 + 0.5]
    assert waiting and all(st.phase == "search" and st.target is None for st in waiting)
    assert "waiting for the pilot's gaze selection" in waiting[-1].reason

    t1 = time.monotonic()
    feed(1.5, select=True)
    state = [st for ts, st in states if ts >= t1][-1]
    assert state.phase == "approach" and state.target is not None
    assert state.target.label == "scallop"
    assert (state.target.x_min, state.target.y_min, state.target.x_max, state.target.y_max) == (
        SELECTED.x_min, SELECTED.y_min, SELECTED.x_max, SELECTED.y_max)
    assert state.reason == "gaze selection acquired (track 3)"

    # target "any" again, from a new search: the nearer, stronger one, as before the selection
    t2 = time.monotonic()
    feed(0.5, select=True, target="any")
    mode_pub.put(s.ModeState(mode=s.OperatingMode.pilot))
    time.sleep(0.3)
    feed(1.5, select=True, target="any")
    state = [st for ts, st in states if ts >= t2][-1]
    assert state.phase == "approach" and state.target.label == "sea_cucumber"
    assert proc.poll() is None
