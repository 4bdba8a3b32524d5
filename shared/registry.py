"""The service registry: how the launcher and the ``trepang`` command find services.

Each package under ``services/`` declares, in its ``__init__.py``, a
``SERVICE = ServiceSpec(...)``. That file must stay import-light (no torch, no
zenoh): ``trepang --help`` and the launcher import every one of them. Adding a
service is adding a folder; neither the launcher nor the CLI is edited.

The restart and health policies are declared here, per service, not implied by
the launcher (dora-rs style), and so is the dataflow: the topics a service reads
(:class:`Input`: queue, drop policy, timeout, as a dora-rs node's ``inputs``), the
topics it publishes, the queries it answers, the queries it asks and whose health
(liveliness tokens) it reads. Topics are
named as in :mod:`shared.topics` (``Topic.name``: ``"camera/forward"``) so that
this module and the ``__init__.py`` files stay free of pydantic; ``trepang graph
--check`` (:mod:`shared.graph`) resolves and checks the names, the bus holds a
running service to its declaration (:meth:`shared.bus.Bus.input`), and a locked-down
router lets each service do exactly what it declares (:mod:`shared.acl`).
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class RestartPolicy:
    """Restart a crashed service after ``initial_backoff_s``, doubling up to
    ``max_backoff_s``; the backoff resets once it has run ``stable_after_s``.
    ``max_restarts`` within one launcher run (None: unlimited)."""

    enabled: bool = True
    initial_backoff_s: float = 0.5
    max_backoff_s: float = 10.0
    stable_after_s: float = 30.0
    max_restarts: int | None = None


InputPolicy = Literal["latest", "drop_oldest", "drop_newest", "callback"]
INPUT_POLICIES: tuple[str, ...] = ("latest", "drop_oldest", "drop_newest", "callback")

# Every service publishes these through the runtime (shared.runtime, shared.logs):
# its log records and its 1 Hz stats. They need no declaration.
RUNTIME_OUTPUTS: tuple[str, ...] = ("log", "stats")

# The input name of "every topic, as raw bytes" (the recorder's subscribe_raw).
EVERY_TOPIC = "**"
# The ``watches`` entry of "the health of every service".
EVERY_SERVICE = "*"


@dataclass(frozen=True)
class Input:
    """One stream a service reads, with how it is held (a dora-rs node's input).

    ``policy``:

    * ``latest`` — only the newest message is kept (a control loop's input);
      ``timeout_s`` is when the held value is stale and the reader treats it as
      absent (``LatestValue.fresh()``);
    * ``drop_oldest`` / ``drop_newest`` — a bounded queue of ``queue`` messages;
      when full the oldest is dropped (recent data matters) or the new one is
      (events processed in order); drops are counted;
    * ``callback`` — every message is handed to the service on arrival.

    There is no ``block`` policy: a reader that blocks holds Zenoh's callback
    thread, and then nothing else arrives on the session.

    ``optional``: the stream may have no producer on the bus and the service
    works without it (its silence is handled as a timeout); ``trepang graph
    --check`` notes it instead of failing."""

    topic: str
    policy: InputPolicy = "latest"
    queue: int = 1
    timeout_s: float | None = None
    optional: bool = False
    note: str = ""

    def __post_init__(self) -> None:
        if self.policy not in INPUT_POLICIES:
            raise ValueError(f"input {self.topic!r}: policy {self.policy!r} is not one of {', '.join(INPUT_POLICIES)}")
        if self.queue < 1:
            raise ValueError(f"input {self.topic!r}: queue must be at least 1")
        if self.timeout_s is not None and self.timeout_s <= 0:
            raise ValueError(f"input {self.topic!r}: timeout_s must be positive")

    def describe(self) -> str:
        """``latest, stale after 0.3 s`` / ``queue of 8, drop_oldest`` / ``callback``."""
        if self.policy == "latest":
            text = "latest"
        elif self.policy == "callback":
            text = "callback"
        else:
            text = f"queue of {self.queue}, {self.policy}"
        if self.timeout_s is not None:
            text += f", stale after {self.timeout_s:g} s"
        if self.optional:
            text += ", optional"
        return text


@dataclass(frozen=True)
class ExternalSource:
    """A producer outside Trepang's services (a real eye tracker, a third-party
    camera driver): what it publishes, so that its consumers are not orphans.
    A package declares them as ``SOURCES = (ExternalSource(...), ...)``."""

    name: str
    description: str
    outputs: tuple[str, ...]


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    module: str                    # run as ``python -m <module>``
    description: str
    order: int = 50                # start order: low first (vehicle before consumers)
    default: bool = True           # started by ``trepang up`` without --only
    uses_torch: bool = False       # runs a neural network (exempt from the lean-process target)
    cli: str | None = None         # "package.module:register" adding ``trepang`` subcommands
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    args: tuple[str, ...] = ()     # extra command-line arguments for the process
    ready_after_s: float = 2.0     # how long it may take to declare its health token
    # The dataflow (topic names as in shared.topics; see Input):
    inputs: tuple[Input, ...] = ()       # topics it subscribes to
    outputs: tuple[str, ...] = ()        # topics it publishes (log and stats are implied)
    serves: tuple[str, ...] = ()         # query topics it answers
    calls: tuple[str, ...] = ()          # query topics it asks
    watches: tuple[str, ...] = ()        # services whose health (liveliness tokens) it reads; "*": all

    def watches_health_of(self, service: str) -> bool:
        return EVERY_SERVICE in self.watches or service in self.watches

    def input(self, topic: str) -> Input | None:
        """The declaration of input ``topic``, or None."""
        return next((i for i in self.inputs if i.topic == topic), None)

    def publishes(self, topic: str) -> bool:
        return topic in self.outputs or topic in RUNTIME_OUTPUTS


def spec_for(name: str) -> ServiceSpec | None:
    """The spec of installed service ``name`` (importing only its package), or None."""
    import importlib.util

    try:
        if importlib.util.find_spec(f"services.{name}") is None:
            return None
        spec = getattr(importlib.import_module(f"services.{name}"), "SERVICE", None)
    except (ImportError, ValueError):
        return None
    return spec if isinstance(spec, ServiceSpec) and spec.name == name else None


def discover_sources() -> list[ExternalSource]:
    """Every external producer the service packages declare (their ``SOURCES``)."""
    import services

    found: list[ExternalSource] = []
    for info in pkgutil.iter_modules(services.__path__):
        if info.ispkg:
            module = importlib.import_module(f"services.{info.name}")
            found.extend(s for s in getattr(module, "SOURCES", ()) if isinstance(s, ExternalSource))
    return found


def discover() -> dict[str, ServiceSpec]:
    """Every service package's SERVICE spec, by name, in start order."""
    import services

    found: list[ServiceSpec] = []
    for info in pkgutil.iter_modules(services.__path__):
        if not info.ispkg:
            continue
        module = importlib.import_module(f"services.{info.name}")
        spec = getattr(module, "SERVICE", None)
        if isinstance(spec, ServiceSpec):
            found.append(spec)
    found.sort(key=lambda s: (s.order, s.name))
    return {spec.name: spec for spec in found}
