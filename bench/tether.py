"""make bench-tether: what the topside router's hop adds to command latency.

Two network namespaces joined by a veth pair (tests/stack/netns.py) stand for the onboard
computer and the topside PC. The onboard router listens on the tether's address; the
topside router links to it over the tether (``trepang router --connect``). A subscriber
onboard (the gateway's user, on the onboard router) receives ``cmd/pilot`` commands from a
publisher on the topside (the control plane's user), which reaches the bus one of two ways:

* **direct** — straight to the onboard router over the tether: one router;
* **hop** — to the topside router on its loopback, which forwards over the tether: the
  two-router layout of a real deployment.

Latency = the subscriber's CLOCK_REALTIME at the callback (after decoding and validation)
minus the publisher's stamp: both namespaces share the machine's clock. The cases alternate
in rounds, so load on the machine falls on both alike; each configuration runs locked
(``--acl auto --users``, as deployed) and open. The hop's cost is hop minus direct, at the
median and at p99. Target: the hop adds at most 2 ms p99. Needs root (namespaces).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared import topics  # noqa: E402
from shared.bus import open_bus  # noqa: E402
from shared.schemas import Command, CommandSource  # noqa: E402
from shared.settings import BusSettings  # noqa: E402

VEHICLE = "benchtether"
LOOPBACK = "tcp/127.0.0.1:7447"
CASES = {"direct": 0.1, "hop": 0.2}       # the surge that tags each case's commands
TARGET_P99_MS = 2.0


def bus_settings(endpoint: str, user: str | None, password_file: str | None) -> BusSettings:
    if user is None:
        return BusSettings(connect=[endpoint])
    return BusSettings(connect=[endpoint], user=user, password_file=Path(password_file))


# ---------------------------------------------------------------- the two ends
def subscriber(args: argparse.Namespace) -> None:
    """Onboard: write ``case latency_ns`` for every command until stdin closes."""
    out = open(args.out, "w", buffering=1)
    lock = threading.Lock()
    tags = {round(v, 3): k for k, v in CASES.items()}

    def on_command(msg: Command) -> None:
        latency = time.time_ns() - msg.stamp_ns
        with lock:
            out.write(f"{tags.get(round(msg.surge, 3), 'other')} {latency}\n")

    with open_bus(bus_settings(LOOPBACK, args.user, args.password_file), VEHICLE, "bench_sub") as bus:
        bus.subscribe(topics.CMD_PILOT, on_command)
        print("subscriber ready", flush=True)
        sys.stdin.read()


def publisher(args: argparse.Namespace) -> None:
    """Topside: ``--count`` commands at ``--rate`` Hz, tagged with the case's surge."""
    with open_bus(bus_settings(args.endpoint, args.user, args.password_file), VEHICLE, "bench_pub") as bus:
        pub = bus.publisher(topics.CMD_PILOT)
        time.sleep(1.0)   # the subscriber's declaration reaches this session
        period, next_at = 1.0 / args.rate, time.monotonic()
        for _ in range(args.count):
            pub.put(Command(surge=CASES[args.case], source=CommandSource.pilot))
            next_at += period
            time.sleep(max(0.0, next_at - time.monotonic()))
        time.sleep(0.3)


# ---------------------------------------------------------------- the run
def percentiles(latencies_ns: list[int]) -> dict:
    a = np.asarray(latencies_ns, dtype=float) / 1e6
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def run_configuration(locked: bool, rounds: int, count: int, rate: float, folder: Path) -> dict:
    from shared import acl
    from tests.stack import netns

    here = [sys.executable, str(Path(__file__).resolve())]
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    credentials = acl.make_credentials(folder / "secrets", ["control_plane", "vehicle_gateway", acl.ROUTER_USER])
    name = "locked" if locked else "open"
    with netns.Tether() as tether:
        lock = ["--acl", "auto", "--users", str(credentials.users_file)] if locked else []
        onboard_ep = f"tcp/{netns.ONBOARD_ADDRESS}:7447"
        tether.popen("onboard", [sys.executable, "-m", "shared.router", "--listen", onboard_ep, "--listen", LOOPBACK,
                                 *lock], folder / f"router-onboard-{name}.log", env, cwd=REPO)
        link = ["--link-interface", tether.interfaces["topside"],
                "--password-file", str(credentials.password_file(acl.ROUTER_USER))] if locked else []
        topside_log = folder / f"router-topside-{name}.log"
        tether.popen("topside", [sys.executable, "-m", "shared.router", "--listen", LOOPBACK, "--connect", onboard_ep,
                                 *link, *lock], topside_log, env, cwd=REPO)
        deadline = time.monotonic() + 20
        while "router linked to 1 router(s)" not in topside_log.read_text():
            if time.monotonic() > deadline:
                raise SystemExit(f"the topside router did not link to the onboard one: see {topside_log}")
            time.sleep(0.1)

        def who(user: str) -> list[str]:
            return ["--user", user, "--password-file", str(credentials.password_file(user))] if locked else []

        samples = folder / f"latencies-{name}.txt"
        sub_log = folder / f"subscriber-{name}.log"

        sub = tether.popen("onboard", [*here, "--role", "sub", "--out", str(samples), *who("vehicle_gateway")],
                           sub_log, env, stdin=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while "subscriber ready" not in sub_log.read_text():
            if time.monotonic() > deadline or sub.poll() is not None:
                raise SystemExit(f"the subscriber did not start: see {sub_log}")
            time.sleep(0.1)
        endpoints = {"direct": onboard_ep, "hop": LOOPBACK}
        for number in range(rounds):
            for case in (CASES if number % 2 == 0 else reversed(list(CASES))):
                pub = tether.popen("topside", [*here, "--role", "pub", "--case", case, "--endpoint", endpoints[case],
                                               "--count", str(count), "--rate", str(rate), *who("control_plane")],
                                   folder / f"publisher-{name}.log", env)
                pub.wait(timeout=count / rate + 30)
        sub.stdin.close()
        sub.wait(timeout=10)
    by_case: dict[str, list[int]] = {case: [] for case in CASES}
    for line in samples.read_text().splitlines():
        case, latency = line.split()
        if case in by_case:
            by_case[case].append(int(latency))
    result = {case: percentiles(values) for case, values in by_case.items()}
    result["sent_per_case"] = rounds * count
    result["hop_adds_p50_ms"] = result["hop"]["p50_ms"] - result["direct"]["p50_ms"]
    result["hop_adds_p99_ms"] = result["hop"]["p99_ms"] - result["direct"]["p99_ms"]
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--role", choices=["run", "sub", "pub"], default="run", help=argparse.SUPPRESS)
    parser.add_argument("--rounds", type=int, default=4, help="alternating rounds of each case (default %(default)s)")
    parser.add_argument("--count", type=int, default=500, help="commands per round and case (default %(default)s)")
    parser.add_argument("--rate", type=float, default=100.0, help="commands per second (default %(default)s)")
    parser.add_argument("--json", type=Path, help="where to write the figures (default runs/bench-tether-<time>/)")
    parser.add_argument("--case", choices=list(CASES), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--user", help=argparse.SUPPRESS)
    parser.add_argument("--password-file", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "sub":
        subscriber(args)
        return 0
    if args.role == "pub":
        publisher(args)
        return 0
    from tests.stack import netns

    reason = netns.unavailable()
    if reason:
        print(f"bench-tether: {reason}; run it as root on Linux", file=sys.stderr)
        return 2
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    out = args.json or REPO / "runs" / f"bench-tether-{stamp}" / "tether.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    results = {name: run_configuration(name == "locked", args.rounds, args.count, args.rate, out.parent)
               for name in ("locked", "open")}
    results["load_average"] = [load_before, os.getloadavg()]
    results["rate_hz"] = args.rate
    out.write_text(json.dumps(results, indent=2))
    print(f"{'bus':<8}{'case':<8}{'received':>10}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for name in ("locked", "open"):
        r = results[name]
        for case in CASES:
            c = r[case]
            print(f"{name:<8}{case:<8}{c['n']:>6}/{r['sent_per_case']:<4}{c['p50_ms']:>8.2f}{c['p99_ms']:>9.2f}"
                  f"{c['max_ms']:>9.2f}")
        verdict = "met" if r["hop_adds_p99_ms"] <= TARGET_P99_MS else "MISSED"
        print(f"{name:<8}the hop adds {r['hop_adds_p50_ms']:.2f} ms p50, {r['hop_adds_p99_ms']:.2f} ms p99 "
              f"(target <= {TARGET_P99_MS:g} ms p99: {verdict})")
    print(f"wrote {out}; load average {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
