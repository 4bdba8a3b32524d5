"""The autopilot's position estimate and the altitude in the gateway's telemetry.

The rules alone (VehicleState, messages in, fields out, explicit clock), then the gateway
process against Trepang's simulator over TCP, with its DVL and with ``--no-dvl``.
"""

from __future__ import annotations

import math
import signal

import pytest

from shared import topics
from shared.launcher import free_port
from services.vehicle_gateway.vehicle_state import POSITION_DROP_S, POSITION_STALE_S, VehicleState
from tests.helpers import wait_until
from tests.vehicle_gateway.test_arbitration import _msg

SPEEDUP = 2.0


def _local(boot_ms: int, x=1.0, y=-2.0, z=3.0, vx=0.1, vy=0.0, vz=0.0, system: int = 1):
    return _msg("LOCAL_POSITION_NED", system=system, time_boot_ms=boot_ms, x=x, y=y, z=z, vx=vx, vy=vy, vz=vz)


def _distance(boot_ms: int, cm: int, orientation: int = 25):
    return _msg("DISTANCE_SENSOR", time_boot_ms=boot_ms, min_distance=30, max_distance=5000, current_distance=cm,
                type=1, id=0, orientation=orientation, covariance=255)


def _attitude(boot_ms: int):
    return _msg("ATTITUDE", time_boot_ms=boot_ms, roll=0, pitch=0, yaw=0, rollspeed=0, pitchspeed=0, yawspeed=0)


def _vehicle() -> VehicleState:
    v = VehicleState()
    v.update(_msg("HEARTBEAT", type=12, autopilot=3, base_mode=1, custom_mode=19, system_status=3,
                  mavlink_version=3), now=0.0)
    return v


# ---------------------------------------------------------------------- the rules

def test_no_position_and_no_altitude_until_the_vehicle_reports_them():
    v = _vehicle()
    v.update(_attitude(1000), now=1.0)
    assert v.position_estimate(1.0) is None and v.altitude_m(1.0) is None


def test_position_source_is_dvl_only_with_a_down_facing_rangefinder():
    v = _vehicle()
    assert v.update(_local(1000), now=10.0)
    p = v.position_estimate(10.0)
    assert (p.north_m, p.east_m, p.down_m, p.vn_mps) == (1.0, -2.0, 3.0, pytest.approx(0.1))
    assert p.source == "unknown" and p.valid and p.age_s == 0.0
    assert not v.update(_distance(1000, 150, orientation=0)), "a forward sensor is not the seabed"
    assert v.altitude_m(10.0) is None and v.position_estimate(10.0).source == "unknown"
    assert v.update(_distance(1000, 150), now=10.0)
    assert v.altitude_m(10.0) == pytest.approx(1.5) and v.position_estimate(10.0).source == "dvl"


def test_position_ages_on_the_vehicle_clock_and_on_a_silent_link():
    v = _vehicle()
    v.update(_local(1000), now=10.0)
    v.update(_distance(1000, 150), now=10.0)
    # the vehicle keeps talking (its clock runs on) but sends no position: vehicle time ages it,
    # however fast or slow the host receives it
    v.update(_attitude(1000 + int(POSITION_STALE_S * 1000) + 100), now=10.05)
    p = v.position_estimate(10.05)
    assert not p.valid and p.age_s == pytest.approx(POSITION_STALE_S + 0.1)
    assert v.altitude_m(10.05) is None
    v.update(_local(2200), now=10.1)
    assert v.position_estimate(10.1).valid
    # the link goes silent: host time ages what was last heard
    assert v.position_estimate(10.1 + POSITION_STALE_S + 0.1).valid is False
    assert v.position_estimate(10.1 + POSITION_DROP_S + 0.1) is None


def test_garbage_position_and_range_are_dropped_and_counted():
    v = _vehicle()
    v.update(_local(1000), now=1.0)
    for bad in (_local(1100, x=float("nan")), _local(1100, vz=float("inf")), _local(1100, y=5e6),
                _local(1100, vx=120.0)):
        assert not v.update(bad, now=1.1)
    assert v.bad_values == 4
    p = v.position_estimate(1.1)
    assert (p.north_m, p.east_m) == (1.0, -2.0), "the last good estimate stays"
    assert not v.update(_distance(1100, 10), now=1.1), "below the sensor's own minimum"
    assert not v.update(_msg("RANGEFINDER", distance=float("nan"), voltage=0.0), now=1.1)
    assert v.bad_values == 6 and v.altitude_m(1.1) is None
    assert v.update(_msg("RANGEFINDER", distance=2.25, voltage=0.0), now=1.2)
    assert v.altitude_m(1.2) == 2.25
    # another system's position is not this vehicle's
    assert not v.update(_local(1200, x=99.0, system=7), now=1.2)
    assert v.position_estimate(1.2).north_m == 1.0


def test_a_reboot_forgets_the_old_estimate():
    v = _vehicle()
    v.update(_local(60_000), now=1.0)
    v.update(_attitude(500), now=1.1)
    assert v.position_estimate(1.1) is None


# ---------------------------------------------------------------------- against the simulator

@pytest.fixture
def gateway(spawn, make_bus):
    """The gateway alone (no control plane: it needs none to read telemetry) and its telemetry log."""
    mav_port = free_port()
    bus = make_bus("position_test")
    telemetry: list = []
    bus.subscribe(topics.TELEMETRY, telemetry.append)
    spawn(["services.vehicle_gateway.service"], env={"TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mav_port}"},
          name="gateway")
    wait_until(lambda: telemetry, 20, message="gateway telemetry")

    def simulator(*extra: str):
        return spawn(["services.simulator.service", "--no-bus", "--no-camera", "--no-currents", "--seed", "5",
                      "--mavlink", f"tcp:127.0.0.1:{mav_port}", "--speedup", str(SPEEDUP), "--boot-critical", "0",
                      "--origin-delay", "0", *extra], name="simulator")

    return telemetry, simulator


def test_telemetry_carries_the_dvl_position_and_altitude_then_drops_them_when_the_vehicle_goes(gateway):
    telemetry, simulator = gateway
    sim = simulator()
    first = wait_until(lambda: next((t for t in list(telemetry) if t.position is not None and t.altitude_m), None),
                       20, message="telemetry with a position and an altitude")
    assert first.position.source == "dvl" and first.position.valid
    # near the cage centre where the simulated vehicle starts, at its pressure depth
    assert math.hypot(first.position.north_m, first.position.east_m) < 1.5
    assert first.position.down_m == pytest.approx(first.depth_m, abs=0.05)
    assert 0.5 < first.altitude_m < 4.0
    wait_until(lambda: len([t for t in list(telemetry) if t.position is not None]) > 10, 10,
               message="position in every telemetry message")
    fresh = [t.position for t in list(telemetry) if t.position is not None]
    assert all(p.valid and p.age_s < 0.5 for p in fresh[-5:])
    # the vehicle goes away: the position turns invalid, then disappears, as does the altitude
    sim.send_signal(signal.SIGKILL)
    sim.wait()
    stale = wait_until(lambda: next((t for t in list(telemetry)[-3:] if t.position is not None
                                     and not t.position.valid), None), POSITION_STALE_S + 5,
                       message="the position marked invalid")
    assert stale.altitude_m is None
    wait_until(lambda: telemetry[-1].position is None, POSITION_DROP_S + 5, message="the position dropped")


def test_without_a_dvl_telemetry_carries_no_position_and_no_altitude(gateway):
    telemetry, simulator = gateway
    simulator("--no-dvl")
    wait_until(lambda: any(t.depth_source == "altitude" for t in list(telemetry)), 20,
               message="the vehicle's telemetry")
    # a few seconds of simulated telemetry
    wait_until(lambda: sum(t.link.value == "up" for t in list(telemetry)) > 20, 15, message="telemetry while up")
    up = [t for t in list(telemetry) if t.link.value == "up"]
    assert all(t.position is None and t.altitude_m is None for t in up)
