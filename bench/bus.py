"""make bench-bus: shared/bus versus raw zenoh-python, across two processes.

For a command message and a 640x480 JPEG frame (about 60 kB), in one run:
one-way latency p50/p99 (publisher stamp to subscriber callback after
decoding and validation; both processes read CLOCK_REALTIME on one machine),
and messages/s when the publisher sends as fast as it can. Both sides go through
the same Trepang router in client mode with the same QoS (priority, express,
congestion control), so the ratio ours/raw is the cost of shared/bus itself:
JSON encoding, pydantic validation, sequence numbers, drop accounting.

Targets (issue 2): command p99 under 1 ms; ours at most 1.3x raw.
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared import schemas as s, topics as t  # noqa: E402
from shared.bus import open_bus, zenoh_config  # noqa: E402
from shared.jpeg import encode_jpeg  # noqa: E402
from shared.launcher import free_port  # noqa: E402
from shared.settings import BusSettings  # noqa: E402

VEHICLE = "bench"


def jpeg_frame() -> bytes:
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (640, 480))
    noisy = np.clip(base.astype(np.int16) + rng.integers(-12, 12, base.shape), 0, 255).astype(np.uint8)
    return encode_jpeg(noisy, 80)


def qos(kind: str):
    import zenoh

    if kind == "image":
        return dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA, express=False)
    return dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True)


# ---------------------------------------------------------------- subscriber process
def subscriber(impl: str, kind: str, endpoint: str, expect: int, out: str) -> None:
    import threading

    import zenoh

    settings = BusSettings(connect=[endpoint])
    topic = t.CAMERA_FORWARD if kind == "image" else t.CMD_PILOT
    latencies: list[int] = []
    arrivals: list[int] = []
    done = threading.Event()

    def record(stamp: int) -> None:
        now = time.time_ns()
        latencies.append(now - stamp)
        arrivals.append(now)
        if len(latencies) >= expect:
            done.set()

    if impl == "ours":
        bus = open_bus(settings, VEHICLE, "bench_sub")
        if kind == "image":
            bus.subscribe(topic, lambda header, data: record(header.stamp_ns))
        else:
            bus.subscribe(topic, lambda msg: record(msg.stamp_ns))
        closer = bus.close
    else:
        session = zenoh.open(zenoh_config(settings))
        session.declare_subscriber(topic.key(VEHICLE),
                                   lambda sample: record(struct.unpack_from("<q", sample.payload.to_bytes())[0]))
        closer = session.close
    print("ready", flush=True)
    started = time.monotonic()
    # Done when all arrived, or 2 s after the last one (an image publisher may drop).
    while not done.wait(0.5):
        idle = (time.time_ns() - arrivals[-1]) / 1e9 if arrivals else 0.0
        if idle > 2.0 or time.monotonic() - started > 60:
            break
    closer()
    Path(out).write_text(json.dumps({"latency_ns": latencies, "arrival_ns": arrivals}))


# ---------------------------------------------------------------- publisher side
def publish(impl: str, kind: str, endpoint: str, count: int, interval_s: float, frame: bytes) -> None:
    import zenoh

    settings = BusSettings(connect=[endpoint])
    topic = t.CAMERA_FORWARD if kind == "image" else t.CMD_PILOT
    if impl == "ours":
        bus = open_bus(settings, VEHICLE, "bench_pub")
        pub = bus.publisher(topic)
        time.sleep(0.3)
        for i in range(count):
            if kind == "image":
                pub.put_image(s.ImageHeader(width=640, height=480), frame)
            else:
                pub.put(s.Command(surge=0.5, sway=-0.25, heave=0.1, yaw=0.0, source=s.CommandSource.pilot))
            if interval_s:
                time.sleep(interval_s)
        time.sleep(0.5)
        bus.close()
    else:
        session = zenoh.open(zenoh_config(settings))
        pub = session.declare_publisher(topic.key(VEHICLE), **qos(kind))
        # Same payload size as ours: the raw side sends the bytes we would have sent.
        command_json = s.Command(surge=0.5, sway=-0.25, heave=0.1, source=s.CommandSource.pilot,
                                 stamp_ns=time.time_ns()).model_dump_json().encode()
        header_json = s.ImageHeader(width=640, height=480, stamp_ns=time.time_ns()).model_dump_json().encode()
        time.sleep(0.3)
        for i in range(count):
            stamp = struct.pack("<q", time.time_ns())
            if kind == "image":
                pub.put(stamp + frame[8:], attachment=header_json)
            else:
                pub.put(stamp + command_json[8:])
            if interval_s:
                time.sleep(interval_s)
        time.sleep(0.5)
        session.close()


def run_case(impl: str, kind: str, endpoint: str, count: int, interval_s: float, frame: bytes, tmp: Path) -> dict:
    out = tmp / f"{impl}_{kind}_{interval_s}.json"
    child = subprocess.Popen([sys.executable, __file__, "--subscriber", impl, kind, endpoint, str(count), str(out)],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    started = time.time_ns()
    publish(impl, kind, endpoint, count, interval_s, frame)
    child.wait(timeout=90)
    data = json.loads(out.read_text())
    lat = np.array(data["latency_ns"], dtype=np.float64) / 1e3
    arrivals = np.array(data["arrival_ns"], dtype=np.float64)
    result = {"received": len(lat), "sent": count}
    if len(lat):
        result.update(p50_us=float(np.percentile(lat, 50)), p99_us=float(np.percentile(lat, 99)))
        span = (arrivals[-1] - started) / 1e9 if len(arrivals) else float("nan")
        result["msgs_per_s"] = len(lat) / span if span > 0 else float("nan")
    return result


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--subscriber":
        impl, kind, endpoint, expect, out = sys.argv[2:7]
        subscriber(impl, kind, endpoint, int(expect), out)
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=2000, help="command messages per latency case")
    parser.add_argument("--frames", type=int, default=300, help="frames per latency case")
    parser.add_argument("--json", type=Path, help="write the figures here too")
    args = parser.parse_args()
    import tempfile

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "shared.router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    frame = jpeg_frame()
    results: dict[str, dict] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for kind, count, interval, tput_count in (("command", args.count, 0.001, 20000),
                                                     ("image", args.frames, 1 / 60, 2000)):
                for impl in ("raw", "ours"):
                    lat = run_case(impl, kind, endpoint, count, interval, frame, Path(tmp))
                    tput = run_case(impl, kind, endpoint, tput_count, 0.0, frame, Path(tmp))
                    results[f"{kind}/{impl}"] = {**{k: lat[k] for k in ("p50_us", "p99_us", "received", "sent")
                                                    if k in lat},
                                                 "msgs_per_s": tput.get("msgs_per_s"),
                                                 "tput_received": tput["received"], "tput_sent": tput["sent"]}
    finally:
        router.terminate()
        router.wait()
    print(f"frame size {len(frame)} bytes")
    print(f"{'case':<16}{'p50 µs':>10}{'p99 µs':>10}{'msgs/s':>12}{'lost':>8}")
    for name, r in results.items():
        lost = (r["sent"] - r["received"]) + (r["tput_sent"] - r["tput_received"])
        print(f"{name:<16}{r['p50_us']:>10.0f}{r['p99_us']:>10.0f}{r['msgs_per_s']:>12.0f}{lost:>8}")
    for kind in ("command", "image"):
        ours, raw = results[f"{kind}/ours"], results[f"{kind}/raw"]
        print(f"{kind}: ours/raw  p50 {ours['p50_us'] / raw['p50_us']:.2f}x  p99 {ours['p99_us'] / raw['p99_us']:.2f}x  "
              f"throughput {raw['msgs_per_s'] / ours['msgs_per_s']:.2f}x slower")
    p99 = results["command/ours"]["p99_us"]
    print(f"target command p99 < 1000 µs: {'met' if p99 < 1000 else 'MISSED'} ({p99:.0f} µs)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
