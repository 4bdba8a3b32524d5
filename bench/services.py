"""make bench-services: start time and idle memory of every service.

For each discovered service: the time from process start until its liveliness
token is visible on the bus (what a supervisor or the control plane can rely
on), and its resident memory after idling for a few seconds. Target:
a service that runs no neural network starts in under 2 s and idles under
150 MB RSS. Services that run a model are listed for information.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.bus import open_bus  # noqa: E402
from shared.launcher import free_port  # noqa: E402
from shared.registry import discover  # noqa: E402
from shared.settings import BusSettings  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--idle", type=float, default=4.0, help="seconds to idle before reading RSS")
    parser.add_argument("--only", nargs="+", help="these services only")
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "shared.router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    bus = open_bus(BusSettings(connect=[endpoint]), "benchsvc", "bench")
    rows = []
    try:
        with tempfile.TemporaryDirectory() as state:
            for spec in discover().values():
                if args.only and spec.name not in args.only:
                    continue
                env = dict(os.environ, TREPANG_VEHICLE="benchsvc", TREPANG_BUS__CONNECT=json.dumps([endpoint]),
                           TREPANG_STATE_DIR=state, TREPANG_CONTROL_PLANE_PORT=str(free_port()),
                           TREPANG_CONTROL_PLANE_TOKEN="bench")
                started = time.monotonic()
                proc = subprocess.Popen([sys.executable, "-m", spec.module, *spec.args], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                ready = None
                while time.monotonic() - started < 60 and proc.poll() is None:
                    if bus.alive(spec.name, timeout_s=0.2):
                        ready = time.monotonic() - started
                        break
                time.sleep(args.idle)
                rss = None
                if proc.poll() is None:
                    rss = psutil.Process(proc.pid).memory_info().rss / 2**20
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                rows.append((spec, ready, rss, proc.returncode))
    finally:
        bus.close()
        router.terminate()
        router.wait()
    print(f"{'service':<18}{'model':>6}{'start s':>9}{'idle RSS MB':>13}  verdict")
    misses = 0
    for spec, ready, rss, code in rows:
        lean = not spec.uses_torch
        ok = ready is not None and ready < 2.0 and rss is not None and rss < 150
        verdict = ("met" if ok else "MISSED") if lean else "(runs a model: no target)"
        misses += lean and not ok
        start = f"{ready:.2f}" if ready is not None else "never"
        mem = f"{rss:.0f}" if rss is not None else "exited"
        print(f"{spec.name:<18}{'yes' if spec.uses_torch else 'no':>6}{start:>9}{mem:>13}  {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
