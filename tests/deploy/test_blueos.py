"""`make blueos-test`: the BlueOS extension image, its labels read as BlueOS reads them, and the
container started as BlueOS's Extensions Manager starts it — the `permissions` label's create
payload applied by hand (ports on loopback here, the extension folder a tmp folder, the MAVLink
endpoint the simulator's UDP server instead of BlueOS's) — against the simulator in a container.
Runs only with TREPANG_DOCKER_TESTS=1 (the image is built first: `make blueos-test`)."""

from __future__ import annotations

import json
import stat
import tomllib
import uuid

import httpx
import pytest

from tests.deploy.docker import REPO, docker, require_engine
from tests.helpers import wait_until

IMAGE = "trepang-blueos:latest"
SIM_IMAGE = "trepang:latest"
BLUEOS_LABELS = ("version", "permissions", "authors", "company", "type", "tags", "readme", "links", "requirements")
JSON_LABELS = ("permissions", "authors", "company", "tags", "links")
WEB_PORT = "8000/tcp"
BUS_PORT = "7447/tcp"
UDP_PORT = 14770          # the simulator's UDP server, as BlueOS's MAVLink router offers one


@pytest.fixture(scope="module")
def labels() -> dict[str, str]:
    require_engine()
    result = docker("image", "inspect", "-f", "{{json .Config.Labels}}", IMAGE, check=False)
    if result.returncode != 0:
        pytest.fail(f"no image {IMAGE}: build it (make images, or make blueos-test)")
    return json.loads(result.stdout)


def test_the_labels_are_the_ones_blueos_reads(labels):
    missing = [name for name in BLUEOS_LABELS if not labels.get(name)]
    assert not missing, f"labels BlueOS reads are missing: {missing}"
    for name in JSON_LABELS:
        json.loads(labels[name])      # BlueOS parses them: a stray comma breaks the extension's page
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert labels["version"] == version
    assert labels["requirements"].startswith("core >= ")
    assert "{tag}" in labels["readme"]
    authors = json.loads(labels["authors"])
    assert isinstance(authors, list) and all("name" in a for a in authors)


def test_the_permissions_publish_the_web_page_and_the_bus(labels):
    permissions = json.loads(labels["permissions"])
    host = permissions["HostConfig"]
    assert WEB_PORT in permissions["ExposedPorts"] and BUS_PORT in permissions["ExposedPorts"]
    assert host["PortBindings"][WEB_PORT] == [{"HostPort": ""}], "BlueOS picks the web page's port"
    assert host["PortBindings"][BUS_PORT] == [{"HostPort": "7447"}], "the topside router joins at 7447"
    assert "host.docker.internal:host-gateway" in host["ExtraHosts"]
    assert any(bind.endswith(":/var/lib/trepang") for bind in host["Binds"])
    assert any(e.startswith("TREPANG_VEHICLE_GATEWAY_MAVLINK=udpout:host.docker.internal:") for e in permissions["Env"])


def run_arguments(permissions: dict, state_dir, network: str, sim: str) -> list[str]:
    """`docker run` options for the create payload BlueOS would apply: every port binding on
    127.0.0.1 (a free port each: nothing else is opened here), the binds with the extension
    folder replaced by ``state_dir``, its ExtraHosts and Env, the MAVLink endpoint pointed at ``sim``."""
    host = permissions["HostConfig"]
    args = ["--network", network]
    for port in host["PortBindings"]:
        args += ["-p", f"127.0.0.1::{port.split('/')[0]}"]
    for bind in host["Binds"]:
        args += ["-v", f"{state_dir}:{bind.split(':')[1]}"]
    for extra in host.get("ExtraHosts", []):
        args += ["--add-host", extra]
    env = [e for e in permissions.get("Env", []) if not e.startswith("TREPANG_VEHICLE_GATEWAY_MAVLINK=")]
    env.append(f"TREPANG_VEHICLE_GATEWAY_MAVLINK=udpout:{sim}:{UDP_PORT}")
    for item in env:
        args += ["-e", item]
    if host.get("RestartPolicy"):
        args += ["--restart", host["RestartPolicy"]["Name"]]
    return args


@pytest.fixture
def extension(labels, tmp_path):
    run_id = uuid.uuid4().hex[:8]
    network, sim, name = f"blueos-test-{run_id}", f"blueos-sim-{run_id}", f"blueos-trepang-{run_id}"
    state = tmp_path / "extension"
    state.mkdir()
    docker("network", "create", network)
    try:
        docker("run", "-d", "--name", sim, "--network", network,
               "-e", f'TREPANG_SIMULATOR_MAVLINK=["udp:0.0.0.0:{UDP_PORT}"]', "-e", "TREPANG_SIMULATOR_CAMERA=false",
               SIM_IMAGE, "run", "simulator")
        docker("run", "-d", "--name", name, *run_arguments(json.loads(labels["permissions"]), state, network, sim),
               IMAGE)
        yield name, state
    finally:
        logs = docker("logs", "--tail", "40", name, check=False)
        docker("rm", "-f", "-v", name, sim, check=False)
        docker("network", "rm", network, check=False)
        if docker("ps", "-a", "-q", "--filter", f"name={run_id}").stdout.strip():
            print(logs.stdout + logs.stderr)


def test_it_runs_as_blueos_starts_it_against_the_simulator(extension):
    name, state = extension
    wait_until(lambda: docker("inspect", "-f", "{{.State.Health.Status}}", name).stdout.strip() == "healthy",
               120, 0.5, message=f"{name} healthy (router, gateway and control plane alive on the bus)")
    port = docker("port", name, "8000/tcp").stdout.split(":")[-1].strip()
    web = f"http://127.0.0.1:{port}"
    registration = httpx.get(f"{web}/register_service", timeout=10).json()
    assert registration["name"] == "Trepang" and registration["api"] == "/docs"
    assert "operator console" in httpx.get(web, timeout=10).text
    wait_until(lambda: httpx.get(f"{web}/api/v1/status", timeout=5).json()["vehicle_link"] == "up", 30, 0.5,
               message="the vehicle link over MAVLink UDP to the simulator")
    token = state / "control_plane.token"
    assert token.exists(), "the token goes into BlueOS's extension folder"
    assert stat.S_IMODE(token.stat().st_mode) == 0o600 and token.stat().st_uid == 1000, \
        "the services run as the trepang user (uid 1000), the token readable by it alone"
    health = docker("exec", name, "python3", "-m", "shared.health").stdout
    assert "router: answering" in health and "vehicle_gateway: alive" in health and "control_plane: alive" in health
