"""Trepang's Zenoh router: a Zenoh session in router mode (zenohd is not on PyPI).

``trepang router --listen tcp/127.0.0.1:7447`` runs it alone; ``trepang up``
starts it first and points every service at it. zenohd with the same listen
endpoint and multicast scouting off is a drop-in replacement. The session
itself comes from :mod:`shared.bus`, the one module that calls Zenoh.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from shared import health
from shared.cli_options import DEFAULT_VEHICLE_ID, loopback_endpoints, zenoh_endpoint
from shared.settings import DEFAULT_ROUTER_ENDPOINT

log = logging.getLogger("trepang.router")


def serve(listen: list[str], connect: list[str] | None = None, stop: threading.Event | None = None) -> None:
    from shared.bus import RouterSession   # here: `trepang --help` builds this parser without Zenoh

    stop = stop or threading.Event()
    session = RouterSession(listen, connect or [])
    announced = None
    try:
        log.info("zenoh router %s listening on %s", session.id, ", ".join(listen))
        print(f"router ready on {', '.join(listen)}", flush=True)
        # the router has no liveliness token: `trepang health` asks whether a client reaches it
        announced = health.announce(health.ROUTER, session.id, os.environ.get("TREPANG_VEHICLE", DEFAULT_VEHICLE_ID),
                                    loopback_endpoints(listen))
        stop.wait()
    finally:
        health.withdraw(announced)
        session.close()


DESCRIPTION = "Run Trepang's Zenoh router (router mode, multicast scouting off)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", type=zenoh_endpoint,
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=zenoh_endpoint,
                        help="another router to link to, e.g. the onboard computer's (repeatable)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m shared.router", description=DESCRIPTION)
    add_arguments(parser)
    return run(parser.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """The router in the foreground until SIGTERM or SIGINT."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s", stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    serve(args.listen or [DEFAULT_ROUTER_ENDPOINT], args.connect, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
