"""The DVL's position estimate and altitude over MAVLink, with pymavlink as the ground station.

Two simulator processes (``--no-bus --no-camera``, origin at boot): one with the DVL (the
default) and one with ``--no-dvl``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402  pymavlink reads it at import

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.launcher import free_port
from tests.helpers import wait_port
from tests.simulator.test_mavlink import command, connect, mav, wait_for

REPO = Path(__file__).resolve().parents[2]
ORIGIN = (38.90, 121.60)                 # LinkConfig.origin_lat_lon
M_PER_E7_DEG = 0.011131884502145034     # ArduPilot's LOCATION_SCALING_FACTOR


def start_sim(tmp_path_factory, *extra: str):
    port = free_port()
    log = open(tmp_path_factory.mktemp("sim") / "sim.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "services.simulator.service", "--no-bus", "--no-camera",
                             "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "3", "--no-boot-banner",
                             "--boot-critical", "0", "--origin-delay", "0", *extra],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    wait_port("127.0.0.1", port, timeout=20)
    return proc, port, log


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    started = {"dvl": start_sim(tmp_path_factory), "no_dvl": start_sim(tmp_path_factory, "--no-dvl")}
    yield {name: port for name, (_, port, _) in started.items()}
    for proc, _, log in started.values():
        assert proc.poll() is None, "the simulator must survive every test"
        proc.terminate()
        proc.wait(timeout=10)
        log.close()


def collect(conn, seconds: float) -> dict[str, list]:
    seen: dict[str, list] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None:
            seen.setdefault(msg.get_type(), []).append(msg)
    return seen


def periods_ms(messages) -> list[int]:
    """Intervals between consecutive messages on the vehicle's clock (time_boot_ms)."""
    return [b.time_boot_ms - a.time_boot_ms for a, b in zip(messages, messages[1:])]


def test_with_a_dvl_the_position_estimate_and_the_altitude_are_streamed(sims):
    conn = connect(sims["dvl"])
    try:
        seen = collect(conn, 2.0)
        local = seen.get("LOCAL_POSITION_NED", [])
        assert len(local) >= 3
        assert periods_ms(local)[-2:] == pytest.approx([333, 333], abs=11), "3 Hz of vehicle time by default"
        last = local[-1]
        assert abs(last.x) < 1.5 and abs(last.y) < 1.5, "near the cage centre, where the vehicle starts"
        pressure_depth = (seen["SCALED_PRESSURE2"][-1].press_diff * 100) / (1025 * 9.81)
        assert last.z == pytest.approx(pressure_depth, abs=0.05), "depth from the pressure sensor"
        assert all(math.isfinite(v) for v in (last.vx, last.vy, last.vz)) and last.time_boot_ms > 0
        # GLOBAL_POSITION_INT: the origin moved by the estimate (flat earth)
        gpi = seen["GLOBAL_POSITION_INT"][-1]
        near = min(local, key=lambda m: abs(m.time_boot_ms - gpi.time_boot_ms))
        assert (gpi.lat - ORIGIN[0] * 1e7) * M_PER_E7_DEG == pytest.approx(near.x, abs=0.05)
        assert (gpi.lon - ORIGIN[1] * 1e7) * M_PER_E7_DEG * math.cos(math.radians(ORIGIN[0])) == \
            pytest.approx(near.y, abs=0.05)
        # the altitude, forwarded as ArduSub forwards a down-facing rangefinder
        ranges = seen.get("DISTANCE_SENSOR", [])
        assert ranges and all(m.orientation == mav.MAV_SENSOR_ROTATION_PITCH_270 for m in ranges)
        d = ranges[-1]
        assert d.min_distance == 30 and d.max_distance == 5000 and 50 < d.current_distance < 400
        assert seen["RANGEFINDER"][-1].distance == pytest.approx(d.current_distance / 100, abs=0.1)
        # rates are set like the others'
        ack = command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        fast = collect(conn, 1.0).get("LOCAL_POSITION_NED", [])
        assert len(fast) >= 4 and periods_ms(fast)[-3:] == pytest.approx([100] * 3, abs=11), "10 Hz once asked"
        ack = command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_DISTANCE_SENSOR)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
    finally:
        conn.close()


def test_without_a_dvl_no_position_no_altitude_and_lat_lon_at_the_origin(sims):
    conn = connect(sims["no_dvl"])
    try:
        seen = collect(conn, 2.0)
        assert "GLOBAL_POSITION_INT" in seen and "ATTITUDE" in seen
        for kind in ("LOCAL_POSITION_NED", "DISTANCE_SENSOR", "RANGEFINDER"):
            assert kind not in seen, kind
        gpi = seen["GLOBAL_POSITION_INT"][-1]
        assert (gpi.lat, gpi.lon, gpi.vx, gpi.vy) == (round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), 0, 0)
        # asked for, it still has nothing to say
        ack = command(conn, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        assert ack.result == mav.MAV_RESULT_FAILED
        assert command(conn, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       100_000).result == mav.MAV_RESULT_ACCEPTED
        assert "LOCAL_POSITION_NED" not in collect(conn, 1.0)
        # position modes stay refused
        ack = command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 16)
        assert ack.result == mav.MAV_RESULT_FAILED
    finally:
        conn.close()


def test_position_modes_stay_refused_with_a_dvl(sims):
    conn = connect(sims["dvl"])
    try:
        ack = command(conn, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 16)   # POSHOLD
        assert ack.result == mav.MAV_RESULT_FAILED
        wait_for(conn, "HEARTBEAT", lambda m: m.custom_mode == 19)
    finally:
        conn.close()
