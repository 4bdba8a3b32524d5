"""``trepang health [SERVICE]``: is a service alive on the bus? (a container's HEALTHCHECK)

It joins the bus as a short-lived client (no token of its own, no stats), waits up to
``--timeout`` seconds for the liveliness token of SERVICE on the vehicle
(``trepang/<vehicle>/health/<service>/<instance>``: one per running instance; any
instance, or the one ``--instance`` names), prints one line saying what it saw, and exits
0 (alive) or 1 (not seen, or no router answering). ``router`` is the Zenoh router itself:
alive when a client session reaches it.

Without SERVICE it asks for the processes of this container. Where ``TREPANG_HEALTH_DIR``
is set (the images set it), each service process, and the router, writes its bus identity
there once its token is declared (service, instance, vehicle, the endpoints it joined, its
pid and start time) and removes it when it stops; the check asks for each identity whose
process still runs (a file left by a killed one is removed), so a replica of a scaled
service is judged by its own token, never by a sibling's, and an image that runs several
processes (``trepang up``) is healthy when all of them are.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import psutil

from shared.cli_options import add_vehicle_id_options, zenoh_endpoint

HEALTH_DIR_ENV = "TREPANG_HEALTH_DIR"
ROUTER = "router"
DEFAULT_TIMEOUT_S = 5.0
MIN_BUS_CHECK_S = 2.0   # what a check that waited for the identity still gives the bus


@dataclass(frozen=True)
class Identity:
    """What a process of this container is on the bus (one file in ``TREPANG_HEALTH_DIR``)."""

    service: str
    instance: str
    vehicle: str
    connect: tuple[str, ...]      # where a client reaches the bus this process is on
    pid: int
    started: float                # the process's start time (a reused pid is not the same process)

    def running(self) -> bool:
        try:
            return abs(psutil.Process(self.pid).create_time() - self.started) < 0.5
        except psutil.Error:
            return False


def health_dir() -> Path | None:
    value = os.environ.get(HEALTH_DIR_ENV)
    return Path(value) if value else None


def announce(service: str, instance: str, vehicle: str, connect: list[str]) -> Path | None:
    """Write this process's identity into ``TREPANG_HEALTH_DIR`` (nothing where it is unset);
    the path written, for :func:`withdraw`."""
    folder = health_dir()
    if folder is None:
        return None
    from shared.settings import write_atomic

    identity = Identity(service, instance, vehicle, tuple(connect), os.getpid(),
                        psutil.Process().create_time())
    path = folder / f"{service}.{instance}.json"
    try:
        write_atomic(path, json.dumps(asdict(identity)))
    except OSError as exc:   # the health check will say unhealthy; the service itself runs on
        logging.getLogger("trepang.health").error("cannot write the health identity %s (%s=%s): %s",
                                                  path, HEALTH_DIR_ENV, folder, exc)
        return None
    return path


def withdraw(path: Path | None) -> None:
    if path is not None:
        path.unlink(missing_ok=True)


def identities(folder: Path) -> list[Identity]:
    """The identities of the processes of this container that still run; the files of
    processes that are gone are removed."""
    found = []
    for path in sorted(folder.glob("*.json")):
        try:
            data = json.loads(path.read_text())
            identity = Identity(**{**data, "connect": tuple(data["connect"])})
        except (OSError, ValueError, TypeError, KeyError):
            continue   # half-written or foreign: not ours to judge
        if identity.running():
            found.append(identity)
        else:
            path.unlink(missing_ok=True)
    return found


def wait_alive(bus, service: str, instance: str | None, deadline: float) -> tuple[bool, list[str]]:
    """(seen, the instances of ``service`` alive at the last look) by ``deadline`` (monotonic)."""
    if service == ROUTER:
        while True:
            if bus.routers() > 0:
                return True, []
            if time.monotonic() >= deadline:
                return False, []
            time.sleep(0.1)
    while True:
        remaining = max(0.1, deadline - time.monotonic())
        instances = [a.instance for a in bus.alive(service, timeout_s=min(1.0, remaining))]
        if (instance in instances) if instance else instances:
            return True, instances
        if time.monotonic() >= deadline:
            return False, instances
        time.sleep(0.1)


def bus_credentials() -> dict:
    """The user and password file this process's environment gives (TREPANG_BUS__USER,
    TREPANG_BUS__PASSWORD_FILE): on a locked-down bus the check logs in as the container's
    service (the router's container: a user with no rights, which proves only that it answers)."""
    user, password_file = os.environ.get("TREPANG_BUS__USER"), os.environ.get("TREPANG_BUS__PASSWORD_FILE")
    return {"user": user, "password_file": password_file} if user or password_file else {}


def check(connect: list[str], vehicle: str, targets: list[tuple[str, str | None]], timeout_s: float,
          say=print) -> bool:
    """Whether every ``(service, instance or None)`` of ``targets`` is alive on ``vehicle``,
    asked through ``connect``; one line per target said."""
    from shared.bus import BusError, open_bus
    from shared.settings import BusSettings

    deadline = time.monotonic() + timeout_s
    via = ", ".join(connect)
    try:
        bus = open_bus(BusSettings(connect=connect, connect_timeout_s=max(0.5, timeout_s), **bus_credentials()),
                       vehicle, "health-check", dataflow=None)
    except BusError:
        for service, _ in targets:
            say(f"{service}: no Zenoh router answers at {via} within {timeout_s:g} s")
        return False
    healthy = True
    try:
        for service, instance in targets:
            seen, instances = wait_alive(bus, service, instance, deadline)
            healthy &= seen
            say(describe(service, instance, vehicle, via, seen, instances, timeout_s))
    finally:
        bus.close()
    return healthy


def describe(service: str, instance: str | None, vehicle: str, via: str, seen: bool, instances: list[str],
             timeout_s: float) -> str:
    if service == ROUTER:
        return f"router: answering at {via}" if seen else f"router: no Zenoh router answers at {via}"
    which = f"instance {instance}" if instance else "any instance"
    if seen:
        return f"{service}: alive on vehicle {vehicle} ({', '.join(instances)}) via {via}"
    others = f"; alive now: {', '.join(instances)}" if instances else ""
    return f"{service}: no liveliness token of {which} on vehicle {vehicle} within {timeout_s:g} s via {via}{others}"


def check_this_container(folder: Path, timeout_s: float, say=print) -> bool:
    """Every process of this container alive on the bus; where none has declared itself yet
    (the container is starting), wait for one within ``timeout_s``: a HEALTHCHECK that starts
    while the service still loads (the detector's torch) then passes as soon as it is up,
    instead of an interval later."""
    deadline = time.monotonic() + timeout_s
    while not (found := identities(folder)):
        if time.monotonic() >= deadline:
            say(f"no process in this container has declared its health within {timeout_s:g} s (nothing in {folder})")
            return False
        time.sleep(0.2)
    timeout_s = max(MIN_BUS_CHECK_S, deadline - time.monotonic())
    healthy = True
    groups: dict[tuple[tuple[str, ...], str], list[tuple[str, str | None]]] = {}
    for identity in found:
        groups.setdefault((identity.connect, identity.vehicle), []).append(
            (identity.service, None if identity.service == ROUTER else identity.instance))
    for (connect, vehicle), targets in groups.items():
        healthy &= check(list(connect), vehicle, targets, timeout_s, say)
    return healthy


DESCRIPTION = ("Say whether a service is alive on the bus (its liveliness token) and exit 0 if it is, 1 if not: "
               "a container's HEALTHCHECK.")
EPILOG = (f"Without SERVICE: the processes of this container, from the identities they wrote into "
          f"${HEALTH_DIR_ENV} (the images set it), waiting up to --timeout for the first to appear. The bus is "
          "joined through --router, else TREPANG_BUS__CONNECT, else tcp/127.0.0.1:7447.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("service", nargs="?", metavar="SERVICE",
                        help=f"a service name (fuzzy_servo, detector ...) or '{ROUTER}' for the Zenoh router")
    parser.add_argument("--instance", metavar="ID", help="this instance only (default: any instance)")
    add_vehicle_id_options(parser)
    parser.add_argument("--router", action="append", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="Zenoh endpoint to ask through, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help=f"seconds to wait for the token, and without SERVICE for a process to declare "
                             f"itself (default {DEFAULT_TIMEOUT_S:g})")


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """The command: 0 when every asked-for process is alive."""
    if not args.timeout > 0:
        parser.error("--timeout must be positive")
    if args.service is None:
        folder = health_dir()
        if folder is None:
            parser.error(f"name a SERVICE, or set {HEALTH_DIR_ENV} to ask for the processes of this container")
        return 0 if check_this_container(folder, args.timeout) else 1
    from shared.settings import ServiceSettings

    settings = ServiceSettings()
    connect = args.router or list(settings.bus.connect)
    vehicle = args.vehicle_id or settings.vehicle
    return 0 if check(connect, vehicle, [(args.service, args.instance)], args.timeout) else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m shared.health", description=DESCRIPTION, epilog=EPILOG)
    add_arguments(parser)
    return run(parser.parse_args(argv), parser)


if __name__ == "__main__":
    sys.exit(main())
