"""The service runtime: the base every Trepang service process runs on.

A service is a subclass of :class:`Service` with a settings class; its
``service.py`` ends with ``sys.exit(run_service(MyService))``. The runtime gives it:

* settings from ``TREPANG_*`` environment variables and an optional config file
  (``--config``), listed with their variable names by ``--help``;
* logs to stderr and to the bus as ``foxglove.Log`` records;
* the bus session, with one liveliness token for this instance (its health; where
  ``TREPANG_HEALTH_DIR`` is set, its bus identity is written there for ``trepang health``);
* :class:`~shared.schemas.ServiceStats` once a second (RSS, CPU, dropped bad
  messages per key), which the control plane and ``trepang up`` show;
* a service whose own job does not need the bus (``bus_off_note``, the simulator)
  still starts where no router answers: it says "bus off: ..." once and joins a
  router started later;
* a graceful stop on SIGTERM or SIGINT: ``stop`` is set, the service returns
  from :meth:`Service.run`, everything is closed. A service that has not
  finished 2 s after the signal is ended hard, so a supervisor's stop is
  always bounded.

The runtime imports no neural-network library: a service that does not run a
model stays small (see ``bench/`` and the README for the RSS figures).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import psutil

from shared import health, topics
from shared.bus import Bus, BusError, open_bus
from shared.cli_options import add_vehicle_id_options, zenoh_endpoint
from shared.logs import attach_bus, detach, setup_logging
from shared.schemas import ServiceStats
from shared.settings import ServiceSettings, set_config_file

STOP_GRACE_S = 2.0


class Service:
    """Base class of a service. Override :meth:`start` (declare inputs and
    outputs), :meth:`run` (the main loop, returning when ``stop`` is set) and
    optionally :meth:`close` and :meth:`stats_detail`."""

    Settings: ClassVar[type[ServiceSettings]] = ServiceSettings
    description: ClassVar[str] = ""
    # What the service loses while no router answers, for a service whose own job does
    # not need the bus (the simulator serves MAVLink): started where no router answers,
    # it says "bus off: ..." with this note, runs, and joins the router when one appears.
    # Empty: the service needs the bus and exits 3 without a router.
    bus_off_note: ClassVar[str] = ""

    def __init__(self, settings: ServiceSettings, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.log = logging.getLogger(f"trepang.{self.name()}")
        self.state = "running"

    @classmethod
    def name(cls) -> str:
        return cls.Settings.SERVICE_NAME or cls.__name__.lower()

    def start(self) -> None:
        """Declare subscriptions and publishers. Called once, before :meth:`run`."""

    def run(self, stop: threading.Event) -> None:
        """The main loop. The default waits for the stop signal (callback-only services)."""
        stop.wait()

    def close(self) -> None:
        """Release resources. The bus is closed by the runtime after this."""

    def stats_detail(self) -> dict[str, Any]:
        """Extra figures for this instance's ServiceStats (frames processed, queue sizes)."""
        return {}

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add this service's own command-line options (e.g. the simulator's --seed)."""

    @classmethod
    def settings_overrides(cls, args: argparse.Namespace) -> dict[str, Any]:
        """Settings values from this service's own options; they win over the environment."""
        return {}


def settings_help(settings_cls: type[ServiceSettings]) -> str:
    lines = ["settings (environment variable, default: description):"]
    for name, field in settings_cls.model_fields.items():
        default = field.get_default(call_default_factory=True)
        if hasattr(default, "model_dump"):
            default = default.model_dump()
        desc = field.description or ""
        lines.append(f"  {settings_cls.env_name(name)} = {default!r}")
        if desc:
            lines.append(textwrap.indent(textwrap.fill(desc, 70), "      "))
    lines.append("nested values (bus) take JSON or NAME__FIELD, e.g. TREPANG_BUS__CONNECT='[\"tcp/127.0.0.1:7447\"]'")
    lines.append("a config file (TOML/JSON) holds shared keys at top level and this service's in a "
                 f"[{settings_cls.SERVICE_NAME}] table")
    return "\n".join(lines)


def build_parser(service_cls: type[Service]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"trepang run {service_cls.name()}",
        description=service_cls.description or (service_cls.__doc__ or "").strip().split("\n")[0],
        epilog=settings_help(service_cls.Settings),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", type=Path, help="config file (TOML or JSON); also TREPANG_CONFIG")
    add_vehicle_id_options(parser)
    parser.add_argument("--router", action="append", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    parser.add_argument("--print-settings", action="store_true", help="print the effective settings and exit")
    service_cls.add_arguments(parser)
    return parser


class _Stats(threading.Thread):
    def __init__(self, service: Service, bus: Bus, stop: threading.Event) -> None:
        super().__init__(name="stats", daemon=True)
        self.service, self.bus, self.stop = service, bus, stop
        self.process = psutil.Process()
        self.publisher = bus.publisher(topics.STATS, service.name(), bus.instance)

    def run(self) -> None:
        self.process.cpu_percent(None)
        while not self.stop.wait(1.0):
            try:
                detail = self.service.stats_detail()
                self.publisher.put(ServiceStats(
                    service=self.service.name(), instance=self.bus.instance, pid=os.getpid(),
                    state=self.service.state, rss_mb=self.process.memory_info().rss / 2**20,
                    cpu_pct=self.process.cpu_percent(None), dropped=self.bus.dropped(), detail=detail))
            except Exception:
                if not self.stop.is_set():
                    logging.getLogger("trepang.runtime").exception("stats publish failed")


def _hard_exit_after(delay: float) -> None:
    def fire() -> None:
        time.sleep(delay)
        sys.stderr.write(f"service did not stop within {delay:.1f} s of the signal; ending hard\n")
        sys.stderr.flush()
        os._exit(1)

    threading.Thread(target=fire, name="stop-watchdog", daemon=True).start()


def _open_bus_off(service_cls: type[Service], settings: ServiceSettings, log: logging.Logger,
                  stop: threading.Event) -> Bus:
    """The bus of a service started where no router answers: said once, then a session
    that keeps dialling the router; a router started later is joined (and said so)."""
    where = ", ".join(settings.bus.connect)
    log.warning("bus off: no Zenoh router at %s; %s (start `trepang router` or use `trepang up`)",
                where, service_cls.bus_off_note)
    bus = open_bus(settings.bus, settings.vehicle, service_cls.name(), keep_dialling=True)

    def say_when_joined() -> None:
        while not stop.wait(0.5) and not bus.closed:
            try:
                joined = bus.routers() > 0
            except Exception:   # the session closed under us at the stop
                return
            if joined:
                log.info("bus on: joined the Zenoh router at %s", where)
                return

    threading.Thread(target=say_when_joined, name="bus-off", daemon=True).start()
    return bus


def run_service(service_cls: type[Service], argv: list[str] | None = None) -> int:
    """Parse the command line, load settings, open the bus, run the service until
    SIGTERM/SIGINT, close everything. Returns the process exit code."""
    args = build_parser(service_cls).parse_args(argv)
    set_config_file(args.config)
    overrides: dict[str, Any] = dict(service_cls.settings_overrides(args))
    if args.vehicle_id:
        overrides["vehicle"] = args.vehicle_id
    if args.log_level:
        overrides["log_level"] = args.log_level
    try:
        settings = service_cls.Settings(**overrides)
        if args.router:
            settings.bus = settings.bus.model_copy(update={"connect": args.router})
        # TREPANG_VEHICLE or a config file may hold what --vehicle-id would have refused
        topics.check_chunk(settings.vehicle, "vehicle id (--vehicle-id, TREPANG_VEHICLE)")
    except Exception as exc:
        print(f"{service_cls.name()}: bad settings: {exc}", file=sys.stderr)
        return 2
    if args.print_settings:
        print(settings.model_dump_json(indent=2))
        return 0

    log = setup_logging(service_cls.name(), settings.log_level)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        if not stop.is_set():
            log.info("received %s, stopping", signal.Signals(signum).name)
            stop.set()
            _hard_exit_after(STOP_GRACE_S)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    try:
        bus = open_bus(settings.bus, settings.vehicle, service_cls.name())
    except BusError as exc:
        if not service_cls.bus_off_note:
            log.error("%s", exc)
            return 3
        try:
            bus = _open_bus_off(service_cls, settings, log, stop)
        except BusError as again:
            log.error("%s", again)
            return 3
    handler = attach_bus(bus, service_cls.name(), settings.log_level)
    service: Service | None = None
    announced = None
    code = 0
    try:
        service = service_cls(settings, bus)
        service.start()
        bus.declare_health()
        announced = health.announce(service_cls.name(), bus.instance, settings.vehicle, settings.bus.connect)
        _Stats(service, bus, stop).start()
        log.info("%s started (instance %s, pid %d)", service_cls.name(), bus.instance, os.getpid())
        service.run(stop)
    except Exception:
        log.exception("%s failed", service_cls.name())
        code = 1
    finally:
        stop.set()
        health.withdraw(announced)
        if service is not None:
            try:
                service.close()
            except Exception:
                log.exception("close failed")
        log.info("%s stopped", service_cls.name())
        detach(handler)
        bus.close()
    return code
