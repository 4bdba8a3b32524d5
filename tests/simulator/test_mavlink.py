"""MAVLink conformance with pymavlink as the client, over real TCP and UDP sockets.

One simulator process (``--no-bus --no-camera``, speedup 1) serves the whole module;
every test opens its own connection and starts from disarmed MANUAL.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402  pymavlink reads it at import

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from shared.launcher import free_port
from tests.helpers import wait_port

REPO = Path(__file__).resolve().parents[2]
mav = mavutil.mavlink


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tcp_port, udp_port = free_port(), free_port()
    log = open(tmp_path_factory.mktemp("sim") / "sim.log", "w")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                             "--mavlink", f"tcp:127.0.0.1:{tcp_port}", "--mavlink", f"udp:127.0.0.1:{udp_port}",
                             "--seed", "2",
                             # the boot behaviours (CRITICAL, altitude 0 until the origin) have their own
                             # tests in test_ardusub_behaviours.py; here the vehicle has booted
                             "--boot-critical", "0", "--origin-delay", "0"], cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
    wait_port("127.0.0.1", tcp_port, timeout=20)
    yield {"tcp": tcp_port, "udp": udp_port, "proc": proc}
    assert proc.poll() is None, "the simulator must survive every test"
    proc.terminate()
    proc.wait(timeout=10)
    log.close()


def connect(port: int, system: int = 255):
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=system, source_component=190)
    assert conn.wait_heartbeat(timeout=5) is not None
    return conn


def wait_for(conn, kind: str, predicate=lambda m: True, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and predicate(msg):
            return msg
    raise AssertionError(f"no {kind} matching within {timeout} s")


def command(conn, cmd: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait_for(conn, "COMMAND_ACK", lambda m: m.command == cmd, 3.0)


def reset(conn) -> None:
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 19)


@pytest.fixture
def gcs(sim):
    conn = connect(sim["tcp"])
    reset(conn)
    yield conn
    conn.close()


def test_heartbeat_is_ardusub_submarine_disarmed_manual(sim):
    conn = connect(sim["tcp"])
    reset(conn)
    hb = wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert hb.type == mav.MAV_TYPE_SUBMARINE == 12
    assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA == 3
    assert hb.custom_mode == 19
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav.MAV_STATE_STANDBY
    assert hb.get_srcComponent() == 1
    assert hb.get_msgbuf()[0] == 0xFD, "MAVLink 2 framing"
    conn.close()


def test_arm_and_disarm_are_acknowledged_and_show_in_the_heartbeat(gcs):
    ack = command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and ack.target_system == 255
    wait_for(gcs, "HEARTBEAT", lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3)
    ack = command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    hb = wait_for(gcs, "HEARTBEAT", lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3)
    assert hb.system_status == mav.MAV_STATE_STANDBY


def test_mode_changes_by_set_mode_and_do_set_mode(gcs):
    gcs.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2)
    ack = wait_for(gcs, "COMMAND_ACK", lambda m: m.command == 11)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    wait_for(gcs, "HEARTBEAT", lambda m: m.custom_mode == 2, 3)
    ack = command(gcs, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    wait_for(gcs, "HEARTBEAT", lambda m: m.custom_mode == 0, 3)
    # AUTO needs a position estimate: refused, mode unchanged
    assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 3).result == mav.MAV_RESULT_FAILED
    assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 1, 55).result == mav.MAV_RESULT_FAILED
    assert wait_for(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1).custom_mode == 0


def test_unknown_commands_are_answered_unsupported(gcs):
    for cmd in (31000, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_DO_FENCE_ENABLE):
        assert command(gcs, cmd, 1).result == mav.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_int_send(1, 1, 0, 31001, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert wait_for(gcs, "COMMAND_ACK", lambda m: m.command == 31001).result == mav.MAV_RESULT_UNSUPPORTED


def test_stream_rates_match_ardusub_defaults_within_10_percent(gcs):
    expected = {"ATTITUDE": 10, "VFR_HUD": 10, "GLOBAL_POSITION_INT": 3, "SYS_STATUS": 2, "SCALED_PRESSURE": 2,
                "SCALED_PRESSURE2": 2, "SERVO_OUTPUT_RAW": 2, "RC_CHANNELS": 2, "HEARTBEAT": 1}
    wait_for(gcs, "ATTITUDE")
    counts = {k: 0 for k in expected}
    window = 5.0
    start = time.monotonic()
    while time.monotonic() - start < window:
        msg = gcs.recv_match(blocking=True, timeout=0.1)
        if msg is not None and msg.get_type() in counts and msg.get_srcSystem() == 1:
            counts[msg.get_type()] += 1
    for kind, rate in expected.items():
        measured = counts[kind] / window
        # +-10 % of the rate, or one message at the window's edges for the slow streams
        assert abs(measured - rate) <= max(0.1 * rate, 1.0 / window) + 1e-9, (kind, measured, rate)


def test_depth_in_vfr_hud_global_position_and_scaled_pressure2_agree(gcs):
    hud = wait_for(gcs, "VFR_HUD")
    pos = wait_for(gcs, "GLOBAL_POSITION_INT")
    press = wait_for(gcs, "SCALED_PRESSURE2")
    depth = -hud.alt
    assert 0.5 < depth < 8.0
    assert -pos.relative_alt / 1000.0 == pytest.approx(depth, abs=0.05)
    from_pressure = (press.press_abs * 100.0 - 101325.0) / (1025.0 * 9.81)
    assert from_pressure == pytest.approx(depth, abs=0.05)


def test_manual_control_is_obeyed_only_from_system_255(sim, gcs):
    command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    intruder = connect(sim["tcp"], system=200)
    for _ in range(10):
        intruder.mav.manual_control_send(1, 0, 0, 1000, 0, 0)
        time.sleep(0.05)
    rc = wait_for(gcs, "RC_CHANNELS")
    assert rc.chan3_raw == 1500, "MANUAL_CONTROL from a non-GCS system id is ignored"
    for _ in range(10):
        gcs.mav.manual_control_send(1, 0, 0, 1000, 0, 0)
        time.sleep(0.05)
    rc = wait_for(gcs, "RC_CHANNELS", lambda m: m.chan3_raw > 1500, 2)
    assert rc.chan3_raw == 1700, "full up with the 0.5 joystick gain"
    servo = wait_for(gcs, "SERVO_OUTPUT_RAW", lambda m: m.servo5_raw > 1600, 2)
    assert all(getattr(servo, f"servo{i}_raw") > 1600 for i in range(5, 9)), "vertical thrusters push up"
    intruder.close()


def test_pump_servo_and_motor_outputs_are_protected(gcs):
    ack = command(gcs, mav.MAV_CMD_DO_SET_SERVO, 9, 1900)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    wait_for(gcs, "SERVO_OUTPUT_RAW", lambda m: m.servo9_raw == 1900, 2)
    assert command(gcs, mav.MAV_CMD_DO_SET_SERVO, 3, 1900).result == mav.MAV_RESULT_FAILED
    assert command(gcs, mav.MAV_CMD_DO_SET_SERVO, 9, 5000).result == mav.MAV_RESULT_FAILED
    assert command(gcs, mav.MAV_CMD_DO_SET_SERVO, 9, 1100).result == mav.MAV_RESULT_ACCEPTED
    wait_for(gcs, "SERVO_OUTPUT_RAW", lambda m: m.servo9_raw == 1100, 2)


def test_bad_bytes_unknown_ids_and_out_of_range_axes_do_not_break_the_vehicle(sim, gcs):
    raw = socket.create_connection(("127.0.0.1", sim["tcp"]))
    raw.sendall(os.urandom(4000))
    # a MAVLink 2 frame with an unknown message id (40000) and a bogus CRC
    raw.sendall(bytes([0xFD, 4, 0, 0, 7, 255, 190, 0x40, 0x9C, 0x00, 1, 2, 3, 4, 0xAB, 0xCD]))
    raw.sendall(b"\xfe\x09" + os.urandom(50))
    raw.close()
    gcs.mav.manual_control_send(1, 30000, -30000, 5000, 32000, 0)    # out of range: clamped
    gcs.mav.manual_control_send(0, 0, 0, 500, 0, 0)                  # broadcast target: ignored
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    for _ in range(10):
        gcs.mav.manual_control_send(1, 2000, 0, 500, 0, 0)
        time.sleep(0.05)
    rc = wait_for(gcs, "RC_CHANNELS", lambda m: m.chan5_raw > 1500, 2)
    assert rc.chan5_raw == 1700, "x clamped to 1000 -> full forward at 0.5 gain"
    assert sim["proc"].poll() is None


def test_udp_endpoint_serves_a_peer(sim):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim['udp']}", source_system=255, source_component=190)
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1, 5)
    assert hb.type == 12
    assert command(conn, 31000).result == mav.MAV_RESULT_UNSUPPORTED
    conn.close()


def test_pilot_input_failsafe_then_gcs_failsafe_disarms(gcs):
    """FS_PILOT_TIMEOUT 3 s -> neutral; no heartbeat and no MANUAL_CONTROL for ~6 s -> disarmed."""
    command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    for _ in range(10):
        gcs.mav.manual_control_send(1, 800, 0, 500, 0, 0)
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.1)
    wait_for(gcs, "RC_CHANNELS", lambda m: m.chan5_raw > 1500, 2)
    last_input = time.monotonic()
    lost = None
    deadline = last_input + 6.0
    while time.monotonic() < deadline and lost is None:
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        end = time.monotonic() + 0.25
        while time.monotonic() < end:
            msg = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.05)
            if msg is not None and "Lost manual control" in msg.text:
                lost = time.monotonic() - last_input
                break
    assert lost is not None and 2.7 <= lost <= 3.6, lost
    rc = wait_for(gcs, "RC_CHANNELS")
    assert rc.chan5_raw == 1500, "neutral after the pilot-input failsafe"
    hb = wait_for(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, "heartbeats keep it armed"
    # now silence: neither heartbeat nor MANUAL_CONTROL
    gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    silent_since = time.monotonic()
    hb = wait_for(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1
                  and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 9)
    elapsed = time.monotonic() - silent_since
    assert 5.5 <= elapsed <= 7.3, elapsed


def test_speedup_runs_simulated_time_k_times_faster(tmp_path):
    port = free_port()
    log = open(tmp_path / "fast.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                             "--speedup", "4", "--mavlink", f"tcp:127.0.0.1:{port}"], cwd=REPO, stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        wait_port("127.0.0.1", port, timeout=20)
        conn = connect(port)
        first = wait_for(conn, "ATTITUDE")
        wall0 = time.monotonic()
        time.sleep(2.0)
        last = None
        while True:   # drain to the newest ATTITUDE
            msg = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.3)
            if msg is None:
                break
            last = msg
            if time.monotonic() - wall0 > 2.5:
                break
        wall = time.monotonic() - wall0
        ratio = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / wall
        assert 3.4 <= ratio <= 4.3, ratio
        conn.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()


def test_bad_endpoint_and_busy_port_fail_with_a_clear_message(sim):
    bad = subprocess.run([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                          "--mavlink", "serial:/dev/ttyS0"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "bad MAVLink endpoint" in bad.stderr
    busy = subprocess.run([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                           "--mavlink", f"tcp:127.0.0.1:{sim['tcp']}"], cwd=REPO, capture_output=True, text=True,
                          timeout=30)
    assert busy.returncode == 2 and "Address already in use" in busy.stderr
