"""Topic filters: Zenoh key-expression patterns, matched without a Zenoh session.

``--topics`` takes either a full key expression (``trepang/*/camera/**``) or one
relative to the vehicle (``camera/forward``, ``gaze/*``, ``log/**``), which is
expanded to ``trepang/<vehicle>/<pattern>``. As in Zenoh, ``*`` matches exactly
one chunk and ``**`` any number of chunks (zero included).
"""

from __future__ import annotations

from functools import lru_cache

from shared.topics import ROOT


def full_pattern(pattern: str, vehicle: str) -> str:
    pattern = pattern.strip().strip("/")
    if not pattern:
        raise ValueError("empty topic pattern")
    if any(c in pattern for c in " ?#[]"):
        raise ValueError(f"topic pattern {pattern!r} has characters a key expression cannot hold")
    if pattern == ROOT or pattern.startswith(ROOT + "/") or pattern.startswith("**"):
        return pattern
    return f"{ROOT}/{vehicle}/{pattern}"


@lru_cache(maxsize=4096)
def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pattern:
        return not key
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(rest, key[1:])
    return False


def matches(pattern: str, key: str) -> bool:
    """Whether a concrete key lies in the key expression ``pattern``."""
    return _match(tuple(pattern.split("/")), tuple(key.split("/")))


def matches_any(patterns: list[str] | tuple[str, ...], key: str) -> bool:
    return not patterns or any(matches(p, key) for p in patterns)


def with_vehicle(key: str, vehicle: str) -> str:
    """The same key on another vehicle: ``trepang/rov1/cmd/pilot`` -> ``trepang/<vehicle>/cmd/pilot``."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"{key!r} is not a Trepang key")
    return f"{ROOT}/{vehicle}/{parts[2]}"
