"""ArduSub 4.7 behaviours a ground station must cope with, over real TCP sockets with
pymavlink as the client: the boot banner, MAV_STATE_CRITICAL after boot, altitude 0
until the estimator's origin, a failing pre-arm check, a refused mode.

One simulator process (speedup 2, a failing pre-arm check, ALT_HOLD refused) is watched
from its first simulated second by the module fixture; a second one waits for a ground
station to give it its origin.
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

REPO = Path(__file__).resolve().parents[2]
mav = mavutil.mavlink
BOOT_CRITICAL_S = 4.0     # simulated
ORIGIN_DELAY_S = 8.0      # simulated
SPEEDUP = 2.0
PREARM = "Compass not calibrated"


def first_connection(port: int, timeout: float = 20.0) -> socket.socket:
    """Connect as soon as the port listens: this socket is the port's first client."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return socket.create_connection(("127.0.0.1", port), timeout=0.2)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def read_first_bytes(sock: socket.socket, at_least: int = 200, timeout: float = 5.0) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout
    sock.settimeout(0.2)
    while len(data) < at_least and time.monotonic() < deadline:
        try:
            chunk = sock.recv(4096)
        except socket.timeout:
            continue
        if not chunk:
            break
        data += chunk
    return data


def start_sim(tmp_path, port: int, *extra: str) -> subprocess.Popen:
    log = open(tmp_path / f"sim-{port}.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                             "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "4", *extra],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    proc.log_file = log  # type: ignore[attr-defined]
    return proc


def stop_sim(proc: subprocess.Popen) -> None:
    alive = proc.poll() is None
    proc.terminate()
    proc.wait(timeout=10)
    proc.log_file.close()  # type: ignore[attr-defined]
    assert alive, "the simulator must survive every test"


@pytest.fixture(scope="module")
def boot(tmp_path_factory):
    """The refusing vehicle, watched from boot until its origin is set (+2 s simulated)."""
    tmp = tmp_path_factory.mktemp("sim_behaviours")
    port = free_port()
    proc = start_sim(tmp, port, "--speedup", str(SPEEDUP), "--boot-critical", str(BOOT_CRITICAL_S),
                     "--origin-delay", str(ORIGIN_DELAY_S), "--prearm-failure", PREARM, "--refuse-mode", "ALT_HOLD")
    raw = first_connection(port)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    banner = read_first_bytes(raw)
    raw.close()
    # (sim time s of the latest time-stamped message, message) from boot to origin + 2 s
    log: list[tuple[float, object]] = []
    sim_t = 0.0
    deadline = time.monotonic() + (ORIGIN_DELAY_S + 2.0) / SPEEDUP + 15.0
    while sim_t < ORIGIN_DELAY_S + 2.0 and time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != 1:
            continue
        if msg.get_type() == "HEARTBEAT":
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        sim_t = getattr(msg, "time_boot_ms", sim_t * 1000.0) / 1000.0
        log.append((sim_t, msg))
    yield {"port": port, "banner": banner, "log": log, "conn": conn, "proc": proc}
    conn.close()
    stop_sim(proc)


def of(log, kind):
    return [(t, m) for t, m in log if m.get_type() == kind]


def wait_for(conn, kind: str, predicate=lambda m: True, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and predicate(msg):
            return msg
    raise AssertionError(f"no {kind} matching within {timeout} s")


def command(conn, cmd: int, *params: float, texts: list | None = None):
    """COMMAND_LONG; returns the ACK and collects the STATUSTEXTs that came with it into ``texts``."""
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.2)
        if msg is None:
            continue
        if msg.get_type() == "STATUSTEXT":
            if texts is not None:
                texts.append(msg.text)
        elif msg.command == cmd:
            return msg
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def test_first_tcp_client_gets_a_plain_text_banner_before_any_mavlink(boot):
    banner = boot["banner"]
    assert banner.startswith(b"Init ArduSub V4.7"), banner[:80]
    text_end = min(i for i in (banner.find(b"\xfd"), banner.find(b"\xfe"), len(banner)) if i >= 0)
    assert b"Init ArduSub" in banner[:text_end] and text_end > 30, "the banner comes before the first frame"
    # the pymavlink client connected second: it got MAVLink only, and it parsed (the banner did not break it)
    assert of(boot["log"], "HEARTBEAT")
    second = first_connection(boot["port"])
    try:
        data = read_first_bytes(second, at_least=20)
        assert data[:1] in (b"\xfd", b"\xfe") and b"Init ArduSub" not in data, data[:40]
    finally:
        second.close()


def test_heartbeat_is_critical_for_the_first_seconds_then_standby(boot):
    beats = of(boot["log"], "HEARTBEAT")
    early = [m.system_status for t, m in beats if t < BOOT_CRITICAL_S - 0.5]
    late = [m.system_status for t, m in beats if t > BOOT_CRITICAL_S + 0.5]
    assert early and set(early) == {mav.MAV_STATE_CRITICAL}, early
    assert late and set(late) == {mav.MAV_STATE_STANDBY}, late


def test_altitude_reads_zero_until_the_origin_is_set_while_pressure_gives_depth(boot):
    log = boot["log"]
    pressures = [m for t, m in of(log, "SCALED_PRESSURE2") if t < ORIGIN_DELAY_S - 0.5]
    assert pressures
    depth = (pressures[-1].press_abs * 100.0 - 101325.0) / (1025.0 * 9.81)
    assert depth > 1.0, "the vehicle starts well below the surface"
    before = [m for t, m in of(log, "GLOBAL_POSITION_INT") if t < ORIGIN_DELAY_S - 0.2]
    after = [m for t, m in of(log, "GLOBAL_POSITION_INT") if t > ORIGIN_DELAY_S + 0.2]
    assert before and all(m.relative_alt == 0 and m.alt == 0 for m in before)
    assert after and all(-m.relative_alt / 1000.0 == pytest.approx(depth, abs=0.3) for m in after)
    # VFR_HUD carries no time: its position in the stream relative to the origin announcement says
    kinds = [m.get_type() for _, m in log]
    announced = [i for i, (_, m) in enumerate(log) if m.get_type() == "STATUSTEXT" and m.text == "EKF3 IMU0 origin set"]
    assert len(announced) == 1, "origin set once"
    huds = [(i, m.alt) for i, (_, m) in enumerate(log) if m.get_type() == "VFR_HUD"]
    assert all(alt == 0.0 for i, alt in huds if i < announced[0])
    assert [alt for i, alt in huds if i > announced[0]] and all(
        alt == pytest.approx(-depth, abs=0.3) for i, alt in huds if i > announced[0])
    assert "GPS_GLOBAL_ORIGIN" in kinds[announced[0]:] and "HOME_POSITION" in kinds[announced[0]:]
    origin = next(m for _, m in log if m.get_type() == "GPS_GLOBAL_ORIGIN")
    assert origin.latitude != 0 and origin.longitude != 0


def test_a_failing_prearm_check_refuses_arming_until_arming_check_is_off(boot):
    conn = boot["conn"]
    texts: list[str] = []
    ack = command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, texts=texts)
    assert ack.result == mav.MAV_RESULT_FAILED
    assert f"PreArm: {PREARM}" in texts, texts
    assert ack.target_system == 255
    hb = wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    # ArduPilot's force-arm skips the checks
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == mav.MAV_RESULT_ACCEPTED
    wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mav.MAV_RESULT_ACCEPTED
    # ARMING_CHECK 0: the operator turned the checks off
    conn.mav.param_set_send(1, 1, b"ARMING_CHECK", 0.0, mav.MAV_PARAM_TYPE_REAL32)
    assert wait_for(conn, "PARAM_VALUE", lambda m: m.param_id == "ARMING_CHECK").param_value == 0.0
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mav.MAV_RESULT_ACCEPTED
    conn.mav.param_set_send(1, 1, b"ARMING_CHECK", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    assert wait_for(conn, "PARAM_VALUE", lambda m: m.param_id == "ARMING_CHECK").param_value == 1.0
    assert command(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_FAILED


def test_a_refused_mode_is_failed_with_a_statustext_and_the_mode_stays(boot):
    conn = boot["conn"]
    texts: list[str] = []
    ack = command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2, texts=texts)
    assert ack.result == mav.MAV_RESULT_FAILED
    assert any("ALT_HOLD" in t and "fail" in t.lower() for t in texts), texts
    # SET_MODE the same
    conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2)
    assert wait_for(conn, "COMMAND_ACK", lambda m: m.command == 11).result == mav.MAV_RESULT_FAILED
    assert wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1).custom_mode == 19
    # a mode it can do is still accepted
    assert command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0).result == \
        mav.MAV_RESULT_ACCEPTED
    assert wait_for(conn, "HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.custom_mode == 0)
    assert command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 19).result == \
        mav.MAV_RESULT_ACCEPTED


def test_without_a_delay_the_origin_waits_for_the_ground_station(tmp_path):
    port = free_port()
    proc = start_sim(tmp_path, port, "--speedup", "4", "--origin-delay", "-1", "--no-boot-banner")
    try:
        raw = first_connection(port)
        first = read_first_bytes(raw, at_least=20)
        raw.close()
        assert first[:1] in (b"\xfd", b"\xfe"), "--no-boot-banner: MAVLink from the first byte"
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
        wait_for(conn, "GLOBAL_POSITION_INT", lambda m: m.time_boot_ms > 10_000, timeout=10)
        assert wait_for(conn, "GLOBAL_POSITION_INT").relative_alt == 0, "still no origin after 10 s"
        ack = command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        assert ack.result == mav.MAV_RESULT_FAILED, "no origin to send yet"
        conn.mav.set_gps_global_origin_send(1, int(38.91 * 1e7), int(121.61 * 1e7), 0)
        origin = wait_for(conn, "GPS_GLOBAL_ORIGIN")
        assert origin.latitude == int(38.91 * 1e7)
        pos = wait_for(conn, "GLOBAL_POSITION_INT")
        # lat/lon: the new origin moved by the DVL's estimate (the vehicle starts within 1.5 m of it)
        assert pos.relative_alt < -500 and abs(pos.lat - int(38.91 * 1e7)) * 0.0111 < 3.0
        assert command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION).result == \
            mav.MAV_RESULT_ACCEPTED
        wait_for(conn, "HOME_POSITION")
        conn.close()
    finally:
        stop_sim(proc)


def test_refused_mode_settings_are_checked():
    from pydantic import ValidationError

    from services.simulator.service import SimulatorSettings

    assert SimulatorSettings(refuse_modes=["alt_hold"]).refuse_modes == ["ALT_HOLD"]
    with pytest.raises(ValidationError, match="not modes this vehicle flies"):
        SimulatorSettings(refuse_modes=["POSHOLD"])
