"""Trepang's Zenoh router: a Zenoh session in router mode (zenohd is not on PyPI).

``trepang router --listen tcp/127.0.0.1:7447`` runs it alone; ``trepang up``
starts it first and points every service at it. zenohd with the same listen
endpoint and multicast scouting off is a drop-in replacement. The session
itself comes from :mod:`shared.bus`, the one module that calls Zenoh.

Locked down (docs/bus.md): ``--users FILE`` makes every session authenticate
(``user:password`` per line; a service's user is its name), ``--acl auto`` lets each
user do only what its ServiceSpec declares (:mod:`shared.acl`, default deny; ``--acl
FILE`` loads a reviewed document instead), ``--tls-cert``/``--tls-key`` serve
``tls/`` listeners. Two routers link with ``--connect`` (the topside's to the
onboard one over the tether): the connecting one logs in as user ``router``
(``--password-file``) and recognises the one it dials by its TLS certificate or by
the interface the link leaves by (``--link-interface``). ``trepang router acl
--print`` prints the generated document for review.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from shared import acl, health
from shared.bus import BusError, RouterSecurity, RouterSession, enable_zenoh_log
from shared.cli_options import DEFAULT_VEHICLE_ID, loopback_endpoints, vehicle_id, zenoh_endpoint
from shared.settings import DEFAULT_ROUTER_ENDPOINT, read_secret_file

log = logging.getLogger("trepang.router")

DENIAL_LOG = "warn,zenoh::net::routing::interceptor::access_control=trace"
LINK_PATIENCE_S = 10.0


def serve(listen: list[str], connect: list[str] | None = None, stop: threading.Event | None = None,
          security: RouterSecurity | None = None) -> None:
    stop = stop or threading.Event()
    connect = connect or []
    session = RouterSession(listen, connect, security)
    announced = None
    try:
        log.info("zenoh router %s listening on %s", session.id, ", ".join(listen))
        print(f"router ready on {', '.join(listen)}", flush=True)
        # the router has no liveliness token: `trepang health` asks whether a client reaches it
        announced = health.announce(health.ROUTER, session.id, os.environ.get("TREPANG_VEHICLE", DEFAULT_VEHICLE_ID),
                                    loopback_endpoints(listen))
        if connect:
            _report_links(session, connect, stop)
        else:
            stop.wait()
    finally:
        health.withdraw(announced)
        session.close()


def _report_links(session: RouterSession, connect: list[str], stop: threading.Event) -> None:
    """Say when the link to the routers of ``--connect`` comes up, goes and comes back."""
    linked, waited = 0, 0.0
    while not stop.wait(0.5):
        now = session.linked_routers()
        if now != linked:
            print(f"router linked to {now} router(s) ({', '.join(connect)})" if now else
                  f"router link to {', '.join(connect)} lost; dialling again", flush=True)
            linked, waited = now, 0.0
        elif not now:
            waited += 0.5
            if waited >= LINK_PATIENCE_S:
                log.warning("not linked to %s after %.0f s: is that router up and reachable, and does it accept "
                            "this router's credentials (--password-file)?", ", ".join(connect), waited)
                waited = -60.0   # say it again a minute later, not every half second


class _DenialReporter(threading.Thread):
    """Zenoh writes its log (the access-control trace) to standard output; this keeps only
    the refusals, one readable line each, and passes every other line through untouched."""

    def __init__(self) -> None:
        super().__init__(name="denials", daemon=True)
        self.denials = 0
        sys.stdout.flush()
        read_end, write_end = os.pipe()
        self._out = os.dup(1)
        os.dup2(write_end, 1)
        os.close(write_end)
        self._in = os.fdopen(read_end, "rb")
        self._parser = acl.DenialLog()
        self._last: dict[acl.Denial, tuple[float, int]] = {}

    def run(self) -> None:
        for raw in self._in:
            try:
                line = raw.decode(errors="replace")
                if not acl.DenialLog.is_zenoh_trace(line):
                    os.write(self._out, raw)
                    continue
                denial = self._parser.feed(line)
                if denial is not None:
                    self._report(denial)
            except Exception:  # the reporter must never stop the output
                pass

    def _report(self, denial: acl.Denial) -> None:
        """One line per kind of refusal a second at most (a flood of refused puts stays readable)."""
        self.denials += 1
        now = time.monotonic()
        last, held = self._last.get(denial, (-1e9, 0))
        if now - last < 1.0:
            self._last[denial] = (last, held + 1)
            return
        self._last[denial] = (now, 0)
        more = f" ({held} more like it since the last report)" if held else ""
        os.write(self._out, f"router {denial}{more}\n".encode())


# ---------------------------------------------------------------------- options
def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return path


def _interface_addresses() -> dict[str, set[str]]:
    import psutil

    return {name: {a.address.split("%")[0] for a in addresses}
            for name, addresses in psutil.net_if_addrs().items()}


def _listen_host(endpoint: str) -> str:
    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]").split("#")[0]
    return host


def check_link_interface(interface: str, listen: list[str], parser: argparse.ArgumentParser) -> None:
    """A router that trusts the link leaving by ``interface`` must not accept sessions on it:
    every listen address must be a specific one of another interface."""
    addresses = _interface_addresses()
    if interface not in addresses:
        parser.error(f"--link-interface {interface}: no such interface here (have: {', '.join(sorted(addresses))})")
    for endpoint in listen:
        host = _listen_host(endpoint)
        try:
            unspecified = ipaddress.ip_address(host).is_unspecified
        except ValueError:
            unspecified = False
        if unspecified or host in addresses[interface]:
            parser.error(f"--listen {endpoint}: this router trusts the link on {interface} (--link-interface), so "
                         f"no session may reach it there; listen on an address of another interface "
                         f"(127.0.0.1 for the processes on this computer)")


def security_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> RouterSecurity:
    """The RouterSecurity the options describe, every inconsistent combination refused with
    what to give instead."""
    if (args.tls_cert is None) != (args.tls_key is None):
        parser.error("--tls-cert and --tls-key go together (the router's certificate and its private key)")
    if any(e.startswith("tls/") for e in args.listen) and args.tls_cert is None:
        parser.error("a tls/ listen endpoint needs --tls-cert FILE --tls-key FILE "
                     "(deploy/make-test-ca.sh DIR makes a test pair)")
    if any(e.startswith("tls/") for e in args.connect) and args.tls_ca is None:
        parser.error("a tls/ connect endpoint needs --tls-ca FILE: the CA that signed the other router's certificate")
    password = None
    if args.password_file is not None:
        try:
            password = read_secret_file(args.password_file, f"--password-file {args.password_file}",
                                        f"the password of router user {args.user or acl.ROUTER_USER!r}")
        except ValueError as exc:
            parser.error(str(exc))
    elif args.user is not None:
        parser.error("--user needs --password-file FILE (the password this router logs in with)")
    document = None
    if args.acl is not None:
        if args.users is None:
            parser.error("--acl needs --users FILE: the access rules name users, and the users file is how "
                         "sessions prove who they are")
        document = _acl_document(args, parser)
    if args.users is not None:
        try:
            users = acl.read_users(args.users)
        except acl.CredentialsError as exc:
            parser.error(str(exc))
        if args.acl == "auto":
            from shared.registry import discover

            missing = acl.users_without_password(discover().values(), users)
            if missing:
                log.warning("no user in %s for %s: without one a service cannot join this bus",
                            args.users, ", ".join(missing))
    return RouterSecurity(acl=document, users_file=args.users, user=(args.user or acl.ROUTER_USER) if password
                          else None, password=password, tls_cert=args.tls_cert, tls_key=args.tls_key,
                          tls_ca=args.tls_ca)


def linked_routers_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> acl.LinkedRouters:
    """How the generated ACL recognises the routers of ``--connect`` (see :class:`shared.acl.LinkedRouters`)."""
    plain = [e for e in args.connect if not e.startswith("tls/")]
    if plain and args.link_interface is None:
        parser.error(f"--connect {plain[0]} with --acl auto: this router must know that router when it answers; "
                     "give --link-interface IF (the interface the link leaves by, on which nothing else may "
                     "connect) or link over TLS (--connect tls/HOST:PORT --tls-ca FILE)")
    if args.link_interface is not None:
        check_link_interface(args.link_interface, args.listen, parser)
    tls = any(e.startswith("tls/") for e in args.connect)
    return acl.LinkedRouters(tls_common_names=(args.link_cn,) if tls else (),
                             interfaces=(args.link_interface,) if args.link_interface else ())


def _acl_document(args: argparse.Namespace, parser: argparse.ArgumentParser) -> str:
    if args.acl != "auto":
        try:
            return Path(args.acl).read_text()
        except OSError as exc:
            parser.error(f"--acl {args.acl}: {exc.strerror} (give auto, or a file `trepang router acl --print` wrote)")
    from shared.registry import discover

    return acl.render(acl.generate(discover().values(), args.vehicle_id or acl.EVERY_VEHICLE,
                                   linked_routers_from_args(args, parser)))


def _add_link_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", action="append", default=[], type=zenoh_endpoint, metavar="ENDPOINT",
                        help="another router to link to, e.g. the onboard computer's over the tether (repeatable)")
    parser.add_argument("--link-interface", metavar="IF",
                        help="with --acl auto and a tcp/ --connect: the interface the link leaves by; traffic on it "
                             "is the linked router's (nothing may connect to this router over it)")
    parser.add_argument("--link-cn", default="router", metavar="NAME",
                        help="with --acl auto and a tls/ --connect: the common name of the linked router's "
                             "certificate (default %(default)s, as deploy/make-test-ca.sh makes it)")
    parser.add_argument("--vehicle-id", type=vehicle_id, metavar="ID",
                        help="with --acl auto: the one vehicle id the rules allow (default: any)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trepang router",
        description="Run Trepang's Zenoh router (router mode, multicast scouting off). With --users and --acl "
                    "auto the bus is locked down: every session authenticates and may use only the keys its "
                    "service declares. `trepang router acl --print` shows the generated access control.",
        epilog="Example, onboard: trepang router --listen tcp/10.77.0.1:7447 --listen tcp/127.0.0.1:7447 "
               "--acl auto --users users.txt. Topside: trepang router --listen tcp/127.0.0.1:7447 --connect "
               "tcp/10.77.0.1:7447 --link-interface eth1 --password-file router.pw --acl auto --users users.txt")
    parser.add_argument("--listen", action="append", default=None, type=zenoh_endpoint, metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_ENDPOINT}; tls/HOST:PORT "
                             "with --tls-cert/--tls-key)")
    _add_link_options(parser)
    parser.add_argument("--acl", metavar="auto|FILE",
                        help="access control, default deny: auto generates it from the installed ServiceSpecs; a "
                             "FILE is a JSON5 access_control object (as `trepang router acl --print` writes)")
    parser.add_argument("--users", type=_existing_file, metavar="FILE",
                        help="user:password per line: every session must log in as one (a service as its name)")
    parser.add_argument("--user", metavar="NAME",
                        help=f"user this router logs in as on the routers it connects to (default {acl.ROUTER_USER})")
    parser.add_argument("--password-file", type=_existing_file, metavar="FILE",
                        help="the password this router logs in with on the routers it connects to")
    parser.add_argument("--tls-cert", type=_existing_file, metavar="FILE", help="certificate (PEM) for tls/ listeners")
    parser.add_argument("--tls-key", type=_existing_file, metavar="FILE", help="its private key (PEM)")
    parser.add_argument("--tls-ca", type=_existing_file, metavar="FILE",
                        help="CA (PEM) that verifies the routers this one connects to over tls/")
    parser.add_argument("--log-denials", action="store_true",
                        help="print one line for every message the access control refuses (Zenoh's trace of "
                             "access control, filtered; costs CPU on a busy bus)")
    return parser


def acl_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="trepang router acl",
        description="Print the access control `trepang router --acl auto` generates from the installed "
                    "ServiceSpecs (JSON5), to review it or to load a reviewed copy with --acl FILE.")
    parser.add_argument("--print", action="store_true", required=True, help="print the document")
    parser.add_argument("--listen", action="append", default=[], type=zenoh_endpoint, metavar="ENDPOINT",
                        help="the router's listen endpoints (checked against --link-interface)")
    _add_link_options(parser)
    args = parser.parse_args(argv)
    args.acl = "auto"
    print(_acl_document(args, parser), end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["acl"]:
        return acl_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    args.listen = args.listen or [DEFAULT_ROUTER_ENDPOINT]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s", stream=sys.stderr)
    security = security_from_args(args, parser)
    if args.log_denials:
        _DenialReporter().start()
        enable_zenoh_log(DENIAL_LOG)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        serve(args.listen, args.connect, stop, security)
    except BusError as exc:
        log.error("%s", exc)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
