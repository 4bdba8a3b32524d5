"""Live policy benchmark (`make bench-policy`): does paper 000's LSTM answer each camera frame
in time on the vehicle's CPU?

The checkpoint has the real size (512 features + depth in, 2 LSTM layers of 513, 625 classes,
the decision head) and 33 Hz steps, as the demonstrations are aligned; its weights are
randomly initialised (``services.policy.checkpoint.save_checkpoint``): the time does not depend
on what the weights learned, and no trained policy ships.

1. **In-process**: one frame through :class:`~services.policy.runner.PolicyRunner` (1 torch
   thread) at 15 Hz frame spacing, so each frame takes two LSTM steps as it does live (33 Hz
   steps, 15 Hz frames): latency p50/p99.
2. **The service**: a Trepang router and the policy service (1 torch thread) on vehicle
   ``benchpol``; this script publishes the mode (autonomous, policy controller) and
   ``gaze/features`` (512 random floats, stamped at publication) at ``--hz`` for ``--seconds``
   after a warm-up, no telemetry, so the vehicle clock is the features' stamps and the command
   answering a frame is the first one stamped with that frame's stamp. Feature-to-command latency
   = that command's arrival here minus the frame's stamp (publish, route, step, publish, route);
   the command rate is every ``cmd/policy`` received (the 25 Hz of vehicle time, and one more per
   frame); the service's own figure (arrival to publication) is from its stats.

Targets: feature-to-command p99 under 20 ms on the CPU; cmd/policy at 25 Hz or more.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import verdict, wait_for_model  # noqa: E402

TARGET_P99_MS = 20.0
TARGET_RATE_HZ = 25.0
FPS = 33.0   # paper 000 aligned the demonstrations at 33 Hz


def real_size_checkpoint(path: Path) -> Path:
    """The paper's policy with random weights: 512 + 1 inputs, 2 x 513 LSTM, 625 classes."""
    import torch

    from services.policy.checkpoint import save_checkpoint
    from services.policy.data import DepthRange
    from services.policy.discretise import AXES, AxisClusters, CommandClasses
    from services.policy.models import PolicyConfig, build_policy

    torch.manual_seed(0)
    model = build_policy(PolicyConfig(encoder="gaze", feature_dim=512, hidden=513, layers=2, classes=625))
    axis = AxisClusters(np.linspace(-0.6, 0.6, 5), np.full(5, 0.01), np.full(5, 0.2))
    save_checkpoint(path, model, CommandClasses(tuple(axis for _ in AXES)), DepthRange(0.0, 10.0), FPS, epoch=0)
    return path


def in_process(model: Path, hz: float, frames: int = 300) -> dict:
    import torch

    from services.policy.runner import PolicyRunner

    torch.set_num_threads(1)
    runner = PolicyRunner(model)
    rng = np.random.default_rng(0)
    features = rng.normal(size=(16, 512)).astype(np.float32)
    times, steps = [], []
    for i in range(frames + 10):
        start = time.perf_counter()
        out = runner.observe(i / hz, features[i % 16], 3.0)
        if i >= 10:   # warm-up
            times.append((time.perf_counter() - start) * 1000.0)
            steps.append(out.steps)
    t = np.asarray(times)
    return {"frames": frames, "steps_per_frame": float(np.mean(steps)), "p50_ms": float(np.percentile(t, 50)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max())}


def _feed(bus, hz: float, stop: threading.Event, sent: list, encoder: str) -> None:
    from shared import topics
    from shared.schemas import Controller, GazeFeatures, ModeState, OperatingMode

    features, mode = bus.publisher(topics.GAZE_FEATURES), bus.publisher(topics.MODE)
    rng = np.random.default_rng(1)
    pool = [rng.normal(size=512).round(4).tolist() for _ in range(16)]
    t0, i = time.monotonic(), 0
    while not stop.is_set():
        if i % max(1, round(hz)) == 0:
            mode.put(ModeState(mode=OperatingMode.autonomous, controller=Controller.policy, revision=1))
        stamp = time.time_ns()
        features.put(GazeFeatures(image_seq=i, frame_stamp_ns=stamp, stamp_ns=stamp, features=pool[i % 16],
                                  depth_m=3.0, depth_norm=-0.4, model=encoder))
        sent.append(stamp)
        i += 1
        time.sleep(max(0.0, t0 + i / hz - time.monotonic()))


def _answers(sent: list[int], commands: list[tuple[int, int]]) -> np.ndarray:
    """Per frame, the first command stamped with its stamp (to the float rounding of a stamp in
    seconds: under 1 us) minus the stamp, in ms."""
    by_stamp: dict[int, int] = {}
    for received, stamp in commands:
        by_stamp.setdefault(stamp // 1000, received)   # microseconds: the rounding never crosses two
    lat = []
    for stamp in sent:
        received = by_stamp.get(stamp // 1000, by_stamp.get(stamp // 1000 + 1, by_stamp.get(stamp // 1000 - 1)))
        if received is not None:
            lat.append((received - stamp) / 1e6)
    return np.asarray(lat)


def service(model: Path, hz: float, seconds: float, warmup_s: float) -> dict:
    from services.policy.checkpoint import load_checkpoint
    from shared import topics
    from shared.bus import open_bus
    from shared.launcher import Launcher, free_port
    from shared.registry import discover
    from shared.settings import BusSettings

    router = f"tcp/127.0.0.1:{free_port()}"
    env = {"TREPANG_POLICY_MODEL": str(model), "TREPANG_POLICY_THREADS": "1", "TREPANG_LOG_LEVEL": "WARNING",
           "TREPANG_STATE_DIR": tempfile.mkdtemp(prefix="trepang-bench-policy-")}
    launcher = Launcher([discover()["policy"]], router, env=env, vehicle="benchpol", quiet=True)
    commands: list[tuple[int, int]] = []
    stats: list = []
    stop, sent = threading.Event(), []
    bus = None
    launcher.start()
    try:
        bus = open_bus(BusSettings(connect=[router]), "benchpol", "bench")
        bus.subscribe(topics.CMD_POLICY, lambda c: commands.append((time.time_ns(), c.stamp_ns)))
        bus.subscribe(topics.STATS, stats.append, "policy", "*")
        wait_for_model(stats, "the policy", 120)
        # the features claim the encoder the checkpoint learned on: the service refuses others
        encoder = load_checkpoint(model).get("gaze_encoder", {}).get("model") or ""
        feeder = threading.Thread(target=_feed, args=(bus, hz, stop, sent, encoder), daemon=True)
        feeder.start()
        time.sleep(warmup_s)
        start_ns, cpu_from = time.time_ns(), len(stats)
        time.sleep(seconds)
        end_ns = time.time_ns()
        load = os.getloadavg()
        stop.set()
        feeder.join(5)
        time.sleep(1.2)
        detail = stats[-1].detail
        cpu = [s.cpu_pct for s in stats[cpu_from:]]
    finally:
        if bus is not None:
            bus.close()
        launcher.stop()
    if (detail.get("frames") or 0) < 0.95 * len(sent):
        raise SystemExit(f"the policy stepped its LSTM on {detail.get('frames')} of {len(sent)} frames (stats "
                         f"{detail}): the rest were answered neutral, and their latency is not the policy's")
    frames = [s for s in sent if start_ns <= s <= end_ns - 200_000_000]   # each with time to be answered
    lat = _answers(frames, commands)
    window = [c for c in commands if start_ns <= c[0] <= end_ns]
    return {"hz": hz, "seconds": seconds, "frames": len(frames), "answered": int(lat.size),
            "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "latency_max_ms": float(lat.max()) if lat.size else float("nan"),
            "commands_per_s": len(window) / ((end_ns - start_ns) / 1e9),
            "service_p50_ms": detail.get("latency_p50_ms"), "service_p99_ms": detail.get("latency_p99_ms"),
            "steps": detail.get("steps"), "frames_stepped": detail.get("frames"),
            "late_ticks": detail.get("late_ticks"), "cpu_pct_mean": float(np.mean(cpu)) if cpu else float("nan"),
            "load_avg": list(load)}


def report(inp: dict, svc: dict) -> tuple[str, bool]:
    p99_ok = svc["latency_p99_ms"] < TARGET_P99_MS and svc["answered"] == svc["frames"]
    rate_ok = svc["commands_per_s"] >= TARGET_RATE_HZ * 0.98   # 2 %: the window's edges
    lines = ["| in-process (1 thread) | steps a frame | p50 ms | p99 ms | max ms |", "|---|---|---|---|---|",
             f"| one frame, {FPS:g} Hz steps, 15 Hz frames | {inp['steps_per_frame']:.2f} | {inp['p50_ms']:.2f} | "
             f"{inp['p99_ms']:.2f} | {inp['max_ms']:.2f} |", "",
             "| service | features Hz | frames answered | feature-to-command p50 / p99 / max ms | in the service "
             "p50 / p99 ms | cmd/policy per s | service CPU % | load average | p99 < 20 ms | >= 25 Hz |",
             "|---|---|---|---|---|---|---|---|---|---|",
             f"| alone | {svc['hz']:g} | {svc['answered']} / {svc['frames']} | {svc['latency_p50_ms']:.2f} / "
             f"{svc['latency_p99_ms']:.2f} / {svc['latency_max_ms']:.2f} | {svc['service_p50_ms']} / "
             f"{svc['service_p99_ms']} | {svc['commands_per_s']:.1f} | {svc['cpu_pct_mean']:.0f} | "
             f"{svc['load_avg'][0]:.2f} | {verdict(p99_ok)} | {verdict(rate_ok)} |"]
    return "\n".join(lines), p99_ok and rate_ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, help="a policy checkpoint (default: a real-size one, random weights)")
    parser.add_argument("--hz", type=float, default=15.0, help="features rate (the camera's)")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured window")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds of features before the window")
    parser.add_argument("--json", type=Path, help="figures as JSON (default: runs/bench-policy-<time>/results.json)")
    args = parser.parse_args(argv)
    args.json = args.json or REPO / "runs" / time.strftime("bench-policy-%Y%m%d-%H%M%S") / "results.json"
    args.json.parent.mkdir(parents=True, exist_ok=True)
    model = args.model or real_size_checkpoint(args.json.parent / "policy-real-size-random.pt")
    inp = in_process(model, args.hz)
    print(f"[bench] in-process: {inp['steps_per_frame']:.2f} steps a frame, p50 {inp['p50_ms']:.2f} ms, "
          f"p99 {inp['p99_ms']:.2f} ms")
    svc = service(model, args.hz, args.seconds, args.warmup)
    print(f"[bench] service at {args.hz:g} Hz: {svc['answered']}/{svc['frames']} frames answered, p99 "
          f"{svc['latency_p99_ms']:.2f} ms, {svc['commands_per_s']:.1f} commands/s, load {svc['load_avg'][0]:.2f}")
    table, ok = report(inp, svc)
    print("\n" + table)
    args.json.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M"), "cpu_count": os.cpu_count(),
                                     "model": str(model), "in_process": inp, "service": svc, "met": ok}, indent=2))
    print(f"\n[bench] results in {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
