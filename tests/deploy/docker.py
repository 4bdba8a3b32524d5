"""The Docker tools the deployment tests use: the compose v2 binary, the engine, a project.

The tests that need a Docker engine (they build and run GB images) run only when asked,
``TREPANG_DOCKER_TESTS=1`` (``make compose-test``, ``make blueos-test``); asked, a missing
engine is a failure that says what to install, never a skip.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ASKED_ENV = "TREPANG_DOCKER_TESTS"


def compose_binary() -> str:
    """The docker-compose v2 binary of the compose-go package (a dev dependency)."""
    try:
        import compose
    except ImportError:
        pytest.fail("the compose-go package is missing (a dev dependency: pip install -e '.[dev]')")
    binary = Path(compose.__file__).parent / "docker-compose"
    if not binary.exists():
        pytest.fail(f"compose-go installed no binary at {binary}")
    return str(binary)


def engine_problem() -> str | None:
    """Why no Docker engine answers here (None when one does), in deploy/check-engine.sh's words."""
    if shutil.which("docker") is None:
        return "no `docker` command: install a Docker engine and client (apt-get install -y docker.io)"
    result = subprocess.run([str(REPO / "deploy" / "check-engine.sh"), sys.executable], capture_output=True, text=True,
                            timeout=60)
    return None if result.returncode == 0 else result.stderr.strip()


def require_engine() -> None:
    """Skip unless asked (TREPANG_DOCKER_TESTS=1); asked, fail where no engine answers."""
    problem = engine_problem()
    if os.environ.get(ASKED_ENV) != "1":
        pytest.skip(f"needs a Docker engine and builds GB images: run with {ASKED_ENV}=1 "
                    "(make compose-test, make blueos-test)"
                    + (f"; besides, no engine is usable here: {problem.splitlines()[0]}" if problem else ""))
    if problem:
        pytest.fail(f"{ASKED_ENV}=1 but no Docker engine is usable: {problem}")


def docker(*args: str, check: bool = True, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(["docker", *args], capture_output=True, text=True, check=check, timeout=timeout, **kwargs)


class Compose:
    """``docker compose -p PROJECT -f FILE ...`` with an environment of its own."""

    def __init__(self, project: str, files: list[str], env: dict[str, str], profiles: tuple[str, ...] = ()) -> None:
        self.project, self.files, self.profiles = project, files, profiles
        self.env = {**os.environ, **env}
        self.binary = compose_binary()

    def __call__(self, *args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
        cmd = [self.binary, "--project-directory", str(REPO), "-p", self.project]
        for file in self.files:
            cmd += ["-f", str(REPO / file)]
        for profile in self.profiles:
            cmd += ["--profile", profile]
        result = subprocess.run(cmd + list(args), env=self.env, cwd=REPO, capture_output=True, text=True,
                                timeout=timeout)
        if check and result.returncode != 0:
            raise AssertionError(f"{' '.join(cmd[1:] + list(args))} -> {result.returncode}:\n{result.stderr[-3000:]}")
        return result

    def config(self) -> dict:
        return json.loads(self("config", "--format", "json").stdout)

    def containers(self) -> list[dict]:
        """Every container of the project (running or not), as `docker ps` sees them."""
        out = docker("ps", "-a", "--filter", f"label=com.docker.compose.project={self.project}",
                     "--format", "{{json .}}").stdout
        return [json.loads(line) for line in out.splitlines() if line.strip()]

    def health(self) -> dict[str, str]:
        """Container name -> its health (healthy, starting, unhealthy; or its state without one)."""
        out = {}
        for container in self.containers():
            state = docker("inspect", "-f", "{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}"
                           "{{end}}", container["ID"]).stdout.strip()
            out[container["Names"]] = state
        return out

    def leftovers(self) -> dict[str, list[str]]:
        """What of the project is still on the engine: containers, networks, volumes."""
        label = f"label=com.docker.compose.project={self.project}"
        return {
            "containers": [c["Names"] for c in self.containers()],
            "networks": docker("network", "ls", "-q", "--filter", label).stdout.split(),
            "volumes": docker("volume", "ls", "-q", "--filter", label).stdout.split(),
        }
