"""``trepang gateway``: run the vehicle gateway against a given vehicle.

``trepang gateway --mavlink tcp:127.0.0.1:5760`` points it at ArduSub SITL (or
``trepang sim``); ``--mavlink udpin:0.0.0.0:14550`` at a BlueROV2 whose BlueOS
sends MAVLink to this computer. ``--mavlink`` is the vehicle's MAVLink address
here as in ``trepang up`` and ``trepang sim``; the bus vehicle id is ``--vehicle-id``.
Every option is checked before the gateway starts.
"""

from __future__ import annotations

import argparse
import os
import sys

from shared.cli_options import MAVLINK_FORMS, add_vehicle_id_options, mavlink_address, zenoh_endpoint


def _gateway(args: argparse.Namespace) -> int:
    argv = [sys.executable, "-m", "services.vehicle_gateway.service"]
    if args.mavlink:
        argv += ["--mavlink", args.mavlink]
    if args.vehicle_id is not None:
        argv += ["--vehicle-id", args.vehicle_id]
    if args.passthrough:
        os.environ["TREPANG_VEHICLE_GATEWAY_PASSTHROUGH"] = args.passthrough
    for endpoint in args.router or []:
        argv += ["--router", endpoint]
    argv += args.rest
    os.execv(sys.executable, argv)
    return 0  # pragma: no cover


def register(sub) -> None:
    parser = sub.add_parser(
        "gateway", help="run the vehicle gateway against a vehicle (real ROV, ArduSub SITL, simulator)",
        description=f"Run the vehicle gateway in the foreground. --mavlink is the vehicle's MAVLink address: "
                    f"{MAVLINK_FORMS} (serial baud: TREPANG_VEHICLE_GATEWAY_BAUD). "
                    "Every other setting: `python -m services.vehicle_gateway.service --help`.")
    parser.add_argument("--mavlink", type=mavlink_address, metavar="ADDRESS",
                        help="the vehicle's MAVLink address (TREPANG_VEHICLE_GATEWAY_MAVLINK, "
                             "default tcp:127.0.0.1:5760)")
    add_vehicle_id_options(parser)
    parser.add_argument("--router", action="append", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--passthrough", metavar="ADDRESS", type=mavlink_address,
                        help="forward MAVLink to a ground station too, e.g. udpout:127.0.0.1:14550")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="further arguments for the service")
    parser.set_defaults(func=_gateway)
