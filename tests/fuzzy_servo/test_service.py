"""The fuzzy servo service on the real bus: a real router, the real service process."""

from __future__ import annotations

import json
import time

import pytest

from services.fuzzy_servo.controller import ServoConfig
from shared import schemas as s, topics as t
from tests.helpers import wait_until


def boxes_at(u, v, size=30.0, label="sea_urchin"):
    return [s.BoundingBox(x_min=u - size / 2, y_min=v - size / 2, x_max=u + size / 2, y_max=v + size / 2,
                          label=label, score=0.9)]


class Recorder:
    def __init__(self):
        self.items = []

    def __call__(self, msg):
        self.items.append((time.monotonic(), msg))

    def since(self, t0):
        return [m for ts, m in self.items if ts >= t0]


@pytest.fixture
def servo(spawn, make_bus, vehicle):
    proc = spawn(["services.fuzzy_servo.service"], name="fuzzy_servo")
    bus = make_bus("tester")
    wait_until(lambda: bus.alive("fuzzy_servo"), 20, message="fuzzy_servo health token")
    return proc, bus


def test_commands_only_in_autonomous_fuzzy_and_neutral_when_detections_stop(servo):
    proc, bus = servo
    commands, states, stats = Recorder(), Recorder(), Recorder()
    bus.subscribe(t.CMD_SERVO, commands)
    bus.subscribe(t.SERVO_STATE, states)
    bus.subscribe(t.STATS, stats)
    mode_pub, tele_pub, det_pub = bus.publisher(t.MODE), bus.publisher(t.TELEMETRY), bus.publisher(t.DETECTIONS)
    tele = s.Telemetry(link=s.LinkState.up, armed=True, depth_m=5.0, heading_deg=90.0, roll_rad=0.0, pitch_rad=0.0)

    # Pilot mode: the servo publishes neutral, at 20 Hz or more.
    mode_pub.put(s.ModeState(mode=s.OperatingMode.pilot))
    time.sleep(0.3)
    t0 = time.monotonic()
    time.sleep(2.0)
    window = commands.since(t0)
    # 20 Hz nominal; a margin for a 2-core machine shared with other tests
    assert len(window) >= 2.0 * 15, f"only {len(window)} commands in 2 s"
    assert all(c.source is s.CommandSource.servo and c.is_neutral() and not c.pump for c in window)
    assert states.since(t0)[-1].phase == "idle"

    # Autonomous with the fuzzy controller: a target ahead-right is steered towards.
    def feed(duration, make_boxes, mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy):
        end = time.monotonic() + duration
        seq = 0
        while time.monotonic() < end:
            mode_pub.put(s.ModeState(mode=mode, controller=controller))
            tele_pub.put(tele.model_copy())
            boxes = make_boxes()
            if boxes is not None:
                det_pub.put(s.Detections(image_seq=seq, image_stamp_ns=s.now_ns(), width=640, height=480, boxes=boxes))
            seq += 1
            time.sleep(0.1)

    t1 = time.monotonic()
    feed(1.5, lambda: boxes_at(500, 200))
    steering = [c for c in commands.since(t1 + 0.5)]
    assert steering and all(c.yaw > 0.05 and c.surge > 0.05 for c in steering[-10:])
    state = states.since(t1)[-1]
    assert state.phase == "approach" and state.target is not None
    assert state.error_x_px > 100 and state.error_y_px < 0 and state.area
    # the state says why it is there, and the range cue (a console reads a stuck approach from it)
    assert state.reason == "target acquired" and 0 < state.range_m < 10

    # Detections stop: once the last one is older than detections_stale_s (0.6 s) the
    # command is neutral — never the old command — and after the lost timeout, search.
    t2 = time.monotonic()
    feed(2.5, lambda: None)
    timed = [(ts, c) for ts, c in commands.items if ts >= t2]
    neutral_at = next(ts for ts, c in timed if c.is_neutral())
    assert neutral_at - t2 < 1.0
    late = [c for ts, c in timed if ts > t2 + 1.0]
    assert late and not any(c.yaw == steering[-1].yaw and c.surge == steering[-1].surge for c in late)
    assert states.since(t2)[-1].phase == "search"
    assert states.since(t2)[-1].reason.startswith("target lost for")

    # Absurd boxes (valid on the wire, nonsense as boxes) and garbage bytes: ignored and counted.
    t3 = time.monotonic()
    absurd = [s.BoundingBox(x_min=400, y_min=300, x_max=100, y_max=50, label="scallop", score=0.9),
              s.BoundingBox(x_min=-9000, y_min=10, x_max=-8000, y_max=60, label="scallop", score=0.9)]
    feed(1.0, lambda: absurd)
    assert states.since(t3)[-1].phase == "search"
    for _ in range(5):
        bus.put_raw(bus.key(t.DETECTIONS), b"\x00garbage{not json")
    feed(1.0, lambda: None)
    assert states.since(t3)[-1].phase == "search"
    key = bus.key(t.DETECTIONS)
    wait_until(lambda: [st for st in stats.since(t3) if st.service == "fuzzy_servo" and st.dropped.get(key, 0) >= 25],
               5, message="dropped detections counted in the servo's stats")
    assert proc.poll() is None

    # Autonomous but with the policy controller, or back to pilot: neutral and idle.
    t4 = time.monotonic()
    feed(1.0, lambda: boxes_at(500, 200), controller=s.Controller.policy)
    assert all(c.is_neutral() for c in commands.since(t4 + 0.3))
    assert states.since(t4)[-1].phase == "idle"


def test_a_bad_rule_set_file_stops_the_service_with_a_clear_error(spawn, tmp_path):
    bad = tmp_path / "rules.json"
    bad.write_text(json.dumps({"version": 1, "inputs": [], "consequents": [[0.0]]}))
    proc = spawn(["services.fuzzy_servo.service"], env={"TREPANG_FUZZY_SERVO_RULES": str(bad)}, name="bad_rules")
    assert proc.wait(timeout=30) != 0
    assert "not a valid rule set" in proc.log_path.read_text()
    missing = spawn(["services.fuzzy_servo.service"], env={"TREPANG_FUZZY_SERVO_RULES": str(tmp_path / "no.json")},
                    name="missing_rules")
    assert missing.wait(timeout=30) != 0
    assert "does not exist" in missing.log_path.read_text()


def test_online_learning_saves_the_refined_rules(spawn, make_bus, service_env):
    from pathlib import Path

    from services.fuzzy_servo.rules import RuleSet

    proc = spawn(["services.fuzzy_servo.service"], name="learning_servo",
                 env={"TREPANG_FUZZY_SERVO_LEARNING": "true", "TREPANG_FUZZY_SERVO_SAVE_LEARNED_S": "1.0",
                      "TREPANG_FUZZY_SERVO_EXPLORE": "0.3"})
    bus = make_bus("tester")
    wait_until(lambda: bus.alive("fuzzy_servo"), 20, message="fuzzy_servo health token")
    mode_pub, tele_pub, det_pub = bus.publisher(t.MODE), bus.publisher(t.TELEMETRY), bus.publisher(t.DETECTIONS)
    tele = s.Telemetry(link=s.LinkState.up, armed=True, depth_m=5.0, heading_deg=90.0, roll_rad=0.0, pitch_rad=0.0)
    learned = Path(service_env["TREPANG_STATE_DIR"]) / "fuzzy_servo" / "learned.json"
    end = time.monotonic() + 4.0
    seq = 0
    while time.monotonic() < end:
        mode_pub.put(s.ModeState(mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy))
        tele_pub.put(tele.model_copy())
        u = 500 - 10 * (seq % 20)  # the target moves: the image error changes, rewards are non-zero
        det_pub.put(s.Detections(image_seq=seq, image_stamp_ns=s.now_ns(), width=640, height=480,
                                 boxes=boxes_at(u, 200 + 3 * (seq % 20))))
        seq += 1
        time.sleep(0.1)
    wait_until(learned.exists, 5, message="learned rules saved")
    rules = RuleSet.load(learned)
    assert rules.name == "learned-online" and rules.provenance["updates"] > 10
    assert rules.build().n_rules == 25
    assert proc.poll() is None


SPEEDUP = 4.0   # the vehicle clock against the host's in the test below


def test_the_servo_runs_on_the_stamps_not_on_the_host_clock(servo):
    """Telemetry and images stamped on a vehicle clock that runs 4 times faster than the host's:
    detections go stale after 0.6 s of vehicle time (150 ms of host time, three of the servo's
    20 Hz ticks: at 10x it was about one tick, and whether a steering command fell between the
    last image and the stale limit was chance), which the commands' own stamps (vehicle time)
    show; then the clock freezes and the host backstop goes neutral."""
    proc, bus = servo
    commands = Recorder()
    bus.subscribe(t.CMD_SERVO, commands)
    mode_pub, tele_pub, det_pub = bus.publisher(t.MODE), bus.publisher(t.TELEMETRY), bus.publisher(t.DETECTIONS)
    tele = s.Telemetry(link=s.LinkState.up, armed=True, depth_m=5.0, heading_deg=90.0, roll_rad=0.0, pitch_rad=0.0)
    epoch, h0 = 1_700_000_000_000_000_000, time.monotonic()

    def vehicle_ns() -> int:
        return epoch + round((time.monotonic() - h0) * SPEEDUP * 1e9)

    def feed(duration, boxes=None, frozen_ns=None):
        end = time.monotonic() + duration
        seq = 0
        while time.monotonic() < end:
            stamp = frozen_ns or vehicle_ns()
            mode_pub.put(s.ModeState(mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy))
            tele_pub.put(tele.model_copy(update={"stamp_ns": stamp}))
            if boxes is not None:
                det_pub.put(s.Detections(image_seq=seq, image_stamp_ns=stamp, width=640, height=480, boxes=boxes))
                seq += 1
            time.sleep(0.01)

    feed(1.0, boxes_at(500, 200))
    last_image_ns = vehicle_ns()
    t1 = time.monotonic()
    feed(0.5)   # telemetry goes on, the images stop
    after = [(ts, c) for ts, c in commands.items if ts >= t1]
    neutral = [(ts, c) for ts, c in after if c.is_neutral()]
    assert neutral, "neutral once the images are stale"
    # (after the lost timeout, 1.2 s of vehicle time, the search moves again: only what came before counts)
    steering = [c for ts, c in after if ts < neutral[0][0]]
    assert steering and not any(c.is_neutral() for c in steering), "steered until then"
    # every command is stamped on the vehicle clock; the last steering one was computed from an
    # image at most 0.6 s (vehicle) old, the first neutral one from an image more than 0.6 s old
    assert all(epoch < c.stamp_ns <= vehicle_ns() for _, c in after)
    last_steer_age = (max(c.stamp_ns for c in steering) - last_image_ns) / 1e9
    first_neutral_age = (neutral[0][1].stamp_ns - last_image_ns) / 1e9
    # (neutral comes from the miss hold, 0.35 s of vehicle time without a fresh image, or at the
    # latest from the 0.6 s staleness: either way on the vehicle clock)
    hold = ServoConfig.miss_hold_s
    assert last_steer_age <= 0.6 + 0.15 and hold - 0.1 <= first_neutral_age <= 0.6 + 0.15, (
        last_steer_age, first_neutral_age)
    # on the host clock that was well under the 0.6 s a host-timed servo would have waited
    assert neutral[0][0] - t1 < 0.45, f"neutral {neutral[0][0] - t1:.2f} s (host) after the images stopped"

    # The vehicle clock freezes (stamps stop advancing) while images keep coming: after the
    # 1 s host backstop (clock_stale_s) the servo is neutral, never steering on a stopped clock.
    frozen = vehicle_ns()
    t2 = time.monotonic()
    feed(2.0, boxes_at(500, 200), frozen_ns=frozen)
    late = [c for ts, c in commands.items if ts >= t2 + 1.3]
    assert late and all(c.is_neutral() for c in late)
    assert proc.poll() is None
