"""`trepang health`: a real router, a real service (the fuzzy servo), the command as a process."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

from shared.launcher import free_port
from tests.helpers import wait_until


def health(*args: str, env: dict, timeout_s: float = 3.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "shared.cli", "health", *args, "--timeout", str(timeout_s)],
                          env=env, capture_output=True, text=True, timeout=60)


def identities(folder) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))] if folder.exists() else []


def test_a_running_service_is_alive_and_an_absent_one_is_not(spawn, service_env, router_endpoint, vehicle):
    spawn(["services.fuzzy_servo.service"])
    wait_until(lambda: health("fuzzy_servo", env=service_env, timeout_s=1).returncode == 0, 30,
               interval=0.2, message="the fuzzy servo alive")
    alive = health("fuzzy_servo", env=service_env)
    assert alive.returncode == 0 and f"fuzzy_servo: alive on vehicle {vehicle}" in alive.stdout

    absent = health("detector", env=service_env, timeout_s=1)
    assert absent.returncode == 1
    assert f"detector: no liveliness token of any instance on vehicle {vehicle} within 1 s" in absent.stdout

    wrong_instance = health("fuzzy_servo", "--instance", "fuzzy_servo-00000000", env=service_env, timeout_s=1)
    assert wrong_instance.returncode == 1 and "alive now: fuzzy_servo-" in wrong_instance.stdout

    router = health("router", "--router", router_endpoint, env=service_env)
    assert router.returncode == 0 and f"router: answering at {router_endpoint}" in router.stdout


def test_no_router_is_unhealthy_with_the_endpoint_said(service_env):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = health("router", "--router", endpoint, env=service_env, timeout_s=1)
    assert result.returncode == 1 and f"router: no Zenoh router answers at {endpoint}" in result.stdout


def test_this_containers_processes_from_their_identities(spawn, service_env, tmp_path, vehicle):
    """Without SERVICE: the identities the router and the service wrote; a killed process's is dropped."""
    folder = tmp_path / "health"
    env = dict(service_env, TREPANG_HEALTH_DIR=str(folder))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env["TREPANG_BUS__CONNECT"] = json.dumps([endpoint])
    nothing = health(env=env, timeout_s=0.5)
    assert nothing.returncode == 1 and "no process in this container has declared its health within" in nothing.stdout
    spawn(["shared.cli", "router", "--listen", endpoint], env=env, name="own_router")   # `trepang router`
    servo = spawn(["services.fuzzy_servo.service"], env=env)
    wait_until(lambda: {i["service"] for i in identities(folder)} == {"router", "fuzzy_servo"}, 30,
               message="the router's and the servo's identities")
    router_identity = next(i for i in identities(folder) if i["service"] == "router")
    assert router_identity["connect"] == [endpoint]

    result = health(env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"fuzzy_servo: alive on vehicle {vehicle}" in result.stdout and "router: answering" in result.stdout

    servo.send_signal(signal.SIGKILL)   # no chance to withdraw: its file stays, its process is gone
    servo.wait(timeout=5)
    assert {i["service"] for i in identities(folder)} == {"router", "fuzzy_servo"}
    result = health(env=env)
    assert result.returncode == 0 and "fuzzy_servo" not in result.stdout
    assert {i["service"] for i in identities(folder)} == {"router"}


def test_a_stopped_service_withdraws_its_identity(spawn, service_env, tmp_path):
    folder = tmp_path / "health"
    env = dict(service_env, TREPANG_HEALTH_DIR=str(folder))
    servo = spawn(["services.fuzzy_servo.service"], env=env)
    wait_until(lambda: identities(folder), 30, message="the servo's identity")
    servo.send_signal(signal.SIGTERM)
    assert servo.wait(timeout=5) == 0
    assert identities(folder) == []
    result = health(env=env, timeout_s=1)
    assert result.returncode == 1 and "no process in this container has declared its health within 1 s" in result.stdout


def test_a_check_begun_before_the_service_declares_waits_for_it(spawn, service_env, tmp_path, vehicle):
    """A container's first HEALTHCHECK may start while its service still loads: it waits."""
    env = dict(service_env, TREPANG_HEALTH_DIR=str(tmp_path / "health"))
    check = subprocess.Popen([sys.executable, "-m", "shared.cli", "health", "--timeout", "40"], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        spawn(["services.fuzzy_servo.service"], env=env)
        out, _ = check.communicate(timeout=60)
    finally:
        if check.poll() is None:
            check.kill()
    assert check.returncode == 0 and f"fuzzy_servo: alive on vehicle {vehicle}" in out, out
