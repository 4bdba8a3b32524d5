"""A scripted autonomous controller process for the whole-stack tests.

It plays the role of the fuzzy servo (or the policy) on the bus: it declares the
health tokens the control plane requires for autonomous mode and publishes a
constant command on ``cmd/servo`` (or ``cmd/policy``) at 20 Hz until it is
killed. The tests kill it with SIGKILL to check the gateway's failsafe.

    python -m tests.stack.controller --surge 0.3 --as fuzzy_servo detector
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from shared import topics
from shared.bus import open_bus
from shared.schemas import Command, CommandSource
from shared.settings import BusSettings


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--surge", type=float, default=0.3)
    parser.add_argument("--yaw", type=float, default=0.0)
    parser.add_argument("--topic", choices=["servo", "policy"], default="servo")
    parser.add_argument("--hz", type=float, default=20.0)
    parser.add_argument("--as", dest="names", nargs="+", default=["fuzzy_servo", "detector"])
    args = parser.parse_args()
    settings = BusSettings(connect=json.loads(os.environ["TREPANG_BUS__CONNECT"]))
    vehicle = os.environ["TREPANG_VEHICLE"]
    buses = [open_bus(settings, vehicle, name) for name in args.names]
    for bus in buses:
        bus.declare_health()
    topic = topics.CMD_SERVO if args.topic == "servo" else topics.CMD_POLICY
    pub = buses[0].publisher(topic)
    print("controller publishing", flush=True)
    while True:
        pub.put(Command(surge=args.surge, yaw=args.yaw, source=CommandSource(args.topic)))
        time.sleep(1.0 / args.hz)


if __name__ == "__main__":
    sys.exit(main())
