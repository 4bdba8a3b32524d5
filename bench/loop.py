"""``make bench-loop``: command-to-wire latency and output-rate stability of the vehicle gateway.

Setup (real processes): a Zenoh router, Trepang's simulator (ArduSub MAVLink over
TCP, camera off), a wire tap (TCP relay that timestamps each MAVLink frame it
relays) and the vehicle gateway connected through the tap. This process
publishes pilot commands on ``cmd/pilot`` at irregular intervals (so they fall
anywhere in the 40 ms output period), each with a distinct surge value, and
finds the first MANUAL_CONTROL carrying it on the wire.

Reports:

* latency, command published -> its MANUAL_CONTROL relayed by the tap: p50, p99, max.
  With a fixed 25 Hz output the expected value is the bus latency plus a uniform
  wait of 0..40 ms for the next tick (mean ~20 ms, p99 ~40 ms);
* the output rate and its jitter: the intervals between consecutive MANUAL_CONTROL
  frames (mean, standard deviation, p1/p99, worst deviation from 40 ms).

Both clocks are this machine's monotonic clock (same host). Anchors: the
interval target is 40 ms (Cockpit's rate); the latency anchor is one period.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from tests.vehicle_gateway.wiretap import WireTap  # noqa: E402
from shared import topics  # noqa: E402
from shared.bus import open_bus  # noqa: E402
from shared.launcher import Launcher, free_port  # noqa: E402
from shared.registry import discover  # noqa: E402
from shared.schemas import Command  # noqa: E402
from shared.settings import BusSettings  # noqa: E402


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    if not ordered:
        return float("nan")
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=300, help="commands to time (default 300, ~40 s)")
    parser.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = parser.parse_args(argv)

    specs = discover()
    router = f"tcp/127.0.0.1:{free_port()}"
    sim_port = free_port()
    tap = WireTap(("127.0.0.1", sim_port))
    env = {"TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{sim_port}"]),
           "TREPANG_SIMULATOR_CAMERA": "false", "TREPANG_VEHICLE_GATEWAY_MAVLINK": tap.url,
           "TREPANG_VEHICLE_GATEWAY_PILOT_TIMEOUT_S": "0.3"}
    launcher = Launcher([specs["simulator"], specs["vehicle_gateway"]], router, env=env, vehicle="benchloop",
                        quiet=True)
    launcher.start()
    bus = None
    try:
        bus = open_bus(BusSettings(connect=[router]), "benchloop", "bench")
        telemetry = bus.latest(topics.TELEMETRY)
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            value = telemetry.get()
            if value is not None and value.link.value == "up":
                break
            time.sleep(0.1)
        else:
            print("bench-loop: the gateway never reported the vehicle link up", file=sys.stderr)
            return 1
        pub = bus.publisher(topics.CMD_PILOT)
        time.sleep(1.0)
        rng = random.Random(4)
        sent: list[tuple[float, int]] = []
        values = [v for v in range(-900, 901, 7) if v != 0]
        started = time.monotonic()
        for i in tqdm(range(args.samples), desc="commands", unit="cmd", mininterval=1.0):
            x = values[i % len(values)]
            t = time.monotonic()
            pub.put(Command(surge=x / 1000.0))
            sent.append((t, x))
            time.sleep(rng.uniform(0.09, 0.15))  # below the 300 ms timeout, unsynchronised with the 40 ms tick
        time.sleep(0.2)
        finished = time.monotonic()
        wire = tap.sent("MANUAL_CONTROL", started - 0.1)
        latencies = []
        missing = 0
        for t, x in sent:
            hit = next((wt for wt, m in wire if wt >= t and m.x == x), None)
            if hit is None:
                missing += 1
            else:
                latencies.append((hit - t) * 1000.0)
        times = [wt for wt, _ in wire if started + 0.5 <= wt <= finished - 0.3]
        intervals = [(b - a) * 1000.0 for a, b in zip(times, times[1:])]
        figures = {
            "samples": len(sent), "missing": missing,
            "latency_ms": {"p50": percentile(latencies, 0.5), "p99": percentile(latencies, 0.99),
                           "max": max(latencies) if latencies else float("nan"),
                           "mean": statistics.fmean(latencies) if latencies else float("nan")},
            "interval_ms": {"mean": statistics.fmean(intervals), "stdev": statistics.pstdev(intervals),
                            "p1": percentile(intervals, 0.01), "p99": percentile(intervals, 0.99),
                            "worst_deviation": max(abs(i - 40.0) for i in intervals)},
            "rate_hz": len(times) / (times[-1] - times[0]) if len(times) > 1 else float("nan"),
        }
        for row in launcher.status():
            if row["name"] == "vehicle_gateway":  # CPU averaged since start, RSS now
                figures["gateway_cpu_pct"], figures["gateway_rss_mb"] = row["cpu_pct"], row["rss_mb"]
        lat, itv = figures["latency_ms"], figures["interval_ms"]
        print("\nvehicle gateway loop (command on the bus -> MANUAL_CONTROL on the wire)")
        print(f"  samples {len(sent)}, unmatched {missing}")
        print(f"  latency   p50 {lat['p50']:.1f} ms   p99 {lat['p99']:.1f} ms   max {lat['max']:.1f} ms   "
              f"(anchor: one 40 ms period; ratio p99/anchor {lat['p99'] / 40.0:.2f})")
        print(f"  interval  mean {itv['mean']:.2f} ms   stdev {itv['stdev']:.2f} ms   p1 {itv['p1']:.1f}   "
              f"p99 {itv['p99']:.1f}   worst |dev| {itv['worst_deviation']:.1f} ms   rate {figures['rate_hz']:.2f} Hz "
              f"(target 25 Hz)")
        if figures.get("gateway_rss_mb") is not None:
            print(f"  gateway process: {figures['gateway_cpu_pct']:.1f} % of one core (mean since start), "
                  f"RSS {figures['gateway_rss_mb']:.0f} MB")
        if args.json:
            args.json.write_text(json.dumps(figures, indent=2))
        return 0 if missing == 0 else 1
    finally:
        if bus is not None:
            bus.close()
        launcher.stop()
        tap.close()


if __name__ == "__main__":
    sys.exit(main())
