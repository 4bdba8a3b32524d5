"""The simulator service on a real Zenoh router: frames, truth, and MANUAL_CONTROL moving the vehicle."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402

import math
import time

from pymavlink import mavutil

from shared import topics
from shared.jpeg import decode_image
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until

mav = mavutil.mavlink


def body_velocity(truth) -> tuple[float, float]:
    vn, ve, _ = truth.velocity_mps
    yaw = truth.rpy_rad[2]
    return vn * math.cos(yaw) + ve * math.sin(yaw), -vn * math.sin(yaw) + ve * math.cos(yaw)


def test_service_publishes_frames_and_truth_and_obeys_mavlink(spawn, make_bus):
    port = free_port()
    bus = make_bus("test")
    frames, truths = [], []
    bus.subscribe(topics.CAMERA_FORWARD, lambda header, blob=None, *rest: frames.append((time.monotonic(), header, blob)))
    bus.subscribe(topics.SIM_TRUTH, lambda truth, *rest: truths.append(truth))
    proc = spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "3",
                  "--no-currents", "--speedup", "1"], name="simulator")
    wait_port("127.0.0.1", port, timeout=30)
    wait_until(lambda: len(frames) > 20, 20, message="camera frames")

    # 30 Hz of simulated time at speedup 1 (a little slack for a loaded 2-core machine)
    start = len(frames)
    time.sleep(2.0)
    rate = (len(frames) - start) / 2.0
    assert 25 <= rate <= 33, rate
    _, header, blob = frames[-1]
    assert header.width == 640 and header.height == 480 and header.encoding == "jpeg"
    image = decode_image(blob)
    assert image.shape == (480, 640, 3)
    with_seq = [t for t in truths if t.image_seq is not None]
    seqs = {h.seq for _, h, _ in frames}
    assert with_seq and all(t.image_seq in seqs for t in with_seq[-20:] if t.image_seq <= max(seqs))
    assert all(b.label in ("sea_cucumber", "sea_urchin", "scallop") for t in with_seq for b in t.boxes)

    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    assert conn.wait_heartbeat(timeout=5)
    conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    conn.mav.set_mode_send(1, 1, 2)   # ALT_HOLD
    time.sleep(0.5)

    def drive(x=0, y=0, z=500, r=0, seconds=2.0):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            conn.mav.manual_control_send(1, x, y, z, r, 0)
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            time.sleep(0.05)
        return truths[-1]

    t = drive(x=1000)
    assert body_velocity(t)[0] > 0.25, "x forward"
    drive(seconds=2.0)
    t = drive(y=1000)
    assert body_velocity(t)[1] > 0.15, "y right"
    drive(seconds=1.5)
    depth = truths[-1].position_m[2]
    t = drive(z=0, seconds=1.5)
    assert t.position_m[2] > depth + 0.2 and t.velocity_mps[2] > 0.2, "z < 500 dives"
    t = drive(z=1000, seconds=2.0)
    assert t.velocity_mps[2] < -0.2, "z > 500 climbs"
    yaw = truths[-1].rpy_rad[2]
    t = drive(r=600, seconds=1.0)
    assert 0.3 < (t.rpy_rad[2] - yaw) % (2 * math.pi) < math.pi, "r > 0 turns clockwise"
    conn.close()
    assert proc.poll() is None


def test_pump_over_an_organism_publishes_one_capture_event(spawn, make_bus):
    port = free_port()
    bus = make_bus("test")
    captures = []
    bus.subscribe(topics.CAPTURE, lambda event, *rest: captures.append(event))
    truths = []
    bus.subscribe(topics.SIM_TRUTH, lambda truth, *rest: truths.append(truth))
    spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "3", "--no-currents",
           "--no-camera", "--start-near", "over", "--start-altitude", "0.6", "--speedup", "2"], name="simulator")
    wait_port("127.0.0.1", port, timeout=30)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    assert conn.wait_heartbeat(timeout=5)
    wait_until(lambda: truths, 10, message="truth")
    remaining = truths[-1].remaining
    conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    conn.mav.set_mode_send(1, 1, 2)
    end = time.monotonic() + 2.0          # descend onto the seabed with the pump off: nothing captured
    while time.monotonic() < end:
        conn.mav.manual_control_send(1, 0, 0, 200, 0, 0)
        time.sleep(0.05)
    assert captures == []
    conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_SERVO, 0, 9, 1900, 0, 0, 0, 0, 0)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        conn.mav.manual_control_send(1, 0, 0, 300, 0, 0)
        time.sleep(0.05)
    wait_until(lambda: captures, 5, message="a capture event")
    time.sleep(0.5)
    assert len({c.object_id for c in captures}) == len(captures) >= 1
    assert captures[0].by == "simulator" and captures[0].label in ("sea_cucumber", "sea_urchin", "scallop")
    wait_until(lambda: truths[-1].remaining == remaining - len(captures), 5, message="remaining to drop")
    conn.close()
