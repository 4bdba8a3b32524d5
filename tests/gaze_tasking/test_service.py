"""Gaze tasking on the bus: the simulator's picture, the simulated operator's gaze, the shipped
detector answering crops and gaze tasking, all real processes over a real Zenoh router."""

from __future__ import annotations

import time

from shared import topics
from shared.launcher import free_port
from shared.schemas import SelectedTarget, TaskingRequest
from tests.helpers import wait_port, wait_until


def _overlap(a, b) -> bool:
    return min(a.x_max, b.x_max) > max(a.x_min, b.x_min) and min(a.y_max, b.y_max) > max(a.y_min, b.y_min)


def _start_scene(spawn, seed=0):
    """The simulator facing an organism, its gateway (the telemetry: attitude, DVL) and the operator."""
    port = free_port()
    spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", str(seed),
           "--speedup", "1", "--start-near", "facing"], name="simulator")
    wait_port("127.0.0.1", port, timeout=30)
    spawn(["services.vehicle_gateway.service"], env={"TREPANG_VEHICLE_GATEWAY_CONNECTION": f"tcp:127.0.0.1:{port}"},
          name="gateway")
    spawn(["services.gaze_tracker.service", "--source", "sim", "--seed", "5"], name="gaze_tracker")


def test_the_organism_the_operator_looks_at_is_selected_with_its_range(spawn, make_bus):
    bus = make_bus("test")
    truths, selections, fixations = [], [], []
    bus.subscribe(topics.SIM_TRUTH, truths.append)
    bus.subscribe(topics.GAZE_SELECTION, selections.append)
    bus.subscribe(topics.GAZE_FIXATION, fixations.append)
    intent = bus.publisher(topics.GAZE_TARGET)
    _start_scene(spawn, seed=6)   # eight organisms in view, the biggest 30 x 11 px
    spawn(["services.detector.service"], name="detector")
    spawn(["services.gaze_tasking.service"], name="gaze_tasking")
    wait_until(lambda: truths and truths[-1].boxes and selections, 90, message="a picture with organisms, tasking up")
    # the biggest organism in the picture (the detector misses the few-pixel ones far away)
    chosen = max(truths[-1].boxes, key=lambda b: (b.x_max - b.x_min) * (b.y_max - b.y_min))

    def looked_at_selected() -> bool:
        box = next((b for b in truths[-1].boxes if b.object_id == chosen.object_id), chosen)
        intent.put(SelectedTarget(image_seq=truths[-1].image_seq or 0, box=box, reason="look at it"))
        new = [s for s in selections if s.state == "selected" and s.box is not None]
        return bool(new) and _overlap(new[-1].box, box)

    wait_until(looked_at_selected, 30, 0.1, message="the looked-at organism selected")
    sel = next(s for s in selections if s.state == "selected")
    assert sel.via in ("crop", "frame") and sel.track_id >= 1 and sel.label in ("sea_cucumber", "sea_urchin", "scallop")
    assert sel.range_m is not None and 0.3 < sel.range_m < 6.0, sel
    assert sel.range_ray_m is not None, "the simulator's DVL gives the seabed ray"
    onset = next(f for f in fixations if f.phase == "onset" and f.start_ns == sel.fixation_start_ns)
    assert 0 < sel.selected_stamp_ns - onset.start_ns < 2_000_000_000
    status = bus.request(topics.TASKING_CONTROL, TaskingRequest(action="status"), timeout_s=3)
    assert status.ok and status.selection.state in ("selected", "lost")
    released = bus.request(topics.TASKING_CONTROL, TaskingRequest(action="release"), timeout_s=3)
    assert released.selection.state == "none" and "pilot" in released.selection.reason


def test_without_a_detector_a_fixation_selects_nothing_and_says_why(spawn, make_bus):
    bus = make_bus("test")
    selections = []
    bus.subscribe(topics.GAZE_SELECTION, selections.append)
    _start_scene(spawn, seed=1)
    spawn(["services.gaze_tasking.service"], name="gaze_tasking")

    wait_until(lambda: selections, 30, message="gaze tasking up")

    def crop_unanswered() -> bool:
        reply = bus.request(topics.TASKING_CONTROL, TaskingRequest(action="status"), timeout_s=3)
        return "crop unanswered" in reply.message

    wait_until(crop_unanswered, 40, 0.5, message="a fixation's crop unanswered")
    time.sleep(1.0)
    assert all(s.state == "none" for s in selections), "never a selection without a detector"
    # garbage on its inputs is dropped and counted; the service keeps answering
    stats = bus.latest(topics.STATS, "gaze_tasking", "*")
    for topic in (topics.GAZE_FIXATION, topics.GAZE_SAMPLE, topics.DETECTIONS):
        bus.put_raw(topic.key(bus.vehicle), b"\x00garbage{")
    bus.put_raw(topics.GAZE_FIXATION.key(bus.vehicle), b'{"u": NaN, "v": 0.5, "start_ns": 1, "duration_ms": 1}')
    wait_until(lambda: stats.get() is not None and sum(stats.get().dropped.values()) >= 4, 10,
               message="the bad messages counted")
    assert bus.request(topics.TASKING_CONTROL, TaskingRequest(action="status"), timeout_s=3).ok
    # a fixation whose crop nobody answered may still point at the seabed: a waypoint candidate
    reply = bus.request(topics.TASKING_CONTROL, TaskingRequest(action="waypoint", max_age_s=600), timeout_s=3)
    assert reply.ok and reply.waypoint.altitude_source == "dvl" and reply.waypoint.waypoint.distance_m <= 5.0, reply
