"""Scene geometry from the command line and the settings: seabed depth, cage size, start depth or altitude."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from shared.launcher import free_port
from services.simulator.runner import SimulatorRunner
from services.simulator.service import SimulatorSettings, options_from_settings

REPO = Path(__file__).resolve().parents[2]


def trepang_sim(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``trepang sim ARGS --no-bus --no-camera`` until it says it is ready (or fails), then stopped."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    argv = [sys.executable, "-m", "shared.cli", "sim", *args, "--no-bus", "--no-camera",
            "--mavlink", f"tcp:127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if "simulator ready" in line:
                proc.terminate()
        proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, "".join(lines))


def test_trepang_sim_takes_the_seabed_depth_cage_size_and_start_depth():
    run = trepang_sim("--seed", "5", "--seabed-depth", "11.5", "--cage-size", "9", "--start-depth", "4")
    assert "at depth 4.00 m over a 11.50 m seabed in a 9 m cage" in run.stdout, run.stdout
    run = trepang_sim("--seed", "5", "--seabed-depth", "11.5", "--start-altitude", "7")
    assert "at depth 4.50 m over a 11.50 m seabed in a 15 m cage" in run.stdout, run.stdout


@pytest.mark.parametrize("args, message", [
    (("--seabed-depth", "5", "--start-depth", "9"), "into the seabed (5.00 m deep)"),
    (("--start-depth", "2", "--start-altitude", "1"), "not allowed with argument --start-depth"),
])
def test_trepang_sim_refuses_impossible_geometry_clearly(args, message):
    run = trepang_sim(*args)
    assert run.returncode == 2 and message in run.stdout, run.stdout
    assert "Traceback" not in run.stdout


@pytest.mark.parametrize("fields, message", [
    (dict(seabed_depth_m=5.0, start_altitude_m=6.0), "above the surface"),
    (dict(seabed_depth_m=5.0, start_altitude_m=0.1), "into the seabed"),
    (dict(start_depth_m=-1.0), "greater than or equal to 0"),
    (dict(seabed_depth_m=0.1), "greater than or equal to 0.5"),
    (dict(cage_size_m=50.0), "less than or equal to 30"),
    (dict(start_depth_m=2.0, start_altitude_m=1.0), "not both"),
    (dict(seed=2, start_depth_m=8.0), "into the seabed"),   # the seabed drawn from the seed is checked too
])
def test_settings_refuse_impossible_geometry(fields, message):
    with pytest.raises(ValidationError, match=message):
        SimulatorSettings(**fields)


def test_settings_carry_the_geometry_to_the_world():
    settings = SimulatorSettings(seed=2, seabed_depth_m=7.0, cage_size_m=6.0, start_depth_m=1.0, camera=False,
                                 mavlink=[f"tcp:127.0.0.1:{free_port()}"], boot_banner="")
    runner = SimulatorRunner(options_from_settings(settings))
    try:
        world = runner.world
        assert world.scene.floor_depth_m == 7.0 and world.pose.depth == 1.0
        assert [s.offset for s in world.surfaces] == [3.0, 3.0, 3.0, 3.0, 7.0]
    finally:
        runner.close()
    assert SimulatorSettings(start_altitude_m=6.0, seabed_depth_m=20.0).start_altitude_m == 6.0   # no 3.5 m cap
