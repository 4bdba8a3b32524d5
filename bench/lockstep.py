"""How stale the detector's answers are, in simulated time, with and without the simulator's lockstep.

Setup (real processes): a Zenoh router, the simulator (rendered camera at ``--camera-hz``,
``--speedup K``) and the shipped detector, started by the launcher. For each Detections
message this process computes its **answer lag**: the stamp of the newest camera frame it
has received minus the stamp of the frame the detections describe (simulated seconds): how
far the world has moved on when the servo reads them. It reports the lag's p50 / p95 / max,
the simulated time covered, and the simulator's own lockstep stats (pauses, time waiting).

Run once with lockstep off and once on (``--lockstep``); with a CPU hog beside it to see a
loaded machine (``python3 -c 'while True: pass' &``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared import topics  # noqa: E402
from shared.bus import open_bus  # noqa: E402
from shared.launcher import Launcher, free_port  # noqa: E402
from shared.registry import discover  # noqa: E402
from shared.settings import BusSettings  # noqa: E402


def measure(lockstep: bool, seconds: float, speedup: float, camera_hz: float) -> dict:
    specs = discover()
    router = f"tcp/127.0.0.1:{free_port()}"
    env = {"TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{free_port()}"]),
           "TREPANG_SIMULATOR_CAMERA_HZ": str(camera_hz), "TREPANG_DETECTOR_THREADS": "1"}
    vehicle = f"bench{free_port()}"
    launcher = Launcher([specs["simulator"], specs["detector"]], router, env=env, vehicle=vehicle, quiet=True,
                        speedup=speedup, lockstep=lockstep, output=open("/dev/null", "w"))
    launcher.start()
    bus = open_bus(BusSettings(connect=[router]), vehicle, "bench-lockstep")
    lock = threading.Lock()
    newest = {"frame_s": None}
    lags: list[float] = []
    sim_stats: list[dict] = []

    def on_frame(header, data) -> None:
        with lock:
            newest["frame_s"] = header.stamp_ns / 1e9

    def on_detections(det) -> None:
        with lock:
            if newest["frame_s"] is not None:
                lags.append(newest["frame_s"] - det.image_stamp_ns / 1e9)

    bus.subscribe(topics.CAMERA_FORWARD, on_frame)
    bus.subscribe(topics.DETECTIONS, on_detections)
    bus.subscribe(topics.STATS, lambda s: sim_stats.append(s.detail) if s.service == "simulator" else None)
    try:
        deadline = time.monotonic() + 180
        while len(lags) < 20 and time.monotonic() < deadline:   # the detector loads its model first
            time.sleep(0.2)
        with lock:
            lags.clear()
        first = sim_stats[-1] if sim_stats else {}
        time.sleep(seconds)
        with lock:
            got = list(lags)
        last = sim_stats[-1] if sim_stats else {}
    finally:
        bus.close()
        launcher.stop()
    sim_s = last.get("sim_time_s", 0.0) - first.get("sim_time_s", 0.0)
    ls0, ls1 = first.get("lockstep") or {}, last.get("lockstep") or {}
    return {
        "lockstep": lockstep, "speedup": speedup, "camera_hz": camera_hz, "answers": len(got),
        "answers_per_wall_s": round(len(got) / seconds, 1),
        "lag_p50_s": round(float(np.percentile(got, 50)), 3) if got else None,
        "lag_p95_s": round(float(np.percentile(got, 95)), 3) if got else None,
        "lag_max_s": round(max(got), 3) if got else None,
        "real_time_factor": round(sim_s / seconds, 2),
        "pauses": ls1.get("pauses", 0) - ls0.get("pauses", 0) if ls1 else None,
        "wait_fraction": round((ls1.get("wait_s", 0) - ls0.get("wait_s", 0)) / seconds, 3) if ls1 else None,
        "longest_pause_s": ls1.get("longest_pause_s") if ls1 else None,
        "free_runs": ls1.get("free_runs") if ls1 else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="wall seconds measured per run (default 30)")
    parser.add_argument("--speedup", type=float, default=1.0)
    parser.add_argument("--camera-hz", type=float, default=30.0)
    parser.add_argument("--lockstep", choices=["off", "on", "both"], default="both")
    args = parser.parse_args(argv)
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.lockstep]
    for mode in modes:
        print(json.dumps(measure(mode, args.seconds, args.speedup, args.camera_hz)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
