"""The stack on a locked-down bus, as compose runs it: the launcher's ``secure`` mode
(``trepang up --secure DIR``) gives each service its own user and password and starts
the router with ``--acl auto --users`` and every refusal reported.

* It works: the services see each other's health, arming and recording (queries) are
  answered, the pilot's commands reach the MAVLink wire (through the wire tap, with the
  real simulator behind), the recorder records every topic, and the router refuses
  nothing.
* It refuses: a session without credentials does not open; a session of the recorder's
  user publishing ``cmd/pilot`` moves nothing (only neutral MANUAL_CONTROL leaves the
  gateway), while the same commands under the control plane's user do move it."""

from __future__ import annotations

import json
import secrets
import time
import uuid
from collections import Counter

import httpx
import pytest
from mcap.reader import make_reader

from shared import topics
from shared.bus import BusError, open_bus
from shared.launcher import Launcher, free_port
from shared.registry import discover
from shared.schemas import Command, CommandSource
from shared.settings import BusSettings
from tests.helpers import disarm_quietly, wait_port, wait_until
from tests.stack.conftest import first_neutral_after
from tests.vehicle_gateway.wiretap import WireTap

pytestmark = pytest.mark.slow

SERVICES = ("simulator", "vehicle_gateway", "control_plane", "recorder", "fuzzy_servo")


class LockedStack:
    def __init__(self, tmp) -> None:
        specs = discover()
        self.vehicle = f"l{uuid.uuid4().hex[:10]}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        sim_port, api_port = free_port(), free_port()
        self.token = secrets.token_urlsafe(16)
        self.tap = WireTap(("127.0.0.1", sim_port))
        self.recordings = tmp / "recordings"
        env = {
            "TREPANG_STATE_DIR": str(tmp / "state"),
            "TREPANG_CONTROL_PLANE_PORT": str(api_port),
            "TREPANG_CONTROL_PLANE_TOKEN": self.token,
            "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{sim_port}"]),
            "TREPANG_SIMULATOR_CAMERA_HZ": "2",
            "TREPANG_SIMULATOR_CURRENTS": "false",
            "TREPANG_VEHICLE_GATEWAY_MAVLINK": self.tap.url,
            "TREPANG_RECORDER_DIRECTORY": str(self.recordings),
        }
        self.log_path = tmp / "stack.log"
        self.launcher = Launcher([specs[n] for n in SERVICES], self.endpoint, env=env, vehicle=self.vehicle,
                                 output=open(self.log_path, "w"), secure=tmp / "secrets",
                                 router_args=["--log-denials"])
        self.credentials = self.launcher.credentials
        self.api = httpx.Client(base_url=f"http://127.0.0.1:{api_port}",
                                headers={"Authorization": f"Bearer {self.token}"}, timeout=10.0)
        self.api_port = api_port

    def bus_as(self, user: str, name: str):
        return open_bus(BusSettings(connect=[self.endpoint], user=user,
                                    password_file=self.credentials.password_file(user)), self.vehicle, name)

    def status(self) -> dict:
        return self.api.get("/api/v1/status").json()

    def denials(self) -> list[str]:
        return [line for line in self.log_path.read_text().splitlines() if "access denied" in line]


@pytest.fixture(scope="module")
def locked(tmp_path_factory):
    s = LockedStack(tmp_path_factory.mktemp("locked"))
    s.launcher.start()
    try:
        wait_port("127.0.0.1", s.api_port, timeout=30)
        wait_until(lambda: s.status()["vehicle_link"] == "up" and
                   {a["service"] for a in s.status()["services"]} >= set(SERVICES), 45,
                   interval=0.3, message="every service healthy and the vehicle link up on the locked bus")
        yield s
    finally:
        disarm_quietly(str(s.api.base_url), s.token)
        s.api.close()
        s.launcher.stop()
        s.tap.close()


def drive(s: LockedStack, seconds: float, **axes) -> float:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        assert s.api.put("/api/v1/pilot", json=axes).status_code == 200
        time.sleep(0.1)
    return time.monotonic()


def test_the_stack_works_under_the_generated_access_control_and_nothing_is_refused(locked):
    s = locked
    assert s.api.post("/api/v1/recording/start", json={}).status_code == 200       # a query to the recorder
    assert s.api.post("/api/v1/arm").status_code == 200, "arming is a query to the gateway"
    wait_until(lambda: s.status()["armed"], 5, message="armed in the telemetry")
    t0 = time.monotonic()
    last = drive(s, 1.5, surge=0.6)
    assert 600 in {m.x for _, m in s.tap.sent("MANUAL_CONTROL", t0)}, "the pilot's surge reached the wire"
    first_neutral_after(s.tap, last - 0.5)
    reply = s.api.post("/api/v1/recording/stop", json={})
    assert reply.status_code == 200, reply.text
    recorded = Counter()
    for path in reply.json()["files"]:
        with open(path, "rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                recorded[channel.topic.split("/", 2)[2]] += 1
    for topic in ("cmd/pilot", "cmd/servo", "vehicle/telemetry", "control/mode", "servo/state", "sim/truth",
                  "camera/forward"):
        assert recorded[topic] > 0, f"the recorder got no {topic}: {dict(recorded)}"
    assert any(k.startswith("stats/vehicle_gateway/") for k in recorded), dict(recorded)
    assert s.denials() == [], "the router refused what the declarations allow"
    assert s.status()["dropped_total"] == 0


def test_no_credentials_open_nothing_and_a_forged_pilot_command_moves_nothing(locked):
    s = locked
    with pytest.raises(BusError):
        open_bus(BusSettings(connect=[s.endpoint], connect_timeout_s=1.0), s.vehicle, "anonymous")
    assert s.api.post("/api/v1/arm").status_code == 200
    wait_until(lambda: s.status()["armed"] and s.status()["mode"]["mode"] == "pilot", 5, message="armed, pilot")
    forged, honest = s.bus_as("recorder", "intruder"), s.bus_as("control_plane", "second_console")
    try:
        def command_for(bus, seconds: float) -> float:
            publisher, t0 = bus.publisher(topics.CMD_PILOT), time.monotonic()
            while time.monotonic() < t0 + seconds:
                publisher.put(Command(surge=0.8, source=CommandSource.pilot))
                time.sleep(0.05)
            return t0

        since = command_for(forged, 1.5)
        wire = s.tap.sent("MANUAL_CONTROL", since)
        assert len(wire) > 25 and all(m.x == 0 for _, m in wire), \
            f"the recorder's user moved the vehicle: {sorted({m.x for _, m in wire})}"
        wait_until(lambda: any("recorder sent Put on" in d and "cmd/pilot" in d for d in s.denials()), 5,
                   message="the router to name the refused command")
        # the same commands from the user that declares cmd/pilot do reach the wire: the check above can fail
        since = command_for(honest, 1.0)
        assert 800 in {m.x for _, m in s.tap.sent("MANUAL_CONTROL", since)}
    finally:
        forged.close()
        honest.close()
        s.api.post("/api/v1/disarm")
