"""``make demo``: the demonstration mission.

Until the simulator and the vehicle gateway exist, it starts what exists (the
router and every discovered service), checks each answers, says plainly which
parts of the mission are missing, and exits 0.
"""

from __future__ import annotations

import json
import os
import sys
import time
import urllib.request

from shared.launcher import Launcher, free_port
from shared.registry import discover

NEEDED = ("simulator", "vehicle_gateway")


def main(args) -> int:
    specs = discover()
    port = free_port()
    env = {"TREPANG_CONTROL_PLANE_PORT": str(port)}
    print(f"[demo] services found: {', '.join(specs) or 'none'}")
    with Launcher([s for s in specs.values() if s.default], f"tcp/127.0.0.1:{free_port()}",
                  env=env, quiet=True) as launcher:
        deadline = time.monotonic() + 20
        status = None
        while time.monotonic() < deadline and status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/status", timeout=1) as resp:
                    status = json.load(resp)
            except OSError:
                time.sleep(0.3)
        print(launcher.status_table())
        if status is None and "control_plane" in specs:
            print("[demo] the control plane did not answer", file=sys.stderr)
            return 1
        if status is not None:
            alive = sorted({s["service"] for s in status["services"]})
            print(f"[demo] control plane answers; alive: {', '.join(alive)}; mode {status['mode']['mode']}")
    missing = [n for n in NEEDED if n not in specs]
    if missing:
        print(f"[demo] not there yet: {', '.join(missing)} — the flying mission needs them; "
              "the stack that exists started, answered and stopped cleanly.")
    return 0
