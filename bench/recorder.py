"""Benchmark of the recorder: ``make bench-recorder``.

A Zenoh router, the recorder service and a publisher process run on loopback.
The publisher sends, at once, a 30 Hz 640x480 JPEG camera (frames with sensor
noise, as incompressible as real video), 90 Hz gaze, 50 Hz telemetry and 25 Hz
pilot commands for ``--seconds`` (20 by default). Measured:

* messages dropped: published by the publisher minus recorded in the file, per stream (target 0);
* MB/s written to disk, and the recorder process's CPU use (% of one core) while recording;
* replay timing: the file replayed (``trepang replay``, another vehicle id) to a
  listener; the error of each message's arrival against its recorded relative
  time (p50 / p99 / max), and the replayer's own lateness.

Prints a table and a JSON line; the figures go in bench/RESULTS.md by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.recorder import reader  # noqa: E402
from tests.recorder import synthetic  # noqa: E402
from shared import topics as t  # noqa: E402
from shared.bus import open_bus  # noqa: E402
from shared.launcher import free_port  # noqa: E402
from shared.schemas import RecorderRequest  # noqa: E402
from shared.settings import BusSettings  # noqa: E402

RATES = synthetic.Rates(camera_hz=30, gaze_hz=90, telemetry_hz=50, pilot_hz=25, detections_hz=0,
                        variants=90, sensor_noise=12.0)
STREAMS = {"camera": t.CAMERA_FORWARD, "gaze": t.GAZE_SAMPLE, "telemetry": t.TELEMETRY, "pilot": t.CMD_PILOT}


def publisher(router: str, vehicle: str, seconds: float, width: int, height: int) -> None:
    rates = synthetic.Rates(**{**RATES.__dict__, "width": width, "height": height})
    with open_bus(BusSettings(connect=[router]), vehicle, "bench_stack") as bus:
        def publish(topic, msg):
            bus.publisher(topic).put(msg)

        def publish_image(topic, header, data):
            bus.publisher(topic).put_image(header, data)

        for topic in STREAMS.values():
            bus.publisher(topic)
        time.sleep(0.5)
        counts = synthetic.run(publish, publish_image, seconds, episode_s=1e9, rates=rates)
        time.sleep(0.5)
    print(json.dumps(counts), flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="how long the stack publishes")
    parser.add_argument("--size", default="640x480", help="camera frame size WxH (1920x1080 for a stress run)")
    parser.add_argument("--publisher", nargs=3, metavar=("ROUTER", "VEHICLE", "SECONDS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    if args.publisher:
        publisher(args.publisher[0], args.publisher[1], float(args.publisher[2]), width, height)
        return 0

    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    vehicle = f"bench{uuid.uuid4().hex[:6]}"
    work = Path(tempfile.mkdtemp(prefix="trepang-bench-recorder-"))
    env = dict(os.environ, PYTHONUNBUFFERED="1", TREPANG_VEHICLE=vehicle, TREPANG_BUS__MODE="client",
               TREPANG_BUS__CONNECT=json.dumps([router]), TREPANG_STATE_DIR=str(work / "state"),
               TREPANG_RECORDER_DIRECTORY=str(work))
    procs = []
    log = open(work / "processes.log", "ab")

    def start(argv):
        proc = subprocess.Popen(argv, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        procs.append(proc)
        return proc

    try:
        start([sys.executable, "-m", "shared.router", "--listen", router])
        time.sleep(1.0)
        recorder = start([sys.executable, "-m", "services.recorder.service"])
        bus = open_bus(BusSettings(connect=[router]), vehicle, "bench")
        deadline = time.monotonic() + 20
        while not bus.alive("recorder", timeout_s=0.3):
            if time.monotonic() > deadline:
                raise SystemExit("the recorder service did not come up; see " + str(work / "processes.log"))
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="bench"))
        assert reply.ok, reply.message
        ps = psutil.Process(recorder.pid)
        time.sleep(0.5)
        cpu0, wall0 = ps.cpu_times(), time.monotonic()
        pub = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--publisher", router, vehicle,
                                str(args.seconds), "--size", args.size], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True)
        out, _ = pub.communicate(timeout=args.seconds + 60)
        cpu1, wall1 = ps.cpu_times(), time.monotonic()
        published = json.loads(out.strip().splitlines()[-1])
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="stop"))
        path = Path(reply.files[0])
        info = reader.info(path)
        counts = {row["key"]: row["count"] for row in info["topics"]}
        recorded = {name: counts.get(topic.key(vehicle), 0) for name, topic in STREAMS.items()}
        dropped = {name: published[name] - recorded[name] for name in STREAMS}
        cpu_pct = 100.0 * ((cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)) / (wall1 - wall0)
        size = path.stat().st_size
        camera_bytes = next(row["bytes"] for row in info["topics"] if row["key"] == STREAMS["camera"].key(vehicle))
        mb_per_s = size / 1e6 / args.seconds  # the file holds little besides the stack's messages
        load = os.getloadavg()

        # replay to a listener on another vehicle id
        target = f"replay{uuid.uuid4().hex[:6]}"
        got: list[int] = []
        lock = threading.Lock()

        def on_sample(sample):
            with lock:
                got.append((sample.key.split("/", 2)[2], hash(sample.payload), sample.received_ns))

        listener = open_bus(BusSettings(connect=[router]), target, "bench_listener")
        listener.subscribe_raw(t.all_keys(target), on_sample)
        time.sleep(0.3)
        report = work / "replay.json"
        subprocess.run([sys.executable, "-m", "shared.cli", "replay", str(path), "--vehicle-id", target,
                        "--router", router, "--report", str(report)], env=env, cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL, stderr=log, timeout=args.seconds + 120)
        time.sleep(0.5)
        listener.close()
        # match each arrival to its recorded message (key and payload), so a lost one skews nothing
        arrivals: dict = {}
        for key, digest, ns in got:
            arrivals.setdefault((key, digest), []).append(ns)
        pairs = []
        for m in reader.iter_messages([path]):
            queue = arrivals.get((m.key.split("/", 2)[2], hash(m.wire()[0])))
            if queue:
                pairs.append((m.log_time, queue.pop(0)))
        in_file = sum(1 for _ in reader.iter_messages([path]))
        if len(pairs) != in_file:
            print(f"replay: {len(pairs)} of {in_file} messages reached the listener", file=sys.stderr)
        sent = np.array([p[0] for p in pairs], dtype=np.int64)
        recv = np.array([p[1] for p in pairs], dtype=np.int64)
        err = ((recv - recv[0]) - (sent - sent[0])) / 1e6
        err = np.abs(err - np.median(err))
        lateness = json.loads(report.read_text())["lateness_ms"]
        bus.close()
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
    # the recording is ~100 MB; the work folder is kept only when the run failed (its processes.log)
    shutil.rmtree(work, ignore_errors=True)

    result = {
        "seconds": args.seconds, "camera_size": args.size, "published": published, "recorded": recorded, "dropped": dropped,
        "dropped_total": sum(dropped.values()), "file_mb": round(size / 1e6, 2), "jpeg_kb_mean": round(camera_bytes * 3 / 4 / 1e3 / max(1, recorded["camera"]), 1), "mb_per_s": round(mb_per_s, 3),
        "recorder_cpu_pct": round(cpu_pct, 1), "load_average": [round(x, 2) for x in load],
        "replay_listener_error_ms": {"p50": round(float(np.percentile(err, 50)), 3),
                                     "p99": round(float(np.percentile(err, 99)), 3),
                                     "max": round(float(err.max()), 3)},
        "replay_sender_lateness_ms": lateness, "replayed": int(len(pairs)), "in_file": int(in_file),
    }
    print(f"recorder benchmark, {args.seconds:.0f} s: camera 30 Hz {args.size} JPEG, gaze 90 Hz, telemetry 50 Hz, "
          f"commands 25 Hz (load average {load[0]:.1f})")
    for name in STREAMS:
        print(f"  {name:<10} published {published[name]:6d}  recorded {recorded[name]:6d}  dropped {dropped[name]}")
    print(f"  written {result['file_mb']} MB (JPEG {result['jpeg_kb_mean']} kB a frame), {result['mb_per_s']} MB/s; "
          f"recorder CPU {result['recorder_cpu_pct']} % of one core")
    print(f"  replay timing error at the listener: p50 {result['replay_listener_error_ms']['p50']} ms, "
          f"p99 {result['replay_listener_error_ms']['p99']} ms, max {result['replay_listener_error_ms']['max']} ms; "
          f"replayer lateness p99 {lateness['p99']} ms")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
