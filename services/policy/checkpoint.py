"""Policy checkpoints: weights with everything needed to run them again.

A ``torch.save`` dict, loaded with ``weights_only=True`` (plain data only): ``format``,
``format_version``, ``model`` (:class:`~services.policy.models.PolicyConfig`), ``classes``
(the command class table, :meth:`~services.policy.discretise.CommandClasses.to_dict`),
``normalisation`` (the depth range; the image mean and std for the spatial-softmax baseline),
``fps`` (the rate of the demonstrations' steps: the live policy steps at it), ``gaze_encoder``
(the features' model and checkpoint hash, for the gaze policy), ``train``, ``epoch``,
``metrics`` and ``state_dict``; ``last.pt`` adds ``optimizer`` for ``--resume``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from services.policy.data import DepthRange
from services.policy.discretise import CommandClasses
from services.policy.models import PolicyConfig, build_policy

FORMAT = "trepang-policy"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, unreadable, not a policy)."""


def save_checkpoint(path: Path, model: torch.nn.Module, classes: CommandClasses, depth: DepthRange,
                    fps: float, **extra: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {"format": FORMAT, "format_version": FORMAT_VERSION, "model": model.cfg.to_dict(),
            "classes": classes.to_dict(), "normalisation": {"depth_min_m": depth.min_m, "depth_max_m": depth.max_m,
                                                            **extra.pop("normalisation", {})},
            "fps": float(fps), "state_dict": model.state_dict(), **extra}
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)      # the service sees the old file or the new one, never half


def load_checkpoint(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no policy model at {path}: train one with `trepang policy train`")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise CheckpointError(f"{path} is not a readable checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a policy checkpoint (format {FORMAT!r})")
    if int(ckpt.get("format_version", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {ckpt['format_version']} is newer than this Trepang's")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any]) -> tuple[torch.nn.Module, CommandClasses, DepthRange]:
    try:
        model = build_policy(PolicyConfig.from_dict(ckpt["model"]))
        model.load_state_dict(ckpt["state_dict"])
        classes = CommandClasses.from_dict(ckpt["classes"])
        norm = ckpt["normalisation"]
        depth = DepthRange(float(norm["depth_min_m"]), float(norm["depth_max_m"]))
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"checkpoint does not describe a policy: {exc}") from exc
    return model.eval(), classes, depth
