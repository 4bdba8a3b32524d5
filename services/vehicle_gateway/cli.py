"""``trepang gateway``: run the vehicle gateway against a given vehicle.

``trepang gateway --vehicle tcp:127.0.0.1:5760`` points it at ArduSub SITL (or
Trepang's simulator); ``--vehicle udpin:0.0.0.0:14550`` at a BlueROV2 whose BlueOS
sends MAVLink to this computer. Here ``--vehicle`` is the MAVLink connection
string (the vehicle itself); the bus vehicle id is ``--vehicle-id``.
"""

from __future__ import annotations

import argparse
import os
import sys


def _gateway(args: argparse.Namespace) -> int:
    os.environ["TREPANG_VEHICLE_GATEWAY_CONNECTION"] = args.vehicle
    if args.passthrough:
        os.environ["TREPANG_VEHICLE_GATEWAY_PASSTHROUGH"] = args.passthrough
    argv = [sys.executable, "-m", "services.vehicle_gateway.service"]
    if args.vehicle_id:
        argv += ["--vehicle", args.vehicle_id]
    for endpoint in args.router or []:
        argv += ["--router", endpoint]
    argv += args.rest
    os.execv(sys.executable, argv)
    return 0  # pragma: no cover


def register(sub) -> None:
    parser = sub.add_parser(
        "gateway", help="run the vehicle gateway against a vehicle (real ROV, ArduSub SITL, simulator)",
        description="Run the vehicle gateway in the foreground. --vehicle is the MAVLink connection string: "
                    "tcp:127.0.0.1:5760 (ArduSub SITL or `trepang sim`), udpin:0.0.0.0:14550 (a BlueROV2 "
                    "through BlueOS), /dev/ttyACM0 (serial, with --baud via TREPANG_VEHICLE_GATEWAY_BAUD). "
                    "Every other setting: `python -m services.vehicle_gateway.service --help`.")
    parser.add_argument("--vehicle", default=os.environ.get("TREPANG_VEHICLE_GATEWAY_CONNECTION", "tcp:127.0.0.1:5760"),
                        metavar="CONNECTION", help="MAVLink connection string of the vehicle")
    parser.add_argument("--vehicle-id", help="bus vehicle id (TREPANG_VEHICLE, default rov1)")
    parser.add_argument("--router", action="append", metavar="ENDPOINT", help="Zenoh router endpoint")
    parser.add_argument("--passthrough", metavar="CONNECTION",
                        help="forward MAVLink to a ground station too, e.g. udpout:127.0.0.1:14550")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="further arguments for the service")
    parser.set_defaults(func=_gateway)
