"""Layers that hold: every import under shared/ and services/, read from the source.

* ``shared/`` imports no service's modules (``services.<name>...``); the registry's
  plugin discovery enumerates the bare ``services`` package, which is allowed.
* A service imports only its own package and ``shared``: what two services share
  lives in ``shared/`` or travels over the bus.
* ``missions/`` (scripted missions such as the demo) are clients of the API and the bus:
  they import ``shared`` and no service's modules.
* ``evaluation/`` (harnesses such as ``trepang servo eval``) may import several services'
  plain modules and ``shared``; nothing in ``shared/``, ``services/`` or ``missions/``
  imports it (``shared/cli.py`` registers its commands by name).
* Only ``shared/bus.py`` imports Zenoh.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# Known leaks, each with what remains to move. A leak not listed here fails the test,
# and so does an entry here that no longer leaks (delete it when the move is done).
ALLOWED: set[tuple[str, str]] = set()


def imported_modules(path: Path) -> list[str]:
    """Every absolute module a file imports, at the top or inside a function."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from services.x import y` may name a module y: count both spellings
            names += [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            names.append(f"<relative {'.' * node.level}{node.module or ''}>")
    return names


def leaks(path: Path) -> set[tuple[str, str]]:
    where = path.relative_to(REPO).as_posix()
    parts = where.split("/")
    found: set[tuple[str, str]] = set()
    for name in imported_modules(path):
        chunks = name.split(".")
        if name.startswith("<relative"):
            found.add((where, name))  # relative imports hide which package is meant
        elif chunks[0] == "zenoh" and where != "shared/bus.py":
            found.add((where, "zenoh"))
        elif chunks[0] == "evaluation" and parts[0] != "evaluation":
            found.add((where, name))  # the harness imports the product, never the reverse
        elif chunks[0] == "services" and len(chunks) > 1 and parts[0] != "evaluation":
            if parts[0] in ("shared", "missions") or chunks[1] != parts[1]:
                found.add((where, ".".join(chunks[:3])))
        elif chunks[0] == "tests" and parts[0] in ("shared", "services", "missions", "evaluation"):
            found.add((where, name))  # test tools live under tests/, never imported by the product
    return found


def test_the_layers_hold():
    files = sorted(p for top in ("shared", "services", "missions", "evaluation") for p in (REPO / top).rglob("*.py"))
    assert len(files) > 40
    found = set().union(*(leaks(p) for p in files))
    # `from services.x import y` yields services.x and services.x.y: keep the most precise one
    found = {(f, m) for f, m in found if not any(g == f and n != m and n.startswith(m + ".") for g, n in found)}
    new = sorted(found - ALLOWED)
    assert not new, "imports across the layers (move what is shared to shared/, or use the bus):\n" + "\n".join(
        f"  {f} imports {m}" for f, m in new)
    fixed = sorted(ALLOWED - found)
    assert not fixed, f"these no longer leak: remove them from ALLOWED: {fixed}"


def test_the_walk_sees_a_leak(tmp_path, monkeypatch):
    """The rule itself: a file in one service importing another's module is a leak."""
    fake = tmp_path / "services" / "alpha" / "service.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("import zenoh\nfrom services.beta.model import Net\nfrom services.alpha import helper\n"
                    "def f():\n    from shared import bus\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert leaks(fake) == {("services/alpha/service.py", "zenoh"),
                           ("services/alpha/service.py", "services.beta.model")}


def test_the_harness_may_import_services_but_not_be_imported(tmp_path, monkeypatch):
    harness = tmp_path / "evaluation" / "servo" / "episodes.py"
    harness.parent.mkdir(parents=True)
    harness.write_text("from services.simulator.world import World\nfrom services.detector import inference\n")
    service = tmp_path / "services" / "alpha" / "service.py"
    service.parent.mkdir(parents=True)
    service.write_text("from evaluation.servo.episodes import run_episode\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert leaks(harness) == set()
    assert leaks(service) == {("services/alpha/service.py", "evaluation.servo.episodes"),
                              ("services/alpha/service.py", "evaluation.servo.episodes.run_episode")}
