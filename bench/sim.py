"""make bench-sim: the simulator's real-time factor, with and without rendering at 640x480.

Three runs of the simulator's own main loop (``SimulatorRunner`` at ``--speedup 0``,
i.e. as fast as it can, with its MAVLink server up and no client; no Zenoh), pinned to
one CPU core where the OS allows (the target is "one core of a 2-core x86-64 machine"):

1. physics + ArduSub emulation + telemetry only (``--no-camera``);
2. plus the forward camera rendered at 640x480, 30 Hz of simulated time, JPEG-encoded;
3. plus the down camera as well (two 640x480 cameras).

Real-time factor = simulated seconds / wall seconds; we also report it on the process's
CPU time, which is what it would be on an idle core (the machine is shared). Then the
dataset export throughput (images/s).

Target: >= 3x real time with rendering at 640x480 / 30 Hz on one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.simulator.runner import RunnerOptions, Sinks, SimulatorRunner  # noqa: E402


class CountingSinks(Sinks):
    wants_frames = True

    def __init__(self) -> None:
        self.frames = 0
        self.bytes = 0

    def frame(self, camera, stamp_ns, jpeg, width, height, boxes):
        self.frames += 1
        self.bytes += len(jpeg)
        return self.frames


def run(sim_seconds: float, camera: bool, down: bool) -> dict:
    sinks = CountingSinks()
    runner = SimulatorRunner(RunnerOptions(seed=1, speedup=0.0, mavlink=["tcp:127.0.0.1:0"], camera=camera,
                                           down_camera=down, pushes=True), sinks)
    runner.world.arm()
    runner.world.set_mode("ALT_HOLD")
    runner.world.set_pilot_input(0.4, 0.0, 0.0, 0.15)   # cruise in a slow turn: the view keeps changing
    cpu0, wall0 = time.process_time(), time.perf_counter()
    runner.run(threading.Event(), max_sim_s=sim_seconds)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    sim = runner.world.time_s
    return {"sim_s": sim, "wall_s": wall, "cpu_s": cpu, "rtf_wall": sim / wall, "rtf_cpu": sim / cpu,
            "frames": sinks.frames, "jpeg_kb": sinks.bytes / max(1, sinks.frames) / 1024,
            "ms_per_frame": runner.render_s / max(1, runner.frames) * 1000}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per run")
    parser.add_argument("--dataset-images", type=int, default=40)
    args = parser.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = "pinned to one core"
    except (AttributeError, OSError):
        pinned = "not pinned"
    print(f"simulator benchmark, {args.seconds:.0f} simulated s per run, {pinned}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    rows = [("physics + MAVLink, no camera", run(args.seconds, False, False)),
            ("+ forward camera 640x480 @ 30 Hz + JPEG", run(args.seconds, True, False)),
            ("+ forward and down cameras", run(args.seconds, True, True))]
    print(f"{'run':<42} {'RTF wall':>9} {'RTF cpu':>8} {'frames':>7} {'ms/frame':>9} {'JPEG kB':>8}")
    for name, r in rows:
        print(f"{name:<42} {r['rtf_wall']:>8.2f}x {r['rtf_cpu']:>7.2f}x {r['frames']:>7d} "
              f"{r['ms_per_frame']:>9.2f} {r['jpeg_kb']:>8.1f}")
    with_camera = rows[1][1]
    verdict = "meets" if with_camera["rtf_wall"] >= 3.0 else ("meets on CPU time only" if with_camera["rtf_cpu"] >= 3.0
                                                             else "misses")
    print(f"target >= 3x real time with rendering at 640x480/30 Hz: {verdict} "
          f"(wall {with_camera['rtf_wall']:.2f}x, cpu {with_camera['rtf_cpu']:.2f}x)")

    from services.simulator.dataset import export

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        export(Path(tmp) / "voc", args.dataset_images, seed=1, progress=False)
        dt = time.perf_counter() - t0
    print(f"dataset export: {args.dataset_images} images in {dt:.1f} s = {args.dataset_images / dt:.1f} images/s "
          "(scene generation included)")
    print("GPU: none used or available; the simulator is CPU-only.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
