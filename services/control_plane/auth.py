"""The control plane's bearer token.

Mutating calls need ``Authorization: Bearer <token>``. The token comes from
settings (``TREPANG_CONTROL_PLANE_TOKEN``), or from the file that
``TREPANG_CONTROL_PLANE_TOKEN_FILE`` names (a Docker or compose secret,
``/run/secrets/control_plane_token``: the token stays out of the environment); if
neither is set, one is generated at first start, stored in the state directory with
mode 0600 and printed once, on the terminal only (never logged, never published on
the bus).
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path

from shared.settings import read_secret_file

TOKEN_FILE = "control_plane.token"


def load_or_create_token(configured: str | None, state_dir: Path) -> tuple[str, Path | None, bool]:
    """(token, file it lives in or None if from settings, created now?)."""
    if configured:
        return configured, None, False
    path = Path(state_dir) / TOKEN_FILE
    if path.exists():
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            os.chmod(path, 0o600)  # someone loosened it; a token readable by others is no token
        token = path.read_text().strip()
        if token:
            return token, path, False
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(token + "\n")
    os.chmod(path, 0o600)
    return token, path, True


def read_token_file(path: Path) -> str:
    """The token a file holds (a ValueError that says what to do when it cannot serve)."""
    return read_secret_file(path, f"the token file {path}", "the API's bearer token (or give the token "
                            "in TREPANG_CONTROL_PLANE_TOKEN)")


def token_matches(expected: str, given: str | None) -> bool:
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())
