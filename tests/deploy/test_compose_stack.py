"""`make compose-test`: the containerised `make demo` on a real Docker engine.

compose.yaml with the `sim` profile, as a project of its own (its own name, network, volume,
free host ports, its secrets made by deploy/make-secrets.sh in tmp): the stack comes up healthy, a capture mission through
the API captures an organism, the detector scaled to 2 shares the camera stream (each frame
once), the locked-down router refuses a client without credentials and a command published
under a user that does not declare it (the test's own clients log in as the recorder, which
reads every key), and `down` leaves
nothing of the project on the engine. Runs only with TREPANG_DOCKER_TESTS=1 (the images are
built first: `make compose-test`)."""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import threading
import time
import uuid

import httpx
import pytest

from missions.capture import run_capture_mission
from shared import topics
from shared.bus import BusError, open_bus
from shared.launcher import free_port
from shared.schemas import Command, CommandSource
from shared.settings import BusSettings
from tests.deploy.docker import REPO, Compose, require_engine
from tests.helpers import disarm_quietly, wait_until

HEALTHY_TARGET_S = 30.0      # `docker compose --profile sim up` to a healthy stack, images built
HEALTHY_LIMIT_S = 120.0      # what the test waits for at most (a loaded machine is slower)
VEHICLE = "rov1"             # deploy/trepang.env's


class Stack:
    def __init__(self, compose: Compose, api: str, router: str, token: str, secrets_dir) -> None:
        self.compose, self.api, self.router, self.token = compose, api, router, token
        self.secrets_dir = secrets_dir
        self.healthy_after_s: float | None = None

    def bus_as(self, user: str, name: str = "compose-test", **settings):
        """A client of the stack's router logged in as ``user`` (its password from the secrets)."""
        return open_bus(BusSettings(connect=[self.router], user=user,
                                    password_file=self.secrets_dir / f"bus_{user}", **settings), VEHICLE, name)

    def status(self) -> dict | None:
        try:
            return httpx.get(f"{self.api}/api/v1/status", timeout=5).json()
        except (httpx.HTTPError, ValueError):
            return None


def all_healthy(compose: Compose, expected: int) -> bool:
    health = compose.health()
    return len(health) == expected and all(state == "healthy" for state in health.values())


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    require_engine()
    tmp = tmp_path_factory.mktemp("compose")
    # `make secrets` into tmp: the token, the bus passwords and the router's users file
    subprocess.run([str(REPO / "deploy" / "make-secrets.sh"), sys.executable], check=True, cwd=REPO,
                   env={**os.environ, "TREPANG_SECRETS_DIR": str(tmp / "secrets")}, capture_output=True)
    token = (tmp / "secrets" / "control_plane_token").read_text().strip()
    api_port, router_port = free_port(), free_port()
    compose = Compose(f"trepang-test-{uuid.uuid4().hex[:8]}", ["compose.yaml"], {
        "TREPANG_API_PORT": str(api_port), "TREPANG_ROUTER_PORT": str(router_port),
        "TREPANG_SECRETS_DIR": str(tmp / "secrets")}, profiles=("sim",))
    services = len(compose.config()["services"])
    s = Stack(compose, f"http://127.0.0.1:{api_port}", f"tcp/127.0.0.1:{router_port}", token, tmp / "secrets")
    started = time.monotonic()
    try:
        compose("up", "--detach", "--quiet-pull", timeout=300)
        wait_until(lambda: all_healthy(compose, services), HEALTHY_LIMIT_S, 0.5,
                   message=f"all {services} containers healthy")
        s.healthy_after_s = time.monotonic() - started
        print(f"\n[compose-test] {services} containers healthy {s.healthy_after_s:.1f} s after `up` "
              f"(target {HEALTHY_TARGET_S:.0f} s)")
        yield s
    finally:
        disarm_quietly(s.api, token)
        logs = compose("logs", "--no-color", "--tail", "40", check=False).stdout
        compose("down", "--volumes", "--remove-orphans", "--timeout", "10", check=False)
        left = compose.leftovers()
        if any(left.values()) or s.healthy_after_s is None:
            print(logs)
        assert not any(left.values()), f"`compose down` left {left}"


def test_the_stack_comes_up_healthy(stack):
    status = wait_until(stack.status, 30, 0.5, message="the control plane's status")
    alive = {s["service"] for s in status["services"]}
    assert {"simulator", "vehicle_gateway", "control_plane", "fuzzy_servo", "detector", "recorder"} <= alive
    assert stack.healthy_after_s is not None


def test_a_capture_mission_through_the_api(stack):
    bus = stack.bus_as("recorder")
    try:
        wait_until(lambda: (st := stack.status()) and st["vehicle_link"] == "up", 60, 0.5,
                   message="the vehicle link through the gateway container")
        headers = {"Authorization": f"Bearer {stack.token}"}
        assert httpx.post(f"{stack.api}/api/v1/arm", headers=headers, timeout=10).status_code == 200
        result = run_capture_mission(stack.api, stack.token, bus, timeout_s=240.0, min_captures=1)
        assert result["success"], result
        assert result["captures"][0]["by"] == "simulator"
    finally:
        bus.close()


def test_the_detector_scaled_to_2_shares_the_camera_stream(stack):
    stack.compose("up", "--detach", "--no-recreate", "--scale", "detector=2", "detector", timeout=300)
    wait_until(lambda: all_healthy(stack.compose, len(stack.compose.health())) and
               sum("detector" in name for name in stack.compose.health()) == 2, HEALTHY_LIMIT_S, 0.5,
               message="two healthy detector containers")
    bus = stack.bus_as("recorder")
    stats: dict[str, object] = {}
    seen: list[tuple[int, str]] = []
    lock = threading.Lock()

    def on_detections(msg) -> None:
        with lock:
            seen.append((msg.image_seq, msg.detector))

    try:
        bus.subscribe(topics.STATS, lambda st: stats.__setitem__(st.instance, st), "detector", "*")
        wait_until(lambda: len(stats) == 2 and all(s.detail.get("members") == 2 for s in stats.values()), 60, 0.2,
                   message="both detectors counting two members")
        bus.subscribe(topics.DETECTIONS, on_detections)
        wait_until(lambda: len({d for _, d in seen}) == 2 and len(seen) >= 40, 60, 0.2,
                   message="detections from both replicas")
        with lock:
            window = list(seen)
        by_seq = collections.Counter(seq for seq, _ in window)
        twice = [seq for seq, n in by_seq.items() if n > 1]
        assert not twice, f"frames processed twice: {twice[:10]}"
        ranks = sorted(s.detail["rank"] for s in stats.values())
        assert ranks == [0, 1]
        per_replica = collections.Counter(d for _, d in window)
        print(f"\n[compose-test] 2 detector replicas: {dict(per_replica)} detections, none twice")
    finally:
        bus.close()


def check_acl_refusals(stack: Stack) -> None:
    """The refusals of the router's access control: a bus client without credentials does not
    open, and ``cmd/pilot`` published under the recorder's user (which may read it, not put it)
    reaches nobody, while the control plane's (through the API) does: the check can fail."""
    with pytest.raises(BusError):
        open_bus(BusSettings(connect=[stack.router], connect_timeout_s=2.0), VEHICLE, "anonymous")
    listener, forger = stack.bus_as("recorder", "acl-listener"), stack.bus_as("recorder", "acl-forger")
    received: list[Command] = []
    try:
        listener.subscribe(topics.CMD_PILOT, received.append)
        publisher = forger.publisher(topics.CMD_PILOT)
        headers = {"Authorization": f"Bearer {stack.token}"}

        def pilot_through_the_api() -> bool:   # the declared source; unarmed, nothing moves
            httpx.put(f"{stack.api}/api/v1/pilot", json={"surge": 0.55}, headers=headers, timeout=5)
            return any(abs(c.surge - 0.55) < 1e-3 for c in list(received))
        wait_until(pilot_through_the_api, 20, 0.1, message="the control plane's cmd/pilot at the listener")
        for _ in range(30):
            publisher.put(Command(surge=0.77, source=CommandSource.pilot))
            time.sleep(0.05)
        # the forged commands would have arrived by now: the API's, sent after them, do
        received.clear()
        wait_until(pilot_through_the_api, 20, 0.1, message="the control plane's cmd/pilot after the forged ones")
        forged = [c for c in list(received) if abs(c.surge - 0.77) < 1e-3]
        assert not forged, f"{len(forged)} cmd/pilot of the recorder's user reached a subscriber"
    finally:
        httpx.put(f"{stack.api}/api/v1/pilot", json={}, headers={"Authorization": f"Bearer {stack.token}"},
                  timeout=5)
        listener.close()
        forger.close()


def test_the_acl_refusals(stack):
    check_acl_refusals(stack)
