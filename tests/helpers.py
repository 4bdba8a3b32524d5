"""Helpers shared by the tests (fixtures are in conftest.py)."""

from __future__ import annotations

import json
import socket
import time
from typing import Callable, TypeVar

import httpx

T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout: float = 10.0, interval: float = 0.05,
               message: str = "condition") -> T:
    """Poll until ``predicate()`` is truthy; return its value or fail with ``message``."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.1f} s waiting for {message} (last value {last!r})")


def wait_port(host: str, port: int, timeout: float = 10.0) -> None:
    def connectable() -> bool:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            return False

    wait_until(connectable, timeout, message=f"{host}:{port} to accept connections")


def capture_stack_env(api_port: int, mavlink_port: int, token: str, state_dir, seed: int,
                      score_threshold: str) -> dict[str, str]:
    """The environment of a whole-stack capture test: the control plane on ``api_port`` with
    ``token``, the simulator (seed, 10 Hz camera) and the gateway on one MAVLink TCP port, one
    detector thread; ``score_threshold`` lets through the boxes the servo tracks (its hysteresis)."""
    return {
        "TREPANG_CONTROL_PLANE_PORT": str(api_port),
        "TREPANG_CONTROL_PLANE_TOKEN": token,
        "TREPANG_STATE_DIR": str(state_dir),
        "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink_port}"]),
        "TREPANG_SIMULATOR_CAMERA_HZ": "10",
        "TREPANG_SIMULATOR_SEED": str(seed),
        "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink_port}",
        "TREPANG_DETECTOR_THREADS": "1",
        "TREPANG_DETECTOR_SCORE_THRESHOLD": score_threshold,
    }


def disarm_quietly(base_url: str, token: str) -> None:
    """Disarm through the API at the end of a stack test, whatever state the stack is in."""
    try:
        httpx.post(f"{base_url}/api/v1/disarm", headers={"Authorization": f"Bearer {token}"}, timeout=3)
    except httpx.HTTPError:
        pass
