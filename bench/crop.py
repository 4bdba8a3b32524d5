"""Crop requests under camera load (`make bench-crop`): reply time of paper 001's 300x300 crop
requests against the inference time, while a camera publishes 640x480 frames at 30 Hz.

A Zenoh router, one detector process (the shipped model, 1 torch thread) and, in this process,
a camera publisher and a requester that asks for a crop around an organism every ``--interval``
seconds and times the reply (request sent to reply validated, through the router). The
inference time is what the detector reports per frame (``latency_ms``: decode + forward pass)
and per crop. A crop waits at most for the frame inference in progress, then takes its own, so
the target is a p95 reply under two inference times (p50 frame inference).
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

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from shared.launcher import stop_processes  # noqa: E402

CROP_SIDE = 300


def render_frames(workdir: Path, n: int, seed: int) -> list:
    from services.detector.data import VOCDataset

    out = workdir / "crop_frames"
    subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(out), "--images", str(n),
                    "--seed", str(seed), "--split", "0,0,1"], check=True, cwd=REPO, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    ds = VOCDataset(out, "all")
    return [ds[i] for i in range(len(ds))]


def crop_of(sample, k: int) -> tuple[dict, bytes]:
    h, w = sample.image.shape[:2]
    b = sample.boxes[k % len(sample.boxes)] if len(sample.boxes) else np.array([w / 2, h / 2, w / 2, h / 2])
    x0 = int(np.clip((b[0] + b[2]) / 2 - CROP_SIDE / 2, 0, w - CROP_SIDE))
    y0 = int(np.clip((b[1] + b[3]) / 2 - CROP_SIDE / 2, 0, h - CROP_SIDE))
    crop = sample.image[y0:y0 + CROP_SIDE, x0:x0 + CROP_SIDE]
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    return dict(x_min=x0, y_min=y0, x_max=x0 + CROP_SIDE, y_max=y0 + CROP_SIDE, label="crop"), jpeg.tobytes()


def run(model: Path, samples: list, seconds: float, hz: float, interval: float, threads: int) -> dict:
    from shared import topics
    from shared.bus import open_bus
    from shared.launcher import free_port
    from shared.schemas import BoundingBox, DetectRequest, ImageHeader
    from shared.settings import BusSettings

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    vehicle = f"benchcrop{os.getpid()}"
    env = dict(os.environ, TREPANG_VEHICLE=vehicle, TREPANG_BUS__CONNECT=json.dumps([endpoint]),
               TREPANG_DETECTOR_MODEL=str(model), TREPANG_DETECTOR_THREADS=str(threads),
               OMP_NUM_THREADS=str(threads), TREPANG_LOG_LEVEL="WARNING")
    procs = [subprocess.Popen([sys.executable, "-m", "shared.router", "--listen", endpoint], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    time.sleep(1.0)
    bus = None
    stop = threading.Event()
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "services.detector.service"], cwd=REPO, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        bus = open_bus(BusSettings(connect=[endpoint]), vehicle, "bench")
        frames, stats = [], {}
        bus.subscribe(topics.DETECTIONS, lambda m: frames.append((time.monotonic(), m)))
        bus.subscribe(topics.STATS, lambda st: stats.__setitem__(st.instance, st), "detector", "*")
        jpegs = [cv2.imencode(".jpg", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))[1].tobytes() for s in samples]
        pub = bus.publisher(topics.CAMERA_FORWARD)
        sent = [0]

        def camera() -> None:
            t0 = time.monotonic()
            while not stop.is_set():
                pub.put_image(ImageHeader(width=640, height=480), jpegs[sent[0] % len(jpegs)])
                sent[0] += 1
                stop.wait(max(0.0, t0 + sent[0] / hz - time.monotonic()))

        deadline = time.monotonic() + 120
        while not stats and time.monotonic() < deadline:
            time.sleep(0.2)
        threading.Thread(target=camera, daemon=True).start()
        while len(frames) < 10 and time.monotonic() < deadline:
            time.sleep(0.1)
        if len(frames) < 10:
            raise RuntimeError("the detector did not come up")
        t_start = time.monotonic()
        replies, errors, k = [], [], 0
        while time.monotonic() - t_start < seconds:
            box, jpeg = crop_of(samples[k % len(samples)], k)
            req = DetectRequest(image_seq=frames[-1][1].image_seq, crop=BoundingBox(**box))
            t = time.monotonic()
            try:
                reply = bus.request(topics.DETECT_CROP, req, blob=jpeg, timeout_s=5)
                replies.append(((time.monotonic() - t) * 1000, reply.latency_ms))
            except Exception as exc:     # a refused or timed-out crop is a result here, not a crash
                errors.append(str(exc))
            k += 1
            time.sleep(interval)
        t_end = time.monotonic()
        stop.set()
        time.sleep(1.0)
        window = [m for t, m in frames if t_start <= t <= t_end]
        frame_ms = np.array([m.latency_ms for m in window])
        reply_ms = np.array([r for r, _ in replies]) if replies else np.full(1, np.nan)
        crop_ms = np.array([c for _, c in replies]) if replies else np.full(1, np.nan)
        inference = float(np.percentile(frame_ms, 50))
        detail = next(iter(stats.values())).detail if stats else {}
        return {"camera_hz": hz, "published": sent[0], "seconds": t_end - t_start, "crops": len(replies),
                "crop_errors": len(errors), "errors": errors[:5],
                "frames_detected_per_s": len(window) / max(1e-9, t_end - t_start),
                "dropped_stale": detail.get("dropped_stale"),
                "frame_inference_p50_ms": inference, "frame_inference_p95_ms": float(np.percentile(frame_ms, 95)),
                "crop_inference_p50_ms": float(np.percentile(crop_ms, 50)),
                "reply_p50_ms": float(np.percentile(reply_ms, 50)), "reply_p95_ms": float(np.percentile(reply_ms, 95)),
                "reply_max_ms": float(reply_ms.max()),
                "reply_p95_in_inferences": float(np.percentile(reply_ms, 95)) / inference,
                "target_met": bool(np.percentile(reply_ms, 95) < 2 * inference and not errors)}
    finally:
        stop.set()
        if bus is not None:
            bus.close()
        stop_processes(procs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=REPO / "services/detector/models/default.pt")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long crops are requested")
    parser.add_argument("--hz", type=float, default=30.0, help="camera frame rate")
    parser.add_argument("--interval", type=float, default=0.2, help="pause between crop requests (s)")
    parser.add_argument("--threads", type=int, default=1, help="the detector's torch threads")
    parser.add_argument("--seed", type=int, default=4243, help="scene seed of the rendered frames")
    parser.add_argument("--json", type=Path, help="the figures as JSON (default: runs/bench-crop-<time>/results.json)")
    args = parser.parse_args()
    args.json = args.json or REPO / "runs" / time.strftime("bench-crop-%Y%m%d-%H%M%S") / "results.json"
    args.json.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        samples = render_frames(Path(tmp), 8, args.seed)
        r = run(args.model, samples, args.seconds, args.hz, args.interval, args.threads)
    r.update(date=time.strftime("%Y-%m-%d %H:%M"), load_avg=os.getloadavg(), model=str(args.model))
    print(f"[bench-crop] {r['crops']} crops ({r['crop_errors']} errors) under {r['camera_hz']:.0f} Hz frames "
          f"({r['frames_detected_per_s']:.1f} detected/s, {r['dropped_stale']} stale drops); frame inference p50 "
          f"{r['frame_inference_p50_ms']:.1f} ms, crop inference p50 {r['crop_inference_p50_ms']:.1f} ms; reply "
          f"p50 {r['reply_p50_ms']:.1f} ms, p95 {r['reply_p95_ms']:.1f} ms = "
          f"{r['reply_p95_in_inferences']:.2f} inferences (target < 2: {'met' if r['target_met'] else 'NOT met'}); "
          f"load average {r['load_avg'][0]:.1f}")
    args.json.write_text(json.dumps(r, indent=2, default=float))
    print(f"[bench-crop] results in {args.json}")
    return 0 if r["target_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
