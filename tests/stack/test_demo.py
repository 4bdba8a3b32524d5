"""`make demo` flies its whole mission on the simulator and says so: the hybrid leg
and turn, then autonomous capture of three organisms with the shipped
detector and rule set, with the MCAP recording and the trajectory plot."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.stack.conftest import REPO

pytestmark = pytest.mark.slow


@pytest.mark.timeout(560)
def test_demo_mission_succeeds(tmp_path):
    proc = subprocess.run([sys.executable, "-c", "import sys, argparse; from missions import demo; "
                           f"sys.exit(demo.main(argparse.Namespace(timeout=420.0, out={str(tmp_path)!r})))"],
                          cwd=REPO, capture_output=True, text=True, timeout=520)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "result: SUCCESS" in out
    assert "[demo] scene seed 0" in out and f"{'scene seed':<28}0" in out   # at the start and in the summary
    assert "time (simulated, s)" in out
    for phase in ("arm: armed", "hybrid: holding", "forward 5 m: travelled", "turn 90 deg: heading",
                  "record: recording", "autonomous capture: captured 3", "disarm: disarmed"):
        assert phase in out, phase
    recording = next(Path(tmp_path).glob("demo-*/demo.mcap"))
    plot = next(Path(tmp_path).glob("demo-*/trajectory.png"))
    assert plot.stat().st_size > 10_000
    with open(recording, "rb") as handle:
        topics = {channel.topic for channel in make_reader(handle).get_summary().channels.values()}
    assert {"trepang/demo/capture/event", "trepang/demo/cmd/servo", "trepang/demo/camera/forward"} <= topics
