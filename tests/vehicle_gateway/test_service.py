"""The gateway process with the control plane.

Against Trepang's simulator (real MAVLink over TCP) set to behave as ArduSub 4.7 does
after boot: a plain-text boot banner to the first client, MAV_STATE_CRITICAL for its
first seconds, altitude 0 until the estimator's origin, a failing pre-arm check, a
refused mode. A scripted MAVLink peer (tests/vehicle_gateway/peer.py) only for what no
vehicle would do on purpose: never acknowledge, go silent, and to see exactly which
stream rates the gateway asked for.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass

import httpx
import pytest

from shared import topics
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until
from tests.vehicle_gateway.peer import MavPeer

PREARM = "Compass not calibrated"
# the simulator's boot, in simulated seconds; it runs at SPEEDUP
SPEEDUP = 2.0
BOOT_CRITICAL_S = 6.0
ORIGIN_DELAY_S = 12.0


def api_client(port: int, token: str) -> httpx.Client:
    return httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"},
                        timeout=10.0)


def start_gateway_and_plane(spawn, connection: str, **extra_env) -> tuple[int, str]:
    port, token = free_port(), secrets.token_urlsafe(12)
    env = {"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": token,
           "TREPANG_VEHICLE_GATEWAY_MAVLINK": connection, **extra_env}
    spawn(["services.vehicle_gateway.service"], env=env, name="gateway")
    spawn(["services.control_plane.service"], env=env, name="control_plane")
    return port, token


# ---------------------------------------------------------------------- against the simulator

@dataclass
class Sim:
    api: httpx.Client
    telemetry: list
    stats: object
    mav_port: int

    def other_gcs(self):
        """A second ground station (QGroundControl, say) on the simulator's TCP port."""
        from pymavlink import mavutil  # MAVLink 2: tests.vehicle_gateway.peer set MAVLINK20 at import

        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.mav_port}", source_system=254, source_component=190)
        assert conn.wait_heartbeat(timeout=5) is not None
        return conn

    def tele(self):
        assert self.telemetry, "no telemetry"
        return self.telemetry[-1]


@pytest.fixture
def sim_args() -> list[str]:
    """Extra simulator flags; a test overrides it with @pytest.mark.parametrize("sim_args", ...)."""
    return []


@pytest.fixture
def sim(spawn, make_bus, sim_args):
    """Gateway and control plane first, then the simulator, so that the gateway is the
    simulator's first TCP client (it gets the boot banner) and sees its boot from the start.
    Yields a Sim: the control plane's API, the gateway's telemetry log and stats, the MAVLink port."""
    mav_port = free_port()
    bus = make_bus("gateway_test")
    telemetry: list = []
    bus.subscribe(topics.TELEMETRY, telemetry.append)
    stats = bus.latest(topics.STATS, "vehicle_gateway", "**")
    port, token = start_gateway_and_plane(spawn, f"tcp:127.0.0.1:{mav_port}")
    wait_port("127.0.0.1", port, timeout=20)
    wait_until(lambda: telemetry, 15, message="gateway telemetry (no link yet)")
    spawn(["services.simulator.service", "--no-bus", "--no-camera", "--no-currents", "--seed", "5",
           "--mavlink", f"tcp:127.0.0.1:{mav_port}", "--speedup", str(SPEEDUP),
           "--boot-critical", str(BOOT_CRITICAL_S), "--origin-delay", str(ORIGIN_DELAY_S), *sim_args],
          name="simulator")
    with api_client(port, token) as client:
        wait_until(lambda: client.get("/api/v1/status").json()["vehicle_link"] == "up", 20,
                   message="link up through the banner")
        yield Sim(client, telemetry, stats, mav_port)


def test_boot_banner_skipped_critical_reported_and_pressure_depth_until_the_origin(sim):
    client, telemetry, stats = sim.api, sim.telemetry, sim.stats
    wait_until(lambda: any(t.depth_source == "altitude" and t.depth_m for t in list(telemetry)),
               ORIGIN_DELAY_S / SPEEDUP + 8, message="depth from the altitude once the origin is set")
    up = [t for t in list(telemetry) if t.link.value == "up"]
    statuses = [t.system_status for t in up if t.system_status]  # the first "up" may precede the heartbeat's fields
    assert statuses[0] == "CRITICAL", statuses[:5]
    assert "STANDBY" in statuses and statuses.index("STANDBY") > statuses.index("CRITICAL")
    assert "CRITICAL" not in statuses[statuses.index("STANDBY"):], "CRITICAL only at boot"
    sources = [t.depth_source for t in up if t.depth_m is not None]
    assert sources[0] == "pressure" and "altitude" in sources
    first_altitude = sources.index("altitude")
    assert set(sources[:first_altitude]) == {"pressure"} and set(sources[first_altitude:]) == {"altitude"}
    # the vehicle floats up slowly (+2 N, disarmed): pressure depth and the later altitude agree
    by_pressure = [t.depth_m for t in up if t.depth_source == "pressure"]
    by_altitude = [t.depth_m for t in up if t.depth_source == "altitude"]
    assert by_pressure[-1] > 1.0, "a real depth from SCALED_PRESSURE2 while the altitude reads 0"
    # the banner's bytes were skipped and counted; the link never dropped because of them
    detail = wait_until(lambda: stats.get() and stats.get().detail, 5, message="gateway stats")
    assert detail["bad_bytes"] >= 60, detail
    assert all(t.link.value == "up" for t in telemetry[telemetry.index(up[0]):])
    real = [d for d in by_altitude if d != 0.0]
    assert real and abs(real[0] - by_pressure[-1]) < 0.1, (by_pressure[-1], real[:3])
    # The origin's announcement can arrive before the first non-zero altitude (as on ArduSub): the
    # pre-origin 0 m must never be published as the depth.
    assert len(by_altitude) == len(real), f"depth 0.0 m from the stale pre-origin altitude (pressure said {by_pressure[-1]:.2f} m)"


@pytest.mark.parametrize("sim_args", [["--prearm-failure", PREARM]])
def test_a_vehicle_that_refuses_arming_is_a_clear_409(sim):
    response = sim.api.post("/api/v1/arm")
    assert response.status_code == 409, response.text
    detail = response.json()["detail"]
    assert "MAV_RESULT_FAILED" in detail and f"PreArm: {PREARM}" in detail
    time.sleep(0.5)
    assert not sim.api.get("/api/v1/status").json()["armed"] and not sim.tele().armed
    # the operator turns the arming checks off from another ground station, as on a real ArduSub
    gcs = sim.other_gcs()
    try:
        gcs.mav.param_set_send(1, 1, b"ARMING_CHECK", 0.0, 9)
        assert gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == 0.0
    finally:
        gcs.close()
    assert sim.api.post("/api/v1/arm").status_code == 200
    wait_until(lambda: sim.api.get("/api/v1/status").json()["armed"], 3, message="armed in status")
    assert sim.api.post("/api/v1/disarm").status_code == 200


def test_gateway_follows_the_mode_into_ardusub_modes(sim):
    assert sim.api.post("/api/v1/arm").status_code == 200
    assert sim.api.put("/api/v1/mode", json={"mode": "hybrid", "depth_m": 1.5}).status_code == 200
    wait_until(lambda: sim.tele().ardusub_mode == "ALT_HOLD", 4, message="ALT_HOLD for hybrid, in the heartbeat")
    assert sim.api.put("/api/v1/mode", json={"mode": "pilot"}).status_code == 200
    wait_until(lambda: sim.tele().ardusub_mode == "MANUAL", 4, message="MANUAL for pilot")
    assert sim.api.post("/api/v1/disarm").status_code == 200


@pytest.mark.parametrize("sim_args", [["--refuse-mode", "ALT_HOLD"]])
def test_a_vehicle_that_refuses_the_hybrid_mode_ends_hybrid_with_the_reason(sim):
    assert sim.api.post("/api/v1/arm").status_code == 200
    assert sim.api.put("/api/v1/mode", json={"mode": "hybrid", "depth_m": 1.5}).status_code == 200
    status = wait_until(lambda: (lambda st: st if st["mode"]["mode"] == "pilot" and "refused" in
                                 st["mode"]["reason"] else None)(sim.api.get("/api/v1/status").json()), 8,
                        message="hybrid ended by the refusal")
    assert "ALT_HOLD" in status["mode"]["reason"] and "MAV_RESULT_FAILED" in status["mode"]["reason"]
    assert sim.tele().ardusub_mode == "MANUAL"
    assert sim.api.post("/api/v1/disarm").status_code == 200


# ---------------------------------------------------------------------- against the scripted peer

@pytest.fixture
def peer():
    p = MavPeer(heartbeat_hz=4.0)
    yield p
    p.close()


@pytest.fixture
def plane(spawn, peer):
    port, token = start_gateway_and_plane(spawn, peer.url, TREPANG_VEHICLE_GATEWAY_LINK_LOST_S="1.0")
    wait_port("127.0.0.1", port, timeout=20)
    with api_client(port, token) as client:
        wait_until(lambda: client.get("/api/v1/status").json()["vehicle_link"] == "up", 15,
                   message="link up")
        yield client


def test_no_ack_is_a_timeout_and_no_link_is_said_plainly(plane, peer):
    peer.ack_enabled = False
    response = plane.post("/api/v1/arm")
    assert response.status_code == 409 and "TIMEOUT" in response.json()["detail"]
    tries = [m for _, m in peer.messages("COMMAND_LONG") if m.command == 400]
    assert len(tries) == 3 and [m.confirmation for m in tries] == [0, 1, 2]
    peer.heartbeats.clear()
    wait_until(lambda: plane.get("/api/v1/status").json()["vehicle_link"] == "lost", 5, message="link lost")
    response = plane.post("/api/v1/arm")
    assert response.status_code == 409 and "NO_LINK" in response.json()["detail"]


def test_gateway_asks_for_its_telemetry_streams_when_the_link_comes_up(plane, peer):
    wait_until(lambda: len({int(m.param1) for _, m in peer.messages("COMMAND_LONG") if m.command == 511}) >= 6, 5)
    requests = {int(m.param1): m.param2 for _, m in peer.messages("COMMAND_LONG") if m.command == 511}
    assert requests[30] == 40_000           # ATTITUDE at 25 Hz: the vehicle clock's tick
    assert requests[2] == 1_000_000         # SYSTEM_TIME at 1 Hz: the vehicle clock's epoch
    assert requests[137] == 200_000         # SCALED_PRESSURE2 at 5 Hz


# ---------------------------------------------------------------------- source timeouts on the vehicle clock

class ScriptedVehicleClock:
    """The peer's boot clock: ``rate`` vehicle seconds per host second, sent as ATTITUDE.time_boot_ms
    every ``period_s`` of host time (rate 0: frozen)."""

    def __init__(self, peer: MavPeer, period_s: float = 0.004) -> None:
        import threading

        self.peer, self.period_s = peer, period_s
        self.base_s, self.base_host, self.rate = 10.0, time.monotonic(), 1.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._send, daemon=True)
        self._thread.start()

    def at(self, host: float) -> float:
        with self._lock:
            return self.base_s + self.rate * (host - self.base_host)

    def set_rate(self, rate: float) -> None:
        now = time.monotonic()
        base = self.at(now)
        with self._lock:
            self.base_s, self.base_host, self.rate = base, now, rate

    def _send(self) -> None:
        from tests.vehicle_gateway.peer import mavlink2

        while not self._stop.wait(self.period_s):
            boot_ms = int(self.at(time.monotonic()) * 1000)
            self.peer.send(mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


def _drive_then_fall_silent(bus, seconds: float) -> float:
    """Pilot surge 0.5 every 10 ms for ``seconds``; returns the host time of the last one."""
    from shared.schemas import Command

    pub = bus.publisher(topics.CMD_PILOT)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pub.put(Command(surge=0.5))
        last = time.monotonic()
        time.sleep(0.01)
    return last


def _first_neutral_after(peer: MavPeer, since: float, timeout: float = 3.0) -> float:
    def neutral():
        return [t for t, m in peer.messages("MANUAL_CONTROL") if t > since and m.x == 0 and m.z == 500]
    return wait_until(neutral, timeout, interval=0.01, message="a neutral MANUAL_CONTROL")[0]


def test_a_source_timeout_fires_after_300_ms_of_vehicle_time_and_a_frozen_clock_after_the_host_bound(
        spawn, make_bus, peer):
    bus = make_bus("tester")
    telemetry = bus.latest(topics.TELEMETRY)
    vclock = ScriptedVehicleClock(peer)
    try:
        spawn(["services.vehicle_gateway.service"], name="gateway",
              env={"TREPANG_VEHICLE_GATEWAY_MAVLINK": peer.url, "TREPANG_VEHICLE_GATEWAY_STREAM_RATES_HZ": "{}",
                   "TREPANG_VEHICLE_GATEWAY_HOST_TIMEOUT_S": "0.8", "TREPANG_SPEEDUP": "10"})
        wait_until(lambda: telemetry.get() is not None and telemetry.get().link.value == "up"
                   and telemetry.get().vehicle_time_s is not None, 20, message="link up with a vehicle clock")
        tele = telemetry.get()
        assert abs(tele.vehicle_time_s - vclock.at(time.monotonic())) < 1.0

        # The vehicle clock runs 10 times faster than the host's: 300 ms of it pass in 30 ms.
        vclock.set_rate(10.0)
        last = _drive_then_fall_silent(bus, 0.5)
        assert any(m.x == 500 for t, m in peer.messages("MANUAL_CONTROL") if t > last - 0.3), "surge on the wire"
        neutral = _first_neutral_after(peer, last)
        vehicle_elapsed = vclock.at(neutral) - vclock.at(last)
        # never before 300 ms of vehicle time (less one 40 ms tick of the clock's stamps) ...
        assert vehicle_elapsed >= 0.3 - 0.045, f"neutral after only {vehicle_elapsed * 1000:.0f} ms of vehicle time"
        # ... and long before 300 ms of host time, which a host-clock timeout would take
        assert neutral - last < 0.25, f"neutral {1000 * (neutral - last):.0f} ms (host) after the last command"

        # The vehicle clock freezes: on it the command never ages, and the host bound (0.8 s) ends it.
        vclock.set_rate(0.0)
        last = _drive_then_fall_silent(bus, 0.3)
        neutral = _first_neutral_after(peer, last)
        assert 0.8 - 0.05 <= neutral - last <= 0.8 + 0.4, f"neutral {neutral - last:.2f} s after the last command"
        surges = [t for t, m in peer.messages("MANUAL_CONTROL") if last < t < neutral and m.x == 500]
        assert surges and surges[-1] - last > 0.5, "the command stood past 300 ms of host time: vehicle time rules"
        print(f"\nvehicle clock x10: neutral after {vehicle_elapsed * 1000:.0f} ms of vehicle time; frozen: after "
              f"{neutral - last:.2f} s of host time (bound 0.8 s)")
    finally:
        vclock.close()
