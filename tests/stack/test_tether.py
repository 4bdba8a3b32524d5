"""Topside and onboard over one tether: two routers, each in its own network namespace,
linked over a veth pair (tests/stack/netns.py), both locked down.

* onboard (10.77.0.1): its router (``--acl auto --users``, listening on the tether's
  address and on loopback), the simulator and the vehicle gateway (through the wire tap);
* topside (10.77.0.2): its router, ``--connect``ing to the onboard one over the tether as
  user ``router`` and recognising it by the link's interface, and the control plane.

The mission runs across the link: arming and the mode are the control plane's, on the
topside; the depth hold and the pilot's commands act on the vehicle onboard. Cutting the
tether (its link down) drops the vehicle to neutral within the gateway's pilot timeout;
when the tether returns the pilot's commands drive it again, and neither router refused
anything on the way. What the link held while it was down arrives when it returns: a
command the pilot sent during a cut, seconds old by then, never moves the vehicle (the
gateway ages a command from its sender's stamp: services/vehicle_gateway/lateness.py).
Skipped, with the reason, where namespaces cannot be made."""

from __future__ import annotations

import json
import math
import os
import secrets
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from shared import acl
from tests.helpers import wait_port, wait_until
from tests.stack import netns
from tests.vehicle_gateway.wiretap import WireTap

UNAVAILABLE = netns.unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(UNAVAILABLE is not None, reason=str(UNAVAILABLE))]

REPO = Path(__file__).resolve().parents[2]
ROUTER = "tcp/127.0.0.1:7447"
PILOT_TIMEOUT_S = 0.3       # the gateway's pilot_timeout_s (vehicle time; the simulator runs at x1)
PERIOD_S = 1 / 25           # the gateway's command rate
MARGIN_S = 0.08             # scheduling on a loaded 2-core machine


class Pilot:
    """The pilot's gamepad on the topside: a PUT /pilot every 100 ms while ``axes`` are held."""

    def __init__(self, tether: netns.Tether, api: str, token: str) -> None:
        self.axes: dict[str, float] = {}
        self.stop = threading.Event()
        self.errors = 0
        self.sent = 0                   # commands the control plane took
        self.last_sent = -math.inf      # when the last of them was taken (host clock)
        self._client = (api, token)
        tether.thread("topside", self._run)

    def _run(self) -> None:
        api, token = self._client
        with httpx.Client(base_url=api, headers={"Authorization": f"Bearer {token}"}, timeout=2.0) as client:
            while not self.stop.wait(0.1):
                if self.axes:
                    try:
                        client.put("/api/v1/pilot", json=self.axes).raise_for_status()
                        self.sent, self.last_sent = self.sent + 1, time.monotonic()
                    except httpx.HTTPError:
                        self.errors += 1


def start_stack(tether: netns.Tether, tmp: Path, token: str) -> tuple[WireTap, Path]:
    credentials = acl.make_credentials(tmp / "secrets", ["simulator", "vehicle_gateway", "control_plane",
                                                         acl.ROUTER_USER])
    users = str(credentials.users_file)
    python = [sys.executable, "-m"]
    base_env = {**os.environ, "PYTHONUNBUFFERED": "1", "TREPANG_VEHICLE": "rov1",
                "TREPANG_BUS__CONNECT": json.dumps([ROUTER]), "TREPANG_STATE_DIR": str(tmp / "state")}

    def env_of(user: str, **more: str) -> dict[str, str]:
        return {**base_env, "TREPANG_BUS__USER": user,
                "TREPANG_BUS__PASSWORD_FILE": str(credentials.password_file(user)), **more}

    tether.popen("onboard", python + ["shared.router", "--listen", f"tcp/{netns.ONBOARD_ADDRESS}:7447",
                                      "--listen", ROUTER, "--acl", "auto", "--users", users, "--log-denials"],
                 tmp / "router-onboard.log", base_env, cwd=REPO)
    tether.popen("topside", python + ["shared.router", "--listen", ROUTER, "--connect",
                                      f"tcp/{netns.ONBOARD_ADDRESS}:7447",
                                      "--link-interface", tether.interfaces["topside"],
                                      "--password-file", str(credentials.password_file(acl.ROUTER_USER)),
                                      "--acl", "auto", "--users", users, "--log-denials"],
                 tmp / "router-topside.log", base_env, cwd=REPO)
    wait_until(lambda: "router linked to 1 router(s)" in (tmp / "router-topside.log").read_text(), 20,
               interval=0.1, message="the topside router linked to the onboard one over the tether")
    tap = tether.call("onboard", WireTap, ("127.0.0.1", 5760))
    tether.popen("onboard", python + ["services.simulator.service"], tmp / "simulator.log",
                 env_of("simulator", TREPANG_SIMULATOR_MAVLINK='["tcp:127.0.0.1:5760"]',
                        TREPANG_SIMULATOR_CAMERA="false", TREPANG_SIMULATOR_CURRENTS="false"), cwd=REPO)
    tether.popen("onboard", python + ["services.vehicle_gateway.service"], tmp / "vehicle_gateway.log",
                 env_of("vehicle_gateway", TREPANG_VEHICLE_GATEWAY_MAVLINK=tap.url,
                        TREPANG_VEHICLE_GATEWAY_WATER="sea"), cwd=REPO)
    tether.popen("topside", python + ["services.control_plane.service"], tmp / "control_plane.log",
                 env_of("control_plane", TREPANG_CONTROL_PLANE_PORT="8000", TREPANG_CONTROL_PLANE_TOKEN=token),
                 cwd=REPO)
    return tap, tmp


def is_neutral(m) -> bool:
    return (m.x, m.y, m.z, m.r) == (0, 0, 500, 0)


def late_lines(tmp: Path) -> list[str]:
    """The gateway's log lines about commands stale on arrival (one per burst)."""
    return [line for line in (tmp / "vehicle_gateway.log").read_text().splitlines() if "late on arrival" in line]


def denials(tmp: Path) -> list[str]:
    return [line for name in ("router-onboard.log", "router-topside.log")
            for line in (tmp / name).read_text().splitlines() if "access denied" in line]


def test_the_mission_runs_across_the_tether_and_a_cut_goes_neutral_then_recovers(tmp_path):
    token = secrets.token_urlsafe(16)
    with netns.Tether() as tether:
        tap, tmp = start_stack(tether, tmp_path, token)
        api = httpx.Client(base_url="http://127.0.0.1:8000", headers={"Authorization": f"Bearer {token}"},
                           timeout=5.0)

        def topside(method: str, path: str, **kwargs) -> httpx.Response:
            return tether.call("topside", getattr(api, method), f"/api/v1/{path}", **kwargs)

        def telemetry() -> dict:
            status = topside("get", "status").json()
            return status["telemetry"] or {}

        def stale_commands() -> int:
            """The gateway's count of commands stale on arrival, from its stats in the topside's status."""
            rows = [row for row in topside("get", "status").json()["services"] if row["service"] == "vehicle_gateway"]
            return sum((row.get("detail") or {}).get("stale_commands", 0) for row in rows)

        pilot = None
        try:
            tether.call("topside", wait_port, "127.0.0.1", 8000, 40)
            wait_until(lambda: topside("get", "status").json()["vehicle_link"] == "up", 40, interval=0.3,
                       message="the vehicle's telemetry on the topside, across the tether")
            # the mission: arm, hold 1 m in hybrid, then drive forward on the pilot's sticks
            assert topside("post", "arm").status_code == 200
            assert topside("put", "mode", json={"mode": "hybrid", "depth_m": 1.0}).status_code == 200
            wait_until(lambda: abs((telemetry().get("depth_m") or 0.0) - 1.0) < 0.3, 30, interval=0.3,
                       message="the depth hold across the tether")
            assert topside("put", "mode", json={"mode": "pilot"}).status_code == 200
            pilot = Pilot(tether, "http://127.0.0.1:8000", token)
            pilot.axes = {"surge": 0.6}
            wait_until(lambda: any(m.x == 600 for _, m in tap.sent("MANUAL_CONTROL", time.monotonic() - 0.3)),
                       5, message="the pilot's surge at the MAVLink wire onboard")

            # cut the tether: the gateway goes neutral within its pilot timeout
            cut = time.monotonic()
            tether.cut()
            neutral = wait_until(lambda: [t for t, m in tap.sent("MANUAL_CONTROL", cut) if m.x == 0 and m.z == 500],
                                 2, interval=0.01, message="neutral at the wire after the cut")[0]
            after = neutral - cut
            assert after <= PILOT_TIMEOUT_S + PERIOD_S + MARGIN_S, f"neutral {after * 1000:.0f} ms after the cut"
            time.sleep(1.5)
            during = tap.sent("MANUAL_CONTROL", neutral)
            assert len(during) > 30 and all(m.x == 0 for _, m in during), "a command moved the vehicle during the cut"

            # the tether returns: the pilot drives again
            restored = time.monotonic()
            tether.restore()
            back = wait_until(lambda: [t for t, m in tap.sent("MANUAL_CONTROL", restored) if m.x == 600], 15,
                              interval=0.02, message="the pilot's surge at the wire after the tether returned")[0]

            # a second cut: the pilot sends surge 0.3 during it, then lets go. Zenoh holds those commands
            # and delivers them when the tether returns: seconds old, they must not move the vehicle.
            cut = time.monotonic()
            tether.cut()
            wait_until(lambda: [t for t, m in tap.sent("MANUAL_CONTROL", cut) if is_neutral(m)], 2, interval=0.01,
                       message="neutral at the wire after the second cut")
            sent = pilot.sent
            pilot.axes = {"surge": 0.3}
            wait_until(lambda: pilot.sent >= sent + 5, 5, message="surge 0.3 taken by the topside during the cut")
            pilot.axes = {}
            time.sleep(max(0.0, pilot.last_sent + 1.0 - time.monotonic()))   # the pilot silent for 1 s
            lines_before = late_lines(tmp)
            returned = time.monotonic()
            tether.restore()
            wait_until(lambda: len(late_lines(tmp)) > len(lines_before)
                       or any(m.x == 300 for _, m in tap.sent("MANUAL_CONTROL", returned)), 15, interval=0.05,
                       message="the commands held during the cut delivered (the gateway logs them late)")
            pilot.axes = {"surge": 0.6}
            again = wait_until(lambda: [t for t, m in tap.sent("MANUAL_CONTROL", returned) if m.x == 600], 10,
                               interval=0.02, message="the pilot's surge at the wire after the second cut")[0]
            burst = [m for t, m in tap.sent("MANUAL_CONTROL", returned) if t < again]
            assert burst and all(is_neutral(m) for m in burst), \
                f"a command sent during the cut moved the vehicle: x {sorted({m.x for m in burst})}"
            logged = late_lines(tmp)[len(lines_before):]
            assert len(logged) == 1 and "pilot:" in logged[0], f"one log line for the burst, not {logged}"
            stale = wait_until(stale_commands, 5, message="stale_commands in the gateway's stats on the topside")
            print(f"\ntether cut: neutral at the wire {after * 1000:.0f} ms after the cut; "
                  f"driving again {back - restored:.2f} s after the link returned; second cut: "
                  f"{logged[0].split('pilot: ')[1].split(' by its')[0]}, dropped; {stale} stale commands in all")
            assert denials(tmp) == [], "a router refused what the declarations allow"
        finally:
            if pilot is not None:
                pilot.stop.set()
            try:
                topside("post", "disarm")
            except httpx.HTTPError:
                pass
            api.close()
            tap.close()
