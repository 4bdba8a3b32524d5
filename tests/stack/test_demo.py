"""`make demo` flies its mission on the simulator and says so."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from tests.stack.conftest import REPO

pytestmark = pytest.mark.slow


def test_demo_mission_succeeds_in_under_two_minutes():
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", "import sys, argparse; from shared import demo; "
                           "sys.exit(demo.main(argparse.Namespace(timeout=110.0)))"],
                          cwd=REPO, capture_output=True, text=True, timeout=150)
    took = time.monotonic() - started
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "result: SUCCESS" in out
    for phase in ("arm: armed", "hybrid 2.0 m: holding", "forward 5 m: travelled", "turn 90 deg: heading",
                  "disarm: disarmed"):
        assert phase in out, phase
    assert took < 120, f"the demo took {took:.0f} s"
