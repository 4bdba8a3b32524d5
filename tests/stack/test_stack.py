"""Whole stack: commands go in through the control plane's API, the simulated vehicle
moves; failsafes measured at the MAVLink wire; link loss; override; bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import time

import pytest

from shared import topics
from tests.helpers import wait_until
from tests.stack.conftest import first_neutral_after

pytestmark = pytest.mark.slow

PERIOD = 1.0 / 25.0
# Margin for scheduling on a loaded 2-core machine, on top of timeout + one control period.
MARGIN_S = 0.06


def body_forward(stack, start, end) -> float:
    """Displacement along the vehicle's heading at the start (truth, metres)."""
    yaw = stack.truth.get().rpy_rad[2]
    dx, dy = end[0] - start[0], end[1] - start[1]
    return dx * math.cos(yaw) + dy * math.sin(yaw)


def drive(stack, seconds: float, **axes) -> float:
    """Send one pilot command every 100 ms for ``seconds``; returns when the last PUT returned.
    The times each PUT returned are kept in ``stack.put_times`` (a loaded machine can stall one)."""
    end = time.monotonic() + seconds
    stack.put_times = []
    while time.monotonic() < end:
        response = stack.pilot(**axes)
        assert response.status_code == 200, response.text
        returned = time.monotonic()
        stack.put_times.append(returned)
        time.sleep(0.1)
    return returned


def test_pilot_mode_moves_the_vehicle_and_silence_goes_neutral_within_the_timeout(fresh):
    s = fresh
    s.arm()
    start = s.truth.get().position_m
    t0 = time.monotonic()
    last_put = drive(s, 3.0, surge=0.6)
    wire = s.tap.sent("MANUAL_CONTROL", t0)
    longest_gap = max(b - a for a, b in zip(s.put_times, s.put_times[1:]))
    surges = {m.x for _, m in wire[5:]}
    if longest_gap <= 0.3:
        assert surges == {600}, "the pilot's surge reached the wire as x=600"
    else:
        # A PUT stalled longer than the source timeout on this loaded machine: the gateway was
        # right to send neutral in that gap, and only then.
        assert surges == {0, 600}, f"surge on the wire {surges} with a {longest_gap * 1000:.0f} ms gap"
    neutral_at = first_neutral_after(s.tap, last_put - 0.5)
    latency = neutral_at - last_put
    assert latency <= 0.3 + PERIOD + MARGIN_S, f"neutral {latency * 1000:.0f} ms after the last pilot command"
    assert latency >= 0.3 - 0.1 - 0.02, f"neutral too early: {latency * 1000:.0f} ms (the PUT took <= 100 ms)"
    moved = body_forward(s, start, s.truth.get().position_m)
    assert moved > 0.5, f"the vehicle moved {moved:.2f} m forward"
    # never an old command repeated: everything after the neutral one stays neutral
    time.sleep(0.5)
    after = s.tap.sent("MANUAL_CONTROL", neutral_at)
    assert after and all(m.x == 0 and m.z == 500 for _, m in after)
    # the output is a fixed 25 Hz
    window = s.tap.sent("MANUAL_CONTROL", t0 + 0.5)
    window = [t for t, _ in window if t <= t0 + 2.5]
    assert 47 <= len(window) <= 53, f"{len(window)} MANUAL_CONTROL in 2 s"
    print(f"\npilot silence -> neutral at the wire after {latency * 1000:.0f} ms")


def test_hybrid_holds_depth_and_heading_while_the_pilot_drives_and_turns(fresh):
    s = fresh
    s.arm()
    heading0 = s.tele().heading_deg
    assert s.mode("hybrid", depth_m=1.0, heading_deg=round(heading0, 1) % 360).status_code == 200
    wait_until(lambda: (s.pilot(), abs(s.tele().depth_m - 1.0) < 0.08)[1], 20, message="at 1.0 m")
    assert s.tele().ardusub_mode == "ALT_HOLD" and s.tele().depth_setpoint_m == 1.0
    start = s.truth.get().position_m
    depths, headings = [], []
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        s.pilot(surge=0.6, heave=1.0)  # the pilot's heave is ignored in hybrid: depth belongs to the hold
        depths.append(s.truth.get().position_m[2])
        headings.append(s.tele().heading_deg)
        time.sleep(0.1)
    assert max(abs(d - 1.0) for d in depths) < 0.2, f"depth stayed near 1.0 m: {min(depths):.2f}..{max(depths):.2f}"
    assert max(abs((h - heading0 + 180) % 360 - 180) for h in headings) < 5.0
    assert body_forward(s, start, s.truth.get().position_m) > 0.4
    # turn right on the yaw stick, let go: the new heading is held
    drive(s, 1.0, yaw=0.4)
    drive(s, 1.5)
    turned = s.tele().heading_deg
    assert 15 < (turned - heading0) % 360 < 120, f"turned from {heading0:.0f} to {turned:.0f}"
    drive(s, 1.5)
    assert abs((s.tele().heading_deg - turned + 180) % 360 - 180) < 4.0, "the new heading is held"
    assert abs(s.tele().heading_setpoint_deg - turned) < 6.0


def test_autonomous_controller_drives_and_killing_it_goes_neutral_and_suspends(fresh):
    s = fresh
    s.arm()
    controller = s.spawn_controller("--surge", "0.3")
    wait_until(lambda: {"fuzzy_servo", "detector"} <= {x["service"] for x in s.status()["services"]}, 15,
               message="controller alive")
    response = s.mode("autonomous", controller="fuzzy")
    assert response.status_code == 200, response.text
    t0 = time.monotonic()
    wait_until(lambda: any(m.x == 300 for _, m in s.tap.sent("MANUAL_CONTROL", t0)), 3,
               message="the controller's surge at the wire")
    time.sleep(0.3)
    killed = time.monotonic()
    os.kill(controller.pid, signal.SIGKILL)
    neutral_at = first_neutral_after(s.tap, killed - 0.1)
    latency = neutral_at - killed
    assert latency <= 0.3 + PERIOD + MARGIN_S, f"neutral {latency * 1000:.0f} ms after kill -9"
    wait_until(lambda: s.status()["mode"]["mode"] == "pilot", 4, message="autonomous suspended")
    reason = s.status()["mode"]["reason"]
    assert "silent" in reason or "stopped" in reason, reason
    assert all(m.x == 0 for _, m in s.tap.sent("MANUAL_CONTROL", neutral_at))
    print(f"\ncontroller kill -9 -> neutral at the wire after {latency * 1000:.0f} ms; mode: {reason}")


def test_pilot_override_in_autonomous_hands_control_back(fresh):
    s = fresh
    s.arm()
    s.spawn_controller("--surge", "0.3")
    wait_until(lambda: s.mode("autonomous", controller="fuzzy").status_code == 200, 15, interval=0.3,
               message="autonomous granted")
    t0 = time.monotonic()
    wait_until(lambda: any(m.x == 300 for _, m in s.tap.sent("MANUAL_CONTROL", t0)), 3)
    wait_until(lambda: s.tele().ardusub_mode == "ALT_HOLD", 2, message="ALT_HOLD in autonomous")
    assert s.pilot(sway=0.1).status_code == 200          # inside the dead-band: ignored
    time.sleep(0.2)
    assert s.tele().mode == "autonomous"
    pressed = time.monotonic()
    assert s.pilot(sway=-0.5).status_code == 200
    wire = wait_until(lambda: [t for t, m in s.tap.sent("MANUAL_CONTROL", pressed) if m.y == -500], 2,
                      message="the pilot's sway at the wire")
    assert wire[0] - pressed <= PERIOD + MARGIN_S + 0.1
    event = wait_until(lambda: [e for e in s.events if "pilot override" in e.reason], 2)[0]
    assert event.from_mode.value == "autonomous" and event.to_mode.value == "pilot"
    wait_until(lambda: s.status()["mode"]["mode"] == "pilot", 3, message="control plane follows")
    assert "pilot override" in s.status()["mode"]["reason"]
    wait_until(lambda: s.tele().ardusub_mode == "MANUAL", 2, message="ArduSub back in MANUAL for the pilot")


def test_link_cut_is_lost_within_3_5_s_and_reconnects_staying_in_pilot(fresh):
    s = fresh
    s.arm()
    assert s.mode("hybrid", depth_m=0.5).status_code == 200
    wait_until(lambda: s.tele().mode == "hybrid", 2)
    cut = time.monotonic()
    s.tap.cut()
    wait_until(lambda: s.tele().link.value == "lost", 5, interval=0.02, message="link lost")
    lost_after = time.monotonic() - cut
    assert lost_after <= 3.5, f"link lost after {lost_after:.2f} s"
    wait_until(lambda: s.tele().mode == "pilot", 1, message="hybrid suspended")
    assert s.tele().failsafe == "link_lost"
    status = s.status()
    assert status["vehicle_link"] == "lost" and status["mode"]["mode"] == "pilot"
    assert "link lost" in status["mode"]["reason"]
    s.tap.restore()
    restored = time.monotonic()
    wait_until(lambda: s.tele().link.value == "up", 8, message="link back")
    back_after = time.monotonic() - restored
    time.sleep(1.5)  # the control plane republishes its state meanwhile: still pilot
    assert s.tele().mode == "pilot" and s.status()["mode"]["mode"] == "pilot"
    assert s.tap.connections >= 2
    print(f"\nlink lost {lost_after:.2f} s after the cut; back {back_after:.2f} s after the cable returned")


def test_bad_input_is_counted_never_sent(fresh):
    s = fresh
    s.arm()
    before = s.gateway_detail()
    # garbage on the MAVLink link, and a second MANUAL_CONTROL source (another GCS on a router)
    assert s.tap.inject_to_gateway(b"\x00\xff garbage \xfd\x01\x02\x03" * 20)
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    other = mavlink2.MAVLink(None, srcSystem=254, srcComponent=1)
    # a broken frame header swallows what follows it (as on a real link); the stream resyncs
    time.sleep(0.3)
    # the tap relays the vehicle's bytes in TCP chunks that may end mid-frame, so an injected frame can
    # be spoilt by landing inside one; a second GCS sends continuously anyway
    for _ in range(5):
        s.tap.inject_to_gateway(bytes(mavlink2.MAVLink_manual_control_message(1, 800, 0, 500, 0, 0).pack(other)))
        time.sleep(0.1)
    warning = wait_until(lambda: [w for w in s.warnings if w.code == "second_control_source"], 3)[0]
    assert "system 254" in warning.message
    # NaN and out-of-range commands on the bus
    key = s.bus.key(topics.CMD_PILOT)
    t0 = time.monotonic()
    for payload in (b'{"surge": NaN}', b'{"surge": 5.0}', b'{"yaw": -1.5, "sway": 0.2}', b'not json',
                    b'{"surge": 1e999}'):
        s.bus.put_raw(key, payload)
    assert s.pilot(surge=2.0).status_code == 422
    nan = s.api.put("/api/v1/pilot", content=b'{"surge": NaN}', headers={"Content-Type": "application/json"})
    assert nan.status_code == 422
    wait_until(lambda: s.gateway_detail().get("dropped", {}).get(key, 0) >= 5, 4, message="drops counted")
    after = s.gateway_detail()
    assert after["bad_bytes"] > before.get("bad_bytes", 0)
    assert s.tele().link.value == "up" and s.tele().armed
    time.sleep(0.3)
    wire = s.tap.sent("MANUAL_CONTROL", t0)
    assert wire and all(m.x == 0 and m.y == 0 and m.r == 0 and m.z == 500 for _, m in wire)
    # a mode the vehicle refuses reaches the caller as a clear error
    from shared.schemas import VehicleRequest
    reply = s.bus.request(topics.VEHICLE_REQUEST, VehicleRequest(action="set_ardusub_mode", ardusub_mode="POSHOLD"))
    assert not reply.ok and reply.result == "MAV_RESULT_FAILED"
    reply = s.bus.request(topics.VEHICLE_REQUEST, VehicleRequest(action="set_ardusub_mode", ardusub_mode="WARP"))
    assert not reply.ok and "unknown ArduSub mode" in reply.message


def test_pump_follows_the_pilot_through_do_set_servo(fresh):
    s = fresh
    s.arm()
    t0 = time.monotonic()
    drive(s, 0.5, pump=True)
    servo = wait_until(lambda: [m for _, m in s.tap.sent("COMMAND_LONG", t0) if m.command == 183], 2)
    assert servo[0].param1 == 9 and servo[0].param2 == 1900
    wait_until(lambda: s.tele().pump_on, 2)
    time.sleep(0.5)  # silent pilot: the pump goes off with the rest
    off = [m for _, m in s.tap.sent("COMMAND_LONG", t0) if m.command == 183 and m.param2 == 1100]
    assert off, "pump off after the pilot went silent"
    json.dumps(s.gateway_detail())


def test_pilot_websocket_stream_drives_the_vehicle(fresh):
    from websockets.sync.client import connect

    s = fresh
    s.arm()
    url = str(s.api.base_url).replace("http://", "ws://").rstrip("/") + "/api/v1/pilot/ws"
    t0 = time.monotonic()
    with connect(url, additional_headers={"Authorization": s.api.headers["Authorization"]}) as ws:
        for _ in range(25):  # a gamepad page at 25 Hz
            ws.send(json.dumps({"surge": 0.4, "yaw": -0.25}))
            time.sleep(0.04)
        ws.send('{"surge": 3}')  # out of range: refused with a reason, never published
        assert "error" in json.loads(ws.recv(timeout=2))
    wire = [m for _, m in s.tap.sent("MANUAL_CONTROL", t0)]
    assert sum(1 for m in wire if (m.x, m.r) == (400, -250)) >= 15
    assert all(abs(m.x) <= 1000 and abs(m.r) <= 1000 for m in wire)
