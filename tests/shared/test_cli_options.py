"""The command line says what it means: --vehicle-id is the bus id, --mavlink the vehicle's
address, in `trepang up`, `gateway`, `sim` and every service; a wrong value is refused
before anything starts, naming the right option. `trepang sim` alone serves MAVLink."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402

import argparse
import json
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from shared import topics
from shared.bus import open_bus
from shared.cli_options import looks_like_mavlink_address, mavlink_address, vehicle_id, zenoh_endpoint
from shared.launcher import free_port
from shared.settings import BusSettings
from tests.conftest import REPO
from tests.helpers import wait_port, wait_until


def trepang(*args: str, env: dict[str, str] | None = None, timeout: float = 60.0) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "shared.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=full_env, cwd=REPO)


def nothing_listens(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return False
    except OSError:
        return True


# ---------------------------------------------------------------------- the checks alone

@pytest.mark.parametrize("text", ["tcp:127.0.0.1:5760", "udpin:0.0.0.0:14550", "udpout:10.0.0.2:14550",
                                  "127.0.0.1:5760", "localhost:5760", "/dev/ttyACM0", "serial:/dev/ttyUSB0"])
def test_mavlink_addresses_are_recognised_and_never_taken_for_a_vehicle_id(text):
    assert looks_like_mavlink_address(text)
    with pytest.raises(argparse.ArgumentTypeError, match="--mavlink"):
        vehicle_id(text)


@pytest.mark.parametrize("text", ["rov1", "bluerov-2", "t.1_a"])
def test_plain_ids_are_vehicle_ids(text):
    assert not looks_like_mavlink_address(text)
    assert vehicle_id(text) == text


@pytest.mark.parametrize("text, reason", [("bad/id", "must be letters"), ("a b", "must be letters"),
                                          ("rov*", "must be letters")])
def test_bad_vehicle_ids_are_refused(text, reason):
    with pytest.raises(argparse.ArgumentTypeError, match=reason):
        vehicle_id(text)


@pytest.mark.parametrize("text, reason", [("127.0.0.1:5760", "say the kind: tcp:127.0.0.1:5760"),
                                          ("tcp:127.0.0.1", "not a MAVLink address"),
                                          ("tcp:127.0.0.1:99999", "port"), ("tcp::5760", "host is missing"),
                                          ("http:127.0.0.1:80", "unknown MAVLink kind"), ("rov1", "not a MAVLink")])
def test_malformed_mavlink_addresses_are_refused(text, reason):
    with pytest.raises(argparse.ArgumentTypeError, match=reason):
        mavlink_address(text)


def test_zenoh_endpoints_need_the_zenoh_spelling():
    assert zenoh_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    with pytest.raises(argparse.ArgumentTypeError, match="MAVLink's spelling"):
        zenoh_endpoint("tcp:127.0.0.1:7447")
    with pytest.raises(argparse.ArgumentTypeError, match="HOST:PORT"):
        zenoh_endpoint("tcp/127.0.0.1")


# ---------------------------------------------------------------------- trepang up, refused up front

@pytest.mark.parametrize("args, names", [
    (["--vehicle", "tcp:127.0.0.1:5760"], "use --mavlink tcp:127.0.0.1:5760"),
    (["--vehicle-id", "tcp:127.0.0.1:5760"], "give it with --mavlink tcp:127.0.0.1:5760"),
    (["--vehicle-id", "bad/id"], "argument --vehicle-id: vehicle id 'bad/id'"),
    (["--mavlink", "127.0.0.1:5760"], "argument --mavlink: '127.0.0.1:5760' is not a MAVLink address"),
    (["--mavlink", "tcp:127.0.0.1:5760", "--without", "vehicle_gateway"], "vehicle_gateway is not among"),
    (["--router", "tcp:127.0.0.1:7447"], "argument --router"),
])
def test_up_refuses_a_misread_option_before_starting_anything(args, names):
    port = free_port()
    result = trepang("up", "--router-port", str(port), "--status-interval", "0.5", *args)
    assert result.returncode == 2, result.stderr
    assert names in result.stderr
    assert "started, pid" not in result.stdout + result.stderr   # no service was started
    assert nothing_listens(port)                               # not even the router


def test_up_refuses_a_bad_vehicle_id_in_the_environment():
    result = trepang("up", "--router-port", str(free_port()), env={"TREPANG_VEHICLE": "tcp:127.0.0.1:5760"})
    assert result.returncode == 2
    assert "TREPANG_VEHICLE" in result.stderr and "--mavlink" in result.stderr


# ---------------------------------------------------------------------- every service, and the old spellings

def test_a_service_takes_vehicle_id_and_the_deprecated_vehicle_with_a_note():
    new = trepang("run", "vehicle_gateway", "--vehicle-id", "rov7", "--print-settings")
    assert new.returncode == 0, new.stderr
    assert json.loads(new.stdout)["vehicle"] == "rov7" and "deprecated" not in new.stderr
    old = trepang("run", "vehicle_gateway", "--vehicle", "rov8", "--print-settings")
    assert old.returncode == 0, old.stderr
    assert json.loads(old.stdout)["vehicle"] == "rov8"
    assert "--vehicle is deprecated, use --vehicle-id rov8" in old.stderr
    both = trepang("run", "vehicle_gateway", "--vehicle", "rov8", "--vehicle-id", "rov9", "--print-settings")
    assert both.returncode == 2 and "disagree" in both.stderr


def test_the_gateway_mavlink_setting_and_its_older_environment_name():
    given = trepang("run", "vehicle_gateway", "--mavlink", "udpin:0.0.0.0:14550", "--print-settings")
    assert given.returncode == 0, given.stderr
    assert json.loads(given.stdout)["mavlink"] == "udpin:0.0.0.0:14550"
    older = trepang("run", "vehicle_gateway", "--print-settings",
                    env={"TREPANG_VEHICLE_GATEWAY_CONNECTION": "tcp:10.0.0.2:5760"})
    assert json.loads(older.stdout)["mavlink"] == "tcp:10.0.0.2:5760"
    bad = trepang("run", "vehicle_gateway", "--print-settings", env={"TREPANG_VEHICLE_GATEWAY_MAVLINK": "junk"})
    assert bad.returncode == 2 and "TREPANG_VEHICLE_GATEWAY_MAVLINK" in bad.stderr


@pytest.mark.parametrize("command", [["gateway"], ["sim"], ["run", "simulator"], ["run", "recorder"]])
def test_every_command_refuses_a_mavlink_address_as_vehicle(command):
    result = trepang(*command, "--vehicle", "udpin:0.0.0.0:14550")
    assert result.returncode == 2
    assert "use --mavlink udpin:0.0.0.0:14550" in result.stderr


# ---------------------------------------------------------------------- real vehicles on real sockets

def mavlink_heartbeat(port: int, timeout: float = 30.0):
    wait_port("127.0.0.1", port, timeout=timeout)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        return conn.wait_heartbeat(timeout=timeout)
    finally:
        conn.close()


def test_gateway_mavlink_connects_to_a_simulator_started_without_bus(spawn, make_bus, router_endpoint, vehicle):
    port = free_port()
    spawn([sys.executable, "-m", "shared.cli", "sim", "--no-bus", "--no-boot-banner",
           "--mavlink", f"tcp:127.0.0.1:{port}"], name="sim")
    wait_port("127.0.0.1", port, timeout=30)
    bus = make_bus("test")
    telemetry = []
    bus.subscribe(topics.TELEMETRY, lambda message, *rest: telemetry.append(message))
    spawn([sys.executable, "-m", "shared.cli", "gateway", "--mavlink", f"tcp:127.0.0.1:{port}",
           "--vehicle-id", vehicle, "--router", router_endpoint], name="gateway")
    wait_until(lambda: any(t.link.value == "up" for t in telemetry), 30, message="gateway telemetry with link up")


def test_sim_alone_serves_mavlink_says_the_bus_is_off_and_joins_a_router_started_later(spawn, vehicle, tmp_path):
    mav_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    sim = spawn([sys.executable, "-m", "shared.cli", "sim", "--no-camera", "--mavlink", f"tcp:127.0.0.1:{mav_port}",
                 "--router", endpoint, "--vehicle-id", vehicle], name="sim")
    heartbeat = mavlink_heartbeat(mav_port)
    assert heartbeat is not None and heartbeat.get_type() == "HEARTBEAT"
    log = sim.log_path.read_text()
    assert f"bus off: no Zenoh router at {endpoint}; camera and truth not published" in log
    assert log.count("bus off") == 1 and sim.poll() is None

    spawn(["shared.router", "--listen", endpoint], name="router")
    wait_port("127.0.0.1", zenoh_port, timeout=20)
    truths = []
    with open_bus(BusSettings(connect=[endpoint]), vehicle, "test") as bus:
        bus.subscribe(topics.SIM_TRUTH, lambda truth, *rest: truths.append(truth))
        wait_until(lambda: truths, 30, message="truth from the simulator once the router runs")
    wait_until(lambda: "bus on: joined the Zenoh router" in sim.log_path.read_text(), 10, message="the bus-on line")
    assert mavlink_heartbeat(mav_port, timeout=10) is not None   # MAVLink served throughout
    time.sleep(0.1)
    assert sim.poll() is None


def test_up_mavlink_points_the_gateway_at_that_vehicle_and_starts_no_simulator(spawn, vehicle):
    import signal

    mav_port, router_port = free_port(), free_port()
    spawn([sys.executable, "-m", "shared.cli", "sim", "--no-bus", "--no-boot-banner",
           "--mavlink", f"tcp:127.0.0.1:{mav_port}"], name="sitl")   # stands in for ArduSub SITL
    wait_port("127.0.0.1", mav_port, timeout=30)
    up = spawn([sys.executable, "-m", "shared.cli", "up", "--mavlink", f"tcp:127.0.0.1:{mav_port}",
                "--vehicle-id", vehicle, "--router-port", str(router_port), "--status-interval", "1",
                "--without", "detector", "fuzzy_servo", "recorder", "control_plane"], name="up")
    wait_port("127.0.0.1", router_port, timeout=30)
    telemetry = []
    with open_bus(BusSettings(connect=[f"tcp/127.0.0.1:{router_port}"]), vehicle, "test") as bus:
        bus.subscribe(topics.TELEMETRY, lambda message, *rest: telemetry.append(message))
        wait_until(lambda: any(t.link.value == "up" for t in telemetry), 40, message="gateway link up to that vehicle")
    log = up.log_path.read_text()
    assert "services: vehicle_gateway" in log and "simulator: started" not in log
    up.send_signal(signal.SIGINT)
    assert up.wait(timeout=15) == 0


def test_a_wildcard_listener_is_reached_on_loopback():
    from shared.cli_options import loopback_endpoints

    assert loopback_endpoints(["tcp/0.0.0.0:7447", "tcp/192.168.2.2:7448", "udp/[::]:7449"]) == [
        "tcp/127.0.0.1:7447", "tcp/192.168.2.2:7448", "udp/127.0.0.1:7449"]
