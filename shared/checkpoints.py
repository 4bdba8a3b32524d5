"""Model checkpoints on disk, the same for every service that has one (detector, gaze encoder,
policy): written atomically, read back as plain data only, refused with a reason, and watched
for replacement while a service runs. What a checkpoint holds is each service's own.

torch is imported inside the functions: a service's settings and the CLI import this module
without it.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from shared.settings import write_atomic


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, unreadable, not the kind asked for), with the reason."""


def save_torch(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` the dict so that a reader (a service reloading it live) sees the old file or
    the new one, never half, and a crash mid-save leaves the old one."""
    import torch

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(Path(path), buffer.getvalue())


def load_torch(path: Path, fmt: str, what: str, missing: str, version: int | None = None,
               map_location: Any = "cpu") -> dict[str, Any]:
    """The checkpoint dict at ``path``, loaded with ``weights_only`` (plain data only), whose
    ``format`` is ``fmt`` and whose ``format_version``, when ``version`` is given, is not newer.
    ``what`` names the kind in the refusal ("a policy checkpoint"); ``missing`` is the whole
    message for an absent file (it says how to make one)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise CheckpointError(missing)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise CheckpointError(f"{path} is not a readable checkpoint: {type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise CheckpointError(f"{path} is not {what} (format {fmt!r})")
    if version is not None and int(ckpt.get("format_version", 0)) > version:
        raise CheckpointError(f"{path}: checkpoint format {ckpt['format_version']} is newer than this Trepang's")
    return ckpt


class FileWatch:
    """Has the file been replaced since it was last looked at? (its modification time; a missing
    file is no change, so a model being copied in is picked up once it is there)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.mtime = self._stat()

    def _stat(self) -> float | None:
        try:
            return self.path.stat().st_mtime
        except OSError:
            return None

    def mark(self) -> None:
        """The file as it is now counts as seen (just before loading it)."""
        self.mtime = self._stat()

    def changed(self) -> bool:
        mtime = self._stat()
        changed = mtime is not None and mtime != self.mtime
        self.mtime = mtime
        return changed
