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
from shared.checkpoints import CheckpointError, load_torch, save_torch  # CheckpointError: callers import it from here

FORMAT = "trepang-policy"
FORMAT_VERSION = 1


def save_checkpoint(path: Path, model: torch.nn.Module, classes: CommandClasses, depth: DepthRange,
                    fps: float, **extra: Any) -> None:
    ckpt = {"format": FORMAT, "format_version": FORMAT_VERSION, "model": model.cfg.to_dict(),
            "classes": classes.to_dict(), "normalisation": {"depth_min_m": depth.min_m, "depth_max_m": depth.max_m,
                                                            **extra.pop("normalisation", {})},
            "fps": float(fps), "state_dict": model.state_dict(), **extra}
    save_torch(path, ckpt)


def load_checkpoint(path: Path) -> dict[str, Any]:
    return load_torch(path, FORMAT, "a policy checkpoint", version=FORMAT_VERSION,
                      missing=f"no policy model at {path}: train one with `trepang policy train`")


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
