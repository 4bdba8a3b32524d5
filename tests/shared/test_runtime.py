"""The service runtime in real processes: health, logs on the bus, stop on signals, --help."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from shared import schemas as s, topics as t
from tests.helpers import wait_until


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_stops_within_2_s_and_its_health_token_goes(spawn, make_bus, sig):
    watcher = make_bus("watcher")
    logs = []
    watcher.subscribe(t.LOG, logs.append)
    proc = spawn(["tests.shared.echo_peer"])
    wait_until(lambda: watcher.alive("echo", timeout_s=0.3), 15, message="health token")
    wait_until(lambda: any("started" in r.message for r in logs), 5, message="start log on the bus")
    record = next(r for r in logs if "started" in r.message)
    assert record.level == s.LogLevel.INFO and record.name == "trepang.echo"
    started = time.monotonic()
    proc.send_signal(sig)
    proc.wait(timeout=5)
    elapsed = time.monotonic() - started
    assert elapsed < 2.0, f"took {elapsed:.2f} s to stop"
    assert proc.returncode == 0
    wait_until(lambda: watcher.alive("echo", timeout_s=0.3) == [], 5, message="token gone")


def test_publishes_stats_once_a_second(spawn, make_bus):
    watcher = make_bus("watcher")
    stats = []
    watcher.subscribe(t.STATS, stats.append)
    spawn(["tests.shared.echo_peer"])
    wait_until(lambda: len(stats) >= 2, 10, message="two stats messages")
    assert stats[0].service == "echo" and stats[0].rss_mb > 10 and stats[0].pid > 0
    gap = (stats[1].stamp_ns - stats[0].stamp_ns) / 1e9
    assert 0.8 < gap < 1.5


def test_help_lists_settings_with_their_variables():
    out = subprocess.run([sys.executable, "-m", "services.control_plane.service", "--help"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0
    assert "TREPANG_CONTROL_PLANE_PORT" in out.stdout and "TREPANG_BUS" in out.stdout


def test_bad_settings_exit_with_a_clear_message(service_env):
    env = dict(service_env, TREPANG_CONTROL_PLANE_PORT="not-a-port")
    out = subprocess.run([sys.executable, "-m", "services.control_plane.service"], env=env,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "bad settings" in out.stderr and "port" in out.stderr


def test_no_router_is_a_clear_error(service_env):
    env = dict(service_env, TREPANG_BUS__CONNECT='["tcp/127.0.0.1:1"]', TREPANG_BUS__CONNECT_TIMEOUT_S="0.5")
    out = subprocess.run([sys.executable, "-m", "tests.shared.echo_peer"], env=env, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 3 and "Is the router running?" in out.stderr


def test_service_options_from_the_command_line_win_over_the_environment(spawn, make_bus, vehicle):
    target = f"{vehicle}cli"
    spawn(["tests.shared.echo_peer", "--out-vehicle", target], env={"TREPANG_ECHO_OUT_VEHICLE": "ignored"})
    watcher, receiver = make_bus("watcher"), make_bus("receiver", vehicle=target)
    got = []
    receiver.subscribe(t.CMD_PILOT, got.append)
    wait_until(lambda: watcher.alive("echo", timeout_s=0.3), 15)
    time.sleep(0.3)
    watcher.publish(t.CMD_PILOT, s.Command(yaw=0.5))
    wait_until(lambda: got, 5, message="echo on the vehicle given by --out-vehicle")
    out = subprocess.run([sys.executable, "-m", "tests.shared.echo_peer", "--help"], capture_output=True,
                         text=True, timeout=30)
    assert "--out-vehicle" in out.stdout and "TREPANG_ECHO_OUT_VEHICLE" in out.stdout
