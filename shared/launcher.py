"""``trepang up``: the stack as supervised child processes on loopback.

Topology (decided here, see README "Architecture"): one Zenoh router, started
first by the launcher on ``tcp/127.0.0.1:<port>`` (7447 by default), and every
service a Zenoh *client* of it. One router rather than a peer mesh because it
is what a real deployment has (topside router linked to the onboard one), it
gives one place to attach zenohd, Foxglove bridges or a second machine, and
with multicast scouting off a mesh would need every endpoint listed anyway.

Time: ``--speedup K`` starts the simulator K times faster than real time and tells every
service (``TREPANG_SPEEDUP``, read by :func:`shared.clock.nominal_speedup`) so that their
control loops keep their rate in simulated time; their timeouts and dt already come from
the vehicle clock (DESIGN.md "Clocks"). Where the CPU cannot keep up the simulator runs
slower than K and the stack with it: a run gets slower, never different.

Lockstep: when it starts both the simulator and a detector, the launcher turns the
simulator's lockstep on (``TREPANG_SIMULATOR_LOCKSTEP``): the simulated world never runs more
than a fraction of a second ahead of the detector's answers to its frames, so a detector
that cannot keep up (a loaded machine, a high ``--speedup``) slows the world down instead
of feeding the servo stale detections. ``lockstep=False`` (``trepang up --no-lockstep``)
leaves it off; a ``TREPANG_SIMULATOR_LOCKSTEP`` already in the environment is kept.

Options: ``--vehicle-id`` (the bus id) and ``--mavlink`` (the vehicle's MAVLink address: the
gateway connects there and the simulator is not started) are checked when they are parsed
(:mod:`shared.cli_options`), so a wrong one stops ``trepang up`` with exit status 2, naming
the option, before any process starts.

Locked down (``secure=DIR``, ``trepang up --secure DIR``): the launcher makes a password
for each service it starts in DIR (kept across runs), starts the router with ``--acl auto
--users DIR/users.txt`` and gives each child its own user (the service's name) and password
file: the bus as compose runs it, on loopback (docs/bus.md).

Supervision: each service's :class:`~shared.registry.RestartPolicy` (backoff
doubling from 0.5 s to 10 s, reset after 30 s of stable running). Children get
PR_SET_PDEATHSIG so they die with the launcher even if it is killed with -9;
on Ctrl-C or SIGTERM every child is sent SIGTERM, and whatever has not exited
2.5 s later is killed, so nothing outlives ``trepang up``.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable

import psutil

from shared.cli_options import (add_vehicle_id_options, loopback_endpoints, mavlink_address,
                                vehicle_id_from_environment, zenoh_endpoint)
from shared.registry import RestartPolicy, ServiceSpec, discover

_PR_SET_PDEATHSIG = 1
STOP_TIMEOUT_S = 2.5


def free_port() -> int:
    """A TCP port on 127.0.0.1 free right now (for tests and ``--router-port 0``)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def stop_processes(processes: list, timeout_s: float = 5.0) -> None:
    """SIGTERM each process we started (the last started first), then SIGKILL any still alive
    after ``timeout_s``: for tools and benchmarks that start services by hand."""
    for process in reversed(processes):
        if process.poll() is None:
            process.terminate()
    for process in processes:
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


ROUTER_SPEC = ServiceSpec(name="router", module="shared.router", description="Zenoh router", order=0,
                          restart=RestartPolicy(initial_backoff_s=0.2))


@dataclass
class Child:
    spec: ServiceSpec
    argv: list[str]
    process: subprocess.Popen | None = None
    state: str = "stopped"      # starting, running, backoff, stopped, failed
    restarts: int = 0
    started_at: float = 0.0
    next_start: float = 0.0
    backoff: float = 0.0
    last_exit: int | None = None
    ps: psutil.Process | None = field(default=None, repr=False)
    env: dict[str, str] = field(default_factory=dict)   # this child's own additions (its bus user)

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process and self.process.poll() is None else None


class Launcher:
    def __init__(self, specs: Iterable[ServiceSpec], router_endpoint: str | None = None,
                 start_router: bool = True, env: dict[str, str] | None = None,
                 output: IO[str] | None = None, vehicle: str = "rov1", quiet: bool = False,
                 speedup: float | None = None, lockstep: bool | None = None, secure: Path | None = None,
                 router_args: Iterable[str] = (), router_listen: list[str] | None = None) -> None:
        """``router_endpoint``: where the services reach the router; ``router_listen``: where
        the router it starts listens, when not only there (``tcp/0.0.0.0:7447``: other
        machines may join; the services still connect over loopback)."""
        self.router_endpoint = router_endpoint or f"tcp/127.0.0.1:{7447}"
        self.start_router = start_router
        self.vehicle = vehicle
        self.output = output or sys.stderr
        self.quiet = quiet
        self.env = dict(os.environ)
        self.env.update({
            "PYTHONUNBUFFERED": "1",
            "TREPANG_VEHICLE": vehicle,
            "TREPANG_BUS__MODE": "client",
            "TREPANG_BUS__CONNECT": json.dumps([self.router_endpoint]),
        })
        if speedup is not None:
            self.env.update(speedup_env(speedup))
        specs = list(specs)
        self.env.update(lockstep_env([s.name for s in specs], lockstep, self.env))
        self.env.update(env or {})
        self.children: list[Child] = []
        self.credentials = None
        if secure is not None:
            from shared.acl import make_credentials   # not for `trepang --help`: it imports pydantic

            # every installed service, so that one started by hand later finds its password too
            self.credentials = make_credentials(secure, list(dict.fromkeys([*discover(), *(s.name for s in specs)])))
        router_args = list(router_args)
        if self.credentials is not None:
            router_args += ["--acl", "auto", "--users", str(self.credentials.users_file)]
        if start_router:
            listen = [arg for endpoint in (router_listen or [self.router_endpoint]) for arg in ("--listen", endpoint)]
            self.children.append(Child(ROUTER_SPEC, [sys.executable, "-m", ROUTER_SPEC.module, *listen, *router_args]))
        for spec in specs:
            self.children.append(Child(spec, [sys.executable, "-m", spec.module, *spec.args],
                                       env=self._bus_user_env(spec.name)))
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._supervisor: threading.Thread | None = None

    def _bus_user_env(self, name: str) -> dict[str, str]:
        if self.credentials is None:
            return {}
        return {"TREPANG_BUS__USER": name, "TREPANG_BUS__PASSWORD_FILE": str(self.credentials.password_file(name))}

    # ------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        try:
            self.output.write(text + "\n")
            self.output.flush()
        except ValueError:
            pass

    def _pump(self, child: Child, stream: IO[bytes]) -> None:
        name = child.spec.name
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            if self.quiet and not any(w in line for w in ("WARNING", "ERROR", "CRITICAL", "Traceback")):
                continue
            self.say(f"[{name}] {line}")
        stream.close()

    # ------------------------------------------------------------------ processes
    def _spawn(self, child: Child) -> None:
        child.process = subprocess.Popen(child.argv, env={**self.env, **child.env}, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        child.ps = psutil.Process(child.process.pid)
        try:
            child.ps.cpu_percent(None)
        except psutil.Error:
            pass
        child.state, child.started_at = "running", time.monotonic()
        threading.Thread(target=self._pump, args=(child, child.process.stdout), daemon=True).start()
        self.say(f"[up] {child.spec.name}: started, pid {child.process.pid}")

    def start(self) -> None:
        for child in self.children:
            self._spawn(child)
            if child.spec is ROUTER_SPEC:
                self._wait_port(self.router_endpoint, 5.0)
        self._supervisor = threading.Thread(target=self._supervise, name="supervisor", daemon=True)
        self._supervisor.start()

    @staticmethod
    def _wait_port(endpoint: str, timeout: float) -> None:
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                with socket.create_connection((host, int(port)), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)

    def _supervise(self) -> None:
        while not self._stopping.is_set():
            now = time.monotonic()
            with self._lock:
                for child in self.children:
                    proc = child.process
                    if child.state == "running" and proc is not None and proc.poll() is not None:
                        child.last_exit = proc.returncode
                        policy = child.spec.restart
                        if not policy.enabled or (policy.max_restarts is not None
                                                  and child.restarts >= policy.max_restarts):
                            child.state = "failed"
                            self.say(f"[up] {child.spec.name}: exited with {proc.returncode}; not restarting (policy)")
                            continue
                        ran = now - child.started_at
                        child.backoff = policy.initial_backoff_s if (ran >= policy.stable_after_s or child.backoff == 0) \
                            else min(child.backoff * 2, policy.max_backoff_s)
                        child.state, child.next_start = "backoff", now + child.backoff
                        self.say(f"[up] {child.spec.name}: exited with {proc.returncode} after {ran:.1f} s; "
                                 f"restarting in {child.backoff:.1f} s")
                    elif child.state == "backoff" and now >= child.next_start and not self._stopping.is_set():
                        child.restarts += 1
                        self._spawn(child)
            self._stopping.wait(0.1)

    def stop(self) -> None:
        """SIGTERM every child (services first, the router last), SIGKILL what is
        still alive after the grace time."""
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=1.0)
        with self._lock:
            order = [c for c in reversed(self.children) if c.spec is not ROUTER_SPEC] + \
                    [c for c in self.children if c.spec is ROUTER_SPEC]
            services = [c for c in order if c.spec is not ROUTER_SPEC]
            routers = [c for c in order if c.spec is ROUTER_SPEC]
            for group in (services, routers):
                for child in group:
                    if child.process and child.process.poll() is None:
                        child.process.send_signal(signal.SIGTERM)
                deadline = time.monotonic() + STOP_TIMEOUT_S
                for child in group:
                    if child.process is None:
                        continue
                    try:
                        child.process.wait(timeout=max(0.0, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        self.say(f"[up] {child.spec.name}: did not stop in {STOP_TIMEOUT_S} s, killing")
                        child.process.kill()
                        child.process.wait()
                    child.state = "stopped"

    # ------------------------------------------------------------------ status
    def status(self) -> list[dict]:
        rows = []
        with self._lock:
            for child in self.children:
                rss = cpu = None
                if child.pid and child.ps is not None:
                    try:
                        rss = child.ps.memory_info().rss / 2**20
                        cpu = child.ps.cpu_percent(None)
                    except psutil.Error:
                        pass
                rows.append({"name": child.spec.name, "state": child.state, "pid": child.pid,
                             "restarts": child.restarts, "rss_mb": rss, "cpu_pct": cpu,
                             "uses_torch": child.spec.uses_torch, "last_exit": child.last_exit})
        return rows

    def status_table(self) -> str:
        lines = [f"{'service':<18}{'state':<10}{'pid':>8}{'restarts':>10}{'RSS MB':>9}{'CPU %':>8}"]
        for row in self.status():
            rss = f"{row['rss_mb']:.0f}" if row["rss_mb"] is not None else "-"
            cpu = f"{row['cpu_pct']:.0f}" if row["cpu_pct"] is not None else "-"
            lines.append(f"{row['name']:<18}{row['state']:<10}{row['pid'] or '-':>8}{row['restarts']:>10}"
                         f"{rss:>9}{cpu:>8}")
        return "\n".join(lines)

    def __enter__(self) -> "Launcher":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def speedup_env(speedup: float) -> dict[str, str]:
    """The environment that runs the stack ``speedup`` times faster than real time: the
    simulator's own clock, and the nominal pace every service's loop keeps."""
    if not (speedup >= 0.0):
        raise ValueError(f"speedup must be >= 0 (0: as fast as possible), got {speedup}")
    return {"TREPANG_SPEEDUP": str(speedup), "TREPANG_SIMULATOR_SPEEDUP": str(speedup)}


LOCKSTEP_ENV = "TREPANG_SIMULATOR_LOCKSTEP"


def lockstep_env(names: list[str], lockstep: bool | None, environ: dict[str, str]) -> dict[str, str]:
    """The simulator's lockstep setting for a stack of the services ``names``: ``lockstep``
    when given; else on when the stack has both the simulator and the detector, unless the
    environment already says."""
    if lockstep is not None:
        return {LOCKSTEP_ENV: "true" if lockstep else "false"}
    if LOCKSTEP_ENV in environ or not {"simulator", "detector"} <= set(names):
        return {}
    return {LOCKSTEP_ENV: "true"}


def select(specs: dict[str, ServiceSpec], only: list[str] | None, without: list[str] | None) -> list[ServiceSpec]:
    for name in (only or []) + (without or []):
        if name not in specs:
            raise SystemExit(f"unknown service {name!r}; known: {', '.join(specs)}")
    if only:
        chosen = [specs[n] for n in specs if n in only]
    else:
        chosen = [s for s in specs.values() if s.default]
    return [s for s in chosen if s.name not in (without or [])]


def _port(text: str) -> int:
    import argparse

    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port (0-65535)")
    return int(text)


def _speedup(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def vehicle_address_env(chosen: list[ServiceSpec], mavlink: str | None, only: list[str] | None,
                        parser) -> tuple[list[ServiceSpec], dict[str, str]]:
    """``up --mavlink ADDRESS``: the gateway connects to that vehicle, and the simulator
    is not started unless ``--only`` names it (it would be a second vehicle)."""
    if mavlink is None:
        return chosen, {}
    if not any(s.name == "vehicle_gateway" for s in chosen):
        parser.error(f"--mavlink {mavlink} is the vehicle_gateway's vehicle address, "
                     "but the vehicle_gateway is not among the services started")
    chosen = [s for s in chosen if s.name != "simulator" or "simulator" in (only or [])]
    return chosen, {"TREPANG_VEHICLE_GATEWAY_MAVLINK": mavlink}


def up(args) -> int:
    specs = discover()
    try:
        chosen = select(specs, args.only, args.without)
    except SystemExit as exc:
        args.up_parser.error(str(exc))
    vehicle = args.vehicle_id or vehicle_id_from_environment(args.up_parser)
    chosen, env = vehicle_address_env(chosen, args.mavlink, args.only, args.up_parser)
    port = free_port() if args.router_port == 0 else args.router_port
    if args.router and args.router_listen:
        args.up_parser.error("--router-listen is for the router `trepang up` starts; --router names one already running")
    endpoint = args.router or (loopback_endpoints(args.router_listen)[0] if args.router_listen
                               else f"tcp/127.0.0.1:{port}")
    launcher = Launcher(chosen, endpoint, start_router=args.router is None, vehicle=vehicle,
                        quiet=args.quiet, speedup=args.speedup, lockstep=args.lockstep, env=env,
                        secure=args.secure, router_listen=args.router_listen)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if launcher.credentials is not None:
        launcher.say(f"[up] locked bus: access control from the ServiceSpecs, each service's password in "
                     f"{launcher.credentials.folder}")
    launcher.say(f"[up] router {endpoint}; services: {', '.join(s.name for s in chosen) or '(none)'}"
                 + ("; simulator in lockstep with the detector" if launcher.env.get(LOCKSTEP_ENV) == "true"
                    and "simulator" in {s.name for s in chosen} else ""))
    launcher.start()
    try:
        while not stop.wait(args.status_interval):
            launcher.say(launcher.status_table())
    finally:
        launcher.say("[up] stopping")
        launcher.stop()
        launcher.say("[up] all stopped")
    return 0


def add_parser(sub) -> None:
    import argparse

    parser = sub.add_parser("up", help="start the stack as supervised processes on loopback",
                            description="Start the Zenoh router and the services, restart crashed ones with "
                                        "backoff, print each one's state, RSS and CPU; Ctrl-C stops everything.")
    parser.add_argument("--only", nargs="+", metavar="SERVICE", help="start only these services")
    parser.add_argument("--without", nargs="+", metavar="SERVICE", help="start all default services but these")
    parser.add_argument("--router-port", type=_port, default=7447, help="port of the router on 127.0.0.1 (0: any free)")
    parser.add_argument("--router", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="use this existing router (zenohd), e.g. tcp/127.0.0.1:7447, instead of starting one")
    parser.add_argument("--router-listen", action="append", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="where the router it starts listens instead of 127.0.0.1 (repeatable), e.g. "
                             "tcp/0.0.0.0:7447 so that a topside router or a GPU host can join; the services "
                             "connect over loopback")
    add_vehicle_id_options(parser)
    parser.add_argument("--mavlink", type=mavlink_address, metavar="ADDRESS",
                        help="the vehicle's MAVLink address, e.g. tcp:127.0.0.1:5760 for ArduSub SITL: the gateway "
                             "connects there and the simulator is not started (unless --only names it)")
    parser.add_argument("--status-interval", type=float, default=10.0, help="seconds between status tables")
    parser.add_argument("--quiet", action="store_true", help="show only warnings and errors from services")
    parser.add_argument("--speedup", type=_speedup, metavar="K",
                        help="run the simulator and every service's loop K times faster than real time "
                             "(0: as fast as the CPU allows); timeouts count simulated seconds")
    parser.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None,
                        help="hold the simulated world to the detector's pace (default: on when both the "
                             "simulator and a detector are started; --no-lockstep: off)")
    parser.add_argument("--secure", type=Path, metavar="DIR",
                        help="lock the bus down: a password per service in DIR (made if missing, kept), the router "
                             "with --acl auto --users DIR/users.txt, each service logged in as its own user")
    parser.set_defaults(func=up, up_parser=parser)
