"""`trepang up` as a real process tree: restarts, clean stop, lean children."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from shared.launcher import free_port
from shared.registry import discover
from tests.helpers import wait_until


def _children(proc: subprocess.Popen) -> dict[str, psutil.Process]:
    found = {}
    for child in psutil.Process(proc.pid).children():
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "shared.router" in cmd:
            found["router"] = child
        elif "services.control_plane.service" in cmd:
            found["control_plane"] = child
    return found


@pytest.fixture
def launcher(tmp_path):
    env = dict(os.environ, TREPANG_CONTROL_PLANE_PORT=str(free_port()), TREPANG_STATE_DIR=str(tmp_path),
               TREPANG_CONTROL_PLANE_TOKEN="t")
    log = open(tmp_path / "up.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "up", "--only", "control_plane",
                             "--router-port", "0", "--status-interval", "0.5"],
                            env=env, stdout=log, stderr=subprocess.STDOUT)
    proc.log = tmp_path / "up.log"
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    log.close()


def test_kill_9_child_is_restarted_and_sigterm_stops_all_within_3_s(launcher):
    kids = wait_until(lambda: len(_children(launcher)) == 2 and _children(launcher), 20, message="2 children")
    first = kids["control_plane"].pid
    os.kill(first, signal.SIGKILL)
    restarted = wait_until(lambda: (c := _children(launcher).get("control_plane")) and c.pid != first and c, 15,
                           message="control_plane restarted")
    assert "restarting in" in launcher.log.read_text()
    wait_until(lambda: "control_plane     running" in launcher.log.read_text().split("restarting in")[-1], 10)
    everyone = list(_children(launcher).values())
    started = time.monotonic()
    launcher.send_signal(signal.SIGTERM)
    launcher.wait(timeout=5)
    gone, alive = psutil.wait_procs(everyone, timeout=max(0.1, 3.0 - (time.monotonic() - started)))
    assert not alive, f"still running after 3 s: {alive}"
    assert time.monotonic() - started < 3.0
    assert restarted.pid in [p.pid for p in gone]


def test_children_die_with_a_killed_launcher(launcher):
    kids = wait_until(lambda: len(_children(launcher)) == 2 and _children(launcher), 20)
    launcher.kill()
    launcher.wait()
    gone, alive = psutil.wait_procs(list(kids.values()), timeout=3)
    assert not alive, "children outlived a kill -9 of the launcher"


def test_status_shows_rss_and_cpu_and_lean_services_stay_lean(launcher):
    kids = wait_until(lambda: len(_children(launcher)) == 2 and _children(launcher), 20)
    wait_until(lambda: "control_plane     running" in launcher.log.read_text(), 10)
    time.sleep(1.5)
    line = [row for row in launcher.log.read_text().splitlines() if row.startswith("control_plane     running")][-1]
    rss_mb = float(line.split()[-2])
    assert rss_mb < 150, line
    maps = open(f"/proc/{kids['control_plane'].pid}/maps").read()
    assert "libtorch" not in maps, "a service without a model loaded torch"


def test_services_without_a_model_never_import_torch():
    for spec in discover().values():
        if spec.uses_torch:
            continue
        code = (f"import sys, importlib; importlib.import_module({spec.module!r}); "
                "sys.exit(1 if 'torch' in sys.modules else 0)")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, f"{spec.module} imports torch: {result.stderr[-500:]}"


def test_the_trepang_command_line_is_built_without_torch():
    code = "import sys; from shared.cli import build_parser; build_parser(); sys.exit(1 if 'torch' in sys.modules else 0)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, "building `trepang --help` imported torch"


def test_unknown_service_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "shared.cli", "up", "--only", "warp_drive"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode != 0 and "unknown service 'warp_drive'" in out.stderr


def test_the_router_it_starts_listens_where_told_and_the_services_join_it(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, TREPANG_STATE_DIR=str(tmp_path), TREPANG_VEHICLE="listentest")
    with open(tmp_path / "up.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "up", "--only", "fuzzy_servo",
                                 "--router-listen", endpoint], env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            def alive() -> bool:
                return subprocess.run([sys.executable, "-m", "shared.cli", "health", "fuzzy_servo", "--router",
                                       endpoint, "--vehicle-id", "listentest", "--timeout", "1"],
                                      capture_output=True, timeout=30).returncode == 0
            wait_until(alive, 40, interval=0.2, message=f"the servo alive through the router on {endpoint}")
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)
    assert f"router {endpoint}" in (tmp_path / "up.log").read_text()
