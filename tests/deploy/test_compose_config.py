"""compose.yaml, compose.gpu.yaml and compose.detector.yaml rendered by the real compose v2
(`docker compose config`, the compose-go binary of the dev dependencies): no Docker engine is
needed, so a broken file fails `make test` everywhere. The images' pins are checked too."""

from __future__ import annotations

import json
import secrets
import subprocess
import uuid

import pytest

from missions.demo import STACK_ENV
from shared.acl import make_credentials
from shared.registry import discover
from tests.deploy.docker import REPO, Compose

LEAN_IMAGE, ML_IMAGE = "trepang:latest", "trepang-ml:latest"
COMPOSE_SERVICES = list(discover())            # every installed service has its container
SIM_ONLY = {"simulator", "gaze_tracker", "gaze_tasking"}   # the simulated ROV, the simulated operator, tasking by it
GAZE_ONLY = {"gaze_encoder", "policy"}          # a ResNet18 on a core, and the LSTM on its features: on asking
HEALTH_USER = "health"   # the router container's health check: a user with no rights
API_PORT, ROUTER_PORT = "18123", "17557"


@pytest.fixture
def render(tmp_path):
    """``render(files, profiles, **env)``: the rendered config (a dict), made with a test env
    file and a dummy token secret in tmp_path, and no Docker engine (DOCKER_HOST points nowhere)."""
    env_file = tmp_path / "test.env"
    env_file.write_text("TREPANG_VEHICLE=testrov\nTREPANG_LOG_LEVEL=DEBUG\n")
    (tmp_path / "secrets").mkdir()
    token = secrets.token_urlsafe(24)
    (tmp_path / "secrets" / "control_plane_token").write_text(token + "\n")
    credentials = make_credentials(tmp_path / "secrets", [*COMPOSE_SERVICES, HEALTH_USER])

    def run(files=("compose.yaml",), profiles=("sim", "gaze"), **env) -> dict:
        compose = Compose(f"cfg{uuid.uuid4().hex[:8]}", list(files), {
            "DOCKER_HOST": f"unix://{tmp_path}/no-engine.sock", "TREPANG_ENV_FILE": str(env_file),
            "TREPANG_SECRETS_DIR": str(tmp_path / "secrets"), "TREPANG_API_PORT": API_PORT,
            "TREPANG_ROUTER_PORT": ROUTER_PORT, **env}, profiles)
        result = compose("config", "--format", "json")
        assert token not in result.stdout, "the token is in the rendered config"
        for user, password in credentials.users.items():
            assert password not in result.stdout, f"{user}'s bus password is in the rendered config"
        return json.loads(result.stdout)

    run.token_dir = tmp_path / "secrets"
    return run


def env_of(service: dict) -> dict:
    return service.get("environment") or {}


def test_the_stack_has_the_router_and_every_service_the_simulated_ones_only_in_sim(render):
    everything = render(profiles=("sim", "gaze"))["services"]
    assert set(everything) == set(COMPOSE_SERVICES) | {"router"}
    assert all(everything[name]["profiles"] == ["sim"] for name in SIM_ONLY)
    assert all(everything[name]["profiles"] == ["gaze"] for name in GAZE_ONLY)
    assert set(render(profiles=("sim",))["services"]) == set(COMPOSE_SERVICES) - GAZE_ONLY | {"router"}
    assert set(render(profiles=())["services"]) == set(COMPOSE_SERVICES) - SIM_ONLY - GAZE_ONLY | {"router"}


def test_the_gaze_encoder_runs_the_shipped_model_and_can_read_one_from_the_models_folder(render):
    encoder = render(profiles=("gaze",))["services"]["gaze_encoder"]
    # unset, the service's default is the model the image ships: a missing file in the models
    # folder must not leave the service without a model
    assert "TREPANG_GAZE_ENCODER_MODEL" not in env_of(encoder)
    (mount,) = encoder["volumes"]
    assert mount["target"] == "/var/lib/trepang/models" and mount["read_only"]
    assert [s["source"] for s in encoder["secrets"]] == ["bus_gaze_encoder"]


def test_the_policy_runs_the_shipped_model_can_read_one_from_the_models_folder_and_logs_in_as_itself(render):
    policy = render(profiles=("gaze",))["services"]["policy"]
    # unset, the service's default is the policy the image ships (learned on the shipped
    # encoder's features, which the gaze encoder beside it runs by default)
    assert "TREPANG_POLICY_MODEL" not in env_of(policy)
    (mount,) = policy["volumes"]
    assert mount["target"] == "/var/lib/trepang/models" and mount["read_only"]
    assert [s["source"] for s in policy["secrets"]] == ["bus_policy"]
    assert env_of(policy)["TREPANG_POLICY_THREADS"] == "1"


def test_every_service_is_a_client_of_the_router_by_its_name_with_the_env_file(render):
    services = render()["services"]
    assert services["router"]["command"][:3] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    for name, service in services.items():
        env = env_of(service)
        assert env["TREPANG_VEHICLE"] == "testrov" and env["TREPANG_LOG_LEVEL"] == "DEBUG", name
        if name != "router":
            assert json.loads(env["TREPANG_BUS__CONNECT"]) == ["tcp/router:7447"], name
            assert env["TREPANG_BUS__MODE"] == "client", name
            assert service["command"] == ["run", name], name
    assert services["vehicle_gateway"]["environment"]["TREPANG_VEHICLE_GATEWAY_MAVLINK"] == "tcp:simulator:5760"
    assert json.loads(env_of(services["simulator"])["TREPANG_SIMULATOR_MAVLINK"]) == ["tcp:0.0.0.0:5760"]


def test_ports_are_published_on_loopback_only_by_default(render):
    services = render()["services"]
    published = {name: s.get("ports", []) for name, s in services.items() if s.get("ports")}
    assert set(published) == {"control_plane", "router"}, "only the API and the bus are published"
    (api,) = published["control_plane"]
    assert (api["host_ip"], api["published"], api["target"]) == ("127.0.0.1", API_PORT, 8000)
    (bus,) = published["router"]
    assert (bus["host_ip"], bus["published"], bus["target"]) == ("127.0.0.1", ROUTER_PORT, 7447)
    (api,) = render(TREPANG_API_BIND="0.0.0.0")["services"]["control_plane"]["ports"]
    assert api["host_ip"] == "0.0.0.0"


def test_the_token_is_a_compose_secret_never_inline(render):
    config = render()
    plane = config["services"]["control_plane"]
    assert [s["source"] for s in plane["secrets"]] == ["control_plane_token", "bus_control_plane"]
    assert env_of(plane)["TREPANG_CONTROL_PLANE_TOKEN_FILE"] == "/run/secrets/control_plane_token"
    assert not any("TOKEN" in k and not k.endswith("_FILE") for s in config["services"].values() for k in env_of(s))
    assert config["secrets"]["control_plane_token"]["file"] == str(render.token_dir / "control_plane_token")


def test_the_router_is_locked_down_with_the_users_file_as_its_only_secret(render):
    config = render()
    router = config["services"]["router"]
    command = router["command"]
    assert command[command.index("--acl") + 1] == "auto", command
    assert command[command.index("--users") + 1] == "/run/secrets/bus_users", command
    assert sorted(s["source"] for s in router["secrets"]) == ["bus_health", "bus_users"]
    assert config["secrets"]["bus_users"]["file"] == str(render.token_dir / "users.txt")
    # its health check logs in as the user without rights (the users file lists it)
    assert env_of(router)["TREPANG_BUS__USER"] == HEALTH_USER
    assert env_of(router)["TREPANG_BUS__PASSWORD_FILE"] == "/run/secrets/bus_health"


def test_each_service_logs_in_as_itself_with_only_its_own_secret(render):
    config = render()
    for name, service in config["services"].items():
        if name == "router":
            continue
        env = env_of(service)
        assert env["TREPANG_BUS__USER"] == name, name
        assert env["TREPANG_BUS__PASSWORD_FILE"] == f"/run/secrets/bus_{name}", name
        own = {s["source"] for s in service["secrets"]}
        assert own - {"control_plane_token"} == {f"bus_{name}"}, f"{name} is given {own}"
        assert config["secrets"][f"bus_{name}"]["file"] == str(render.token_dir / f"bus_{name}"), name
    assert "control_plane_token" not in {s["source"] for n, svc in config["services"].items()
                                         if n != "control_plane" for s in svc.get("secrets", [])}
    assert not any("PASSWORD" in k and not k.endswith("_FILE") for s in config["services"].values() for k in env_of(s))


def test_every_service_has_the_bus_healthcheck(render):
    for name, service in render()["services"].items():
        check = service["healthcheck"]
        assert check["test"] == ["CMD", "python3", "-m", "shared.health", "--timeout", "25"], name
        assert check["interval"] == "10s" and check["timeout"] == "30s" and check["start_period"] == "1m0s", name


def test_the_detector_runs_the_ml_image_and_scales_the_others_are_lean(render):
    specs = discover()
    services = render()["services"]
    for name, service in services.items():
        torch = name in specs and specs[name].uses_torch
        assert service["image"] == (ML_IMAGE if torch else LEAN_IMAGE), name
    detector = services["detector"]
    assert "container_name" not in detector and "ports" not in detector, "replicas need neither"
    assert env_of(detector)["TREPANG_DETECTOR_THREADS"] == "1"


def test_recordings_are_on_a_named_volume(render):
    config = render()
    (mount,) = config["services"]["recorder"]["volumes"]
    assert (mount["type"], mount["source"], mount["target"]) == ("volume", "recordings", "/var/lib/trepang/recordings")
    assert "recordings" in config["volumes"]


def test_the_env_file_gives_the_demos_settings():
    shipped = dict(line.split("=", 1) for line in (REPO / "deploy" / "trepang.env").read_text().splitlines()
                   if line and not line.startswith("#"))
    for key in ("TREPANG_DETECTOR_SCORE_THRESHOLD", "TREPANG_VEHICLE_GATEWAY_WATER"):
        assert shipped[key] == STACK_ENV[key], key


def test_the_gpu_override_reserves_an_nvidia_gpu_for_the_detector(render):
    services = render(("compose.yaml", "compose.gpu.yaml"))["services"]
    (device,) = services["detector"]["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"] and device["count"] == 1
    assert env_of(services["detector"])["TREPANG_DETECTOR_DEVICE"] == "cuda"
    assert "deploy" not in services["fuzzy_servo"]


def test_the_detector_alone_joins_the_vehicles_router(render):
    config = render(("compose.detector.yaml", "compose.gpu.yaml"), (), TREPANG_VEHICLE_ROUTER="tcp/192.168.2.2:7447")
    assert set(config["services"]) == {"detector"}
    detector = config["services"]["detector"]
    assert json.loads(env_of(detector)["TREPANG_BUS__CONNECT"]) == ["tcp/192.168.2.2:7447"]
    assert env_of(detector)["TREPANG_BUS__USER"] == "detector"
    assert env_of(detector)["TREPANG_BUS__PASSWORD_FILE"] == "/run/secrets/bus_detector"
    assert [s["source"] for s in detector["secrets"]] == ["bus_detector"]
    assert config["secrets"]["bus_detector"]["file"] == str(render.token_dir / "bus_detector")
    assert detector["deploy"]["resources"]["reservations"]["devices"][0]["driver"] == "nvidia"


def test_the_detector_alone_without_the_vehicles_router_says_which_variable(render):
    with pytest.raises(AssertionError, match="TREPANG_VEHICLE_ROUTER"):
        render(("compose.detector.yaml",), ())


def test_the_images_install_the_pins_of_pyproject():
    """deploy/constraints.txt (what the images install) agrees with every pin of pyproject.toml."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("wheelhouse", REPO / "deploy" / "wheelhouse.py")
    wheelhouse = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wheelhouse)
    runtime, ml, _ = wheelhouse.project_requirements()
    locked = wheelhouse.read_constraints()
    for requirement in runtime + ml:
        name, _, version = requirement.partition("==")
        assert locked.get(wheelhouse.normalise(name)) == version, \
            f"{requirement} in pyproject.toml, {locked.get(wheelhouse.normalise(name))} in deploy/constraints.txt: " \
            "run `python deploy/wheelhouse.py --lock`"


def test_the_shell_scripts_parse():
    for script in ("deploy/make-base.sh", "deploy/check-engine.sh", "deploy/build-images.sh",
                   "deploy/make-secrets.sh", "deploy/trim-venv.sh", "deploy/blueos/start.sh"):
        result = subprocess.run(["bash", "-n", str(REPO / script)], capture_output=True, text=True)
        assert result.returncode == 0, f"{script}: {result.stderr}"
