"""The service registry: how the launcher and the ``trepang`` command find services.

Each package under ``services/`` declares, in its ``__init__.py``, a
``SERVICE = ServiceSpec(...)``. That file must stay import-light (no torch, no
zenoh): ``trepang --help`` and the launcher import every one of them. Adding a
service is adding a folder; neither the launcher nor the CLI is edited.

The restart and health policies are declared here, per service, not implied by
the launcher (dora-rs style).
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field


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
