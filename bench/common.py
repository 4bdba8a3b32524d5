"""What the service benchmarks share: the verdict words of their tables, and waiting for a
service under test to have loaded its model (read from its 1 Hz stats)."""

from __future__ import annotations

import time


def verdict(ok: bool) -> str:
    return "met" if ok else "**missed**"


def wait_for_model(stats: list, what: str, timeout_s: float) -> None:
    """Return once the newest of ``stats`` (a service's ``ServiceStats``, appended by a
    subscription) names a loaded model; exit with the service's own reason after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not (stats and stats[-1].detail.get("model")) and time.monotonic() < deadline:
        time.sleep(0.2)
    if not (stats and stats[-1].detail.get("model")):
        raise SystemExit(f"{what} did not load its model in {timeout_s:g} s: "
                         f"{stats[-1].detail.get('model_error') if stats else 'no stats'}")
