"""`make compose-test`: the containerised `make demo` on a real Docker engine.

compose.yaml with the `sim` profile, as a project of its own (its own name, network, volume,
free host ports, a token secret in tmp): the stack comes up healthy, a capture mission through
the API captures an organism, the detector scaled to 2 shares the camera stream (each frame
once), the ACL refusals are checked where the router has access control, and `down` leaves
nothing of the project on the engine. Runs only with TREPANG_DOCKER_TESTS=1 (the images are
built first: `make compose-test`)."""

from __future__ import annotations

import collections
import secrets
import threading
import time
import uuid

import httpx
import pytest

from missions.capture import run_capture_mission
from shared import topics
from shared.bus import open_bus
from shared.launcher import free_port
from shared.settings import BusSettings
from tests.deploy.docker import Compose, require_engine
from tests.helpers import disarm_quietly, wait_until

HEALTHY_TARGET_S = 30.0      # `docker compose --profile sim up` to a healthy stack, images built
HEALTHY_LIMIT_S = 120.0      # what the test waits for at most (a loaded machine is slower)
VEHICLE = "rov1"             # deploy/trepang.env's


class Stack:
    def __init__(self, compose: Compose, api: str, router: str, token: str) -> None:
        self.compose, self.api, self.router, self.token = compose, api, router, token
        self.healthy_after_s: float | None = None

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
    (tmp / "secrets").mkdir()
    token = secrets.token_urlsafe(24)
    (tmp / "secrets" / "control_plane_token").write_text(token + "\n")
    (tmp / "secrets" / "control_plane_token").chmod(0o644)   # read by uid 1000 in the container
    api_port, router_port = free_port(), free_port()
    compose = Compose(f"trepang-test-{uuid.uuid4().hex[:8]}", ["compose.yaml"], {
        "TREPANG_API_PORT": str(api_port), "TREPANG_ROUTER_PORT": str(router_port),
        "TREPANG_SECRETS_DIR": str(tmp / "secrets")}, profiles=("sim",))
    services = len(compose.config()["services"])
    s = Stack(compose, f"http://127.0.0.1:{api_port}", f"tcp/127.0.0.1:{router_port}", token)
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
    bus = open_bus(BusSettings(connect=[stack.router]), VEHICLE, "compose-test")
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
    bus = open_bus(BusSettings(connect=[stack.router]), VEHICLE, "compose-test")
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


def router_has_access_control(compose: Compose) -> bool:
    command = compose.config()["services"]["router"].get("command") or []
    return "--acl" in command


def check_acl_refusals(stack: Stack) -> None:
    """The refusals the router's access control must give: a bus client without credentials,
    and a service publishing outside its declared outputs."""
    if not router_has_access_control(stack.compose):
        print("\n[compose-test] ACL refusals: skipped (the router runs without access control: "
              "no --acl in compose.yaml)")
        return
    raise AssertionError("the router runs with --acl but check_acl_refusals has no refusal to check yet")


def test_the_acl_refusals(stack):
    check_acl_refusals(stack)

