"""Gaze encoder benchmark (`make bench-gaze-encoder`): can paper 000's encoder keep camera rate
on the vehicle's CPU while the rest of the stack runs?

1. **In-process**: one frame through the model (JPEG decode, resize, ResNet18, head), 1 and
   2 torch threads: frames/s and latency p50/p99, nothing else running but this process.
2. **The service with the stack**: a Trepang router; the stack on vehicle ``benchstack``
   (simulator rendering its camera, vehicle gateway, control plane, detector, fuzzy servo,
   recorder, gaze tracker with the simulated operator), so the CPU is shared as on a vehicle;
   the gaze encoder service on vehicle ``benchenc``, fed by this script's camera publisher at
   ``--hz`` (rendered simulator frames, stamped when published) and telemetry at 10 Hz.
   Measured over ``--seconds`` after a warm-up: ``gaze/features`` per second, the latency from
   the frame's stamp to the feature's arrival here (p50/p99), frames the service dropped as
   stale (latest frame wins), the service's CPU and the load average.

Targets: 15 features/s or more with the stack running, feature latency p99 under 100 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import verdict, wait_for_model  # noqa: E402

TARGET_HZ = 15.0
TARGET_P99_MS = 100.0
STACK = ["simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo", "recorder", "gaze_tracker"]
DEFAULT_MODEL = REPO / "services/gaze_encoder/models/default.pt"


def render_jpegs(workdir: Path, n: int, seed: int) -> list[bytes]:
    """``n`` simulator frames (640 x 480 JPEG) of random scenes (`trepang sim dataset`)."""
    out = workdir / "frames"
    subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(out), "--images", str(n),
                    "--seed", str(seed), "--split", "0,0,1"], check=True, cwd=REPO, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return [p.read_bytes() for p in sorted((out / "JPEGImages").glob("*.jpg"))]


def in_process(model: Path, jpegs: list[bytes], threads: int, frames: int = 60) -> dict:
    import torch

    from services.gaze_encoder.inference import GazeEncoder
    from shared.jpeg import decode_image

    torch.set_num_threads(threads)
    encoder = GazeEncoder(model, "cpu")
    for data in jpegs[:3]:
        encoder.encode(decode_image(data, "rgb"))
    times = []
    for i in range(frames):
        start = time.perf_counter()
        encoder.encode(decode_image(jpegs[i % len(jpegs)], "rgb"))
        times.append((time.perf_counter() - start) * 1000.0)
    t = np.asarray(times)
    return {"threads": threads, "fps": 1000.0 / t.mean(), "p50_ms": float(np.percentile(t, 50)),
            "p99_ms": float(np.percentile(t, 99))}


def _stack_env(state_dir: str) -> dict[str, str]:
    from missions.demo import STACK_ENV
    from shared.launcher import free_port

    mavlink_port = free_port()
    return {**STACK_ENV, "TREPANG_STATE_DIR": state_dir, "TREPANG_CONTROL_PLANE_PORT": str(free_port()),
            "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink_port}"]),
            "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink_port}",
            "TREPANG_GAZE_TRACKER_SOURCE": "sim", "TREPANG_LOG_LEVEL": "WARNING"}


def _publish(bus, jpegs: list[bytes], hz: float, stop: threading.Event, sent: list) -> None:
    from shared import topics
    from shared.schemas import ImageHeader, Telemetry

    camera, telemetry = bus.publisher(topics.CAMERA_FORWARD), bus.publisher(topics.TELEMETRY)
    t0, i = time.monotonic(), 0
    while not stop.is_set():
        header = ImageHeader(width=640, height=480, stamp_ns=time.time_ns())
        camera.put_image(header, jpegs[i % len(jpegs)])
        sent.append(header.stamp_ns)
        if i % max(1, round(hz / 10)) == 0:
            telemetry.put(Telemetry(depth_m=3.0, stamp_ns=time.time_ns()))
        i += 1
        time.sleep(max(0.0, t0 + i / hz - time.monotonic()))


def with_stack(model: Path, jpegs: list[bytes], hz: float, seconds: float, warmup_s: float, stack: bool) -> dict:
    from shared import topics
    from shared.bus import open_bus
    from shared.launcher import Launcher, free_port
    from shared.registry import discover
    from shared.settings import BusSettings

    specs = discover()
    state_dir = tempfile.mkdtemp(prefix="trepang-bench-gaze-encoder-")
    router = f"tcp/127.0.0.1:{free_port()}"
    env = _stack_env(state_dir)
    stack_launcher = Launcher([specs[n] for n in (STACK if stack else [])], router, env=env, vehicle="benchstack",
                              quiet=True)
    encoder_env = {**env, "TREPANG_GAZE_ENCODER_MODEL": str(model), "TREPANG_GAZE_ENCODER_THREADS": "1"}
    encoder_launcher = Launcher([specs["gaze_encoder"]], router, start_router=False, env=encoder_env,
                                vehicle="benchenc", quiet=True)
    got: list[tuple[int, int]] = []
    stats: list = []
    stop, sent = threading.Event(), []
    bus = None
    stack_launcher.start()
    try:
        encoder_launcher.start()
        bus = open_bus(BusSettings(connect=[router]), "benchenc", "bench")
        bus.subscribe(topics.GAZE_FEATURES, lambda f: got.append((time.time_ns(), f.frame_stamp_ns)))
        bus.subscribe(topics.STATS, stats.append, "gaze_encoder", "*")
        wait_for_model(stats, "the gaze encoder", 180)
        publisher = threading.Thread(target=_publish, args=(bus, jpegs, hz, stop, sent), daemon=True)
        publisher.start()
        time.sleep(warmup_s)
        got.clear()
        before = stats[-1].detail
        start_ns, cpu_from = time.time_ns(), len(stats)
        time.sleep(seconds)
        end_ns = time.time_ns()
        load = os.getloadavg()
        stop.set()
        publisher.join(5)
        time.sleep(1.0)
        after = stats[-1].detail
        cpu = [s.cpu_pct for s in stats[cpu_from:]]
    finally:
        if bus is not None:
            bus.close()
        encoder_launcher.stop()
        stack_launcher.stop()
    window = [(r, f) for r, f in got if start_ns <= f <= end_ns]
    lat = (np.array([r - f for r, f in window]) / 1e6) if window else np.array([np.nan])
    published = sum(1 for s in sent if start_ns <= s <= end_ns)
    return {"stack": stack, "hz": hz, "seconds": seconds, "published": published, "features": len(window),
            "features_per_s": len(window) / seconds, "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_p99_ms": float(np.percentile(lat, 99)), "latency_max_ms": float(np.max(lat)),
            "dropped_stale": int(after.get("dropped_stale", 0)) - int(before.get("dropped_stale", 0)),
            "cpu_pct_mean": float(np.mean(cpu)) if cpu else float("nan"), "load_avg": list(load)}


def report(rows_in: list[dict], rows_service: list[dict], model: Path) -> tuple[str, bool]:
    lines = [f"Model: `{model}`.", "", "| in-process | frames/s | p50 ms | p99 ms |", "|---|---|---|---|"]
    lines += [f"| {r['threads']} thread(s) | {r['fps']:.1f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} |" for r in rows_in]
    lines += ["", "| service | camera Hz | features/s | latency p50 / p99 / max ms | stale drops | service CPU % "
              "| load average | rate | p99 |", "|---|---|---|---|---|---|---|---|---|"]
    ok = True
    for r in rows_service:
        rate_ok = r["features_per_s"] >= min(TARGET_HZ, r["hz"]) * 0.98   # 2 %: the window's edges
        p99_ok = r["latency_p99_ms"] < TARGET_P99_MS
        if r["stack"]:
            ok &= rate_ok and p99_ok
        lines.append(f"| {'with the stack' if r['stack'] else 'alone'} | {r['hz']:g} | {r['features_per_s']:.1f} | "
                     f"{r['latency_p50_ms']:.1f} / {r['latency_p99_ms']:.1f} / {r['latency_max_ms']:.1f} | "
                     f"{r['dropped_stale']} | {r['cpu_pct_mean']:.0f} | {r['load_avg'][0]:.2f} | "
                     f"{verdict(rate_ok)} | {verdict(p99_ok)} |")
    return "\n".join(lines), ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="gaze-model checkpoint (default: the shipped one)")
    parser.add_argument("--hz", default="15,30", help="camera rates of the service runs, comma-separated")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured window per service run")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds of camera before the window")
    parser.add_argument("--no-alone", action="store_true", help="skip the service run without the stack")
    parser.add_argument("--json", type=Path, help="figures as JSON (default: runs/bench-gaze-encoder-<time>/results.json)")
    args = parser.parse_args(argv)
    if not args.model.exists():
        print(f"[bench] no gaze model at {args.model}: train and ship one (docs/gaze_encoder.md)", file=sys.stderr)
        return 2
    args.json = args.json or REPO / "runs" / time.strftime("bench-gaze-encoder-%Y%m%d-%H%M%S") / "results.json"
    args.json.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        print("[bench] rendering 40 simulator frames")
        jpegs = render_jpegs(Path(tmp), 40, seed=11)
    rows_in = [in_process(args.model, jpegs, threads) for threads in (1, 2)]
    for r in rows_in:
        print(f"[bench] in-process, {r['threads']} thread(s): {r['fps']:.1f} fps, p99 {r['p99_ms']:.1f} ms")
    rows_service = []
    runs = [(float(h), True) for h in args.hz.split(",") if h] + ([] if args.no_alone else [(float(args.hz.split(",")[0]), False)])
    for hz, stack in runs:
        r = with_stack(args.model, jpegs, hz, args.seconds, args.warmup, stack)
        rows_service.append(r)
        print(f"[bench] service {'with the stack' if stack else 'alone'} at {hz:g} Hz: {r['features_per_s']:.1f} "
              f"features/s, p99 {r['latency_p99_ms']:.1f} ms, {r['dropped_stale']} stale drops, "
              f"load {r['load_avg'][0]:.2f}")
    table, ok = report(rows_in, rows_service, args.model)
    print("\n" + table)
    args.json.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "cpu_count": os.cpu_count(),
                                     "in_process": rows_in, "service": rows_service, "met": ok}, indent=2))
    print(f"\n[bench] results in {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
