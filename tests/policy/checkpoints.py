"""Policy checkpoints made in a blink for the service tests: a gaze LSTM whose heads are
pinned to one command class and one decision, so a test knows what the model says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.policy.checkpoint import save_checkpoint
from services.policy.data import DepthRange
from services.policy.discretise import AXES, AxisClusters, CommandClasses
from services.policy.models import PolicyConfig, build_policy
from tests.policy.dataset_maker import FEATURES

MEANS = (-0.6, -0.3, 0.0, 0.3, 0.6)   # every axis' five cluster means


def class_table() -> CommandClasses:
    axis = AxisClusters(np.array(MEANS), np.full(5, 0.01), np.full(5, 0.2))
    return CommandClasses(tuple(axis for _ in AXES))


def pinned_checkpoint(path: Path, command=(0.3, 0.0, 0.0, 0.3), land: bool = False, fps: float = 15.0,
                      feature_dim: int = FEATURES, hidden: int = 8, encoder: str | None = None) -> Path:
    """A checkpoint whose manoeuvre head always names ``command``'s class and whose decision
    head always says servo (or land): zero weights, a bias of +-10."""
    model = build_policy(PolicyConfig(encoder="gaze", feature_dim=feature_dim, hidden=hidden, layers=2))
    classes = class_table()
    cls = int(classes.encode(np.array([command], np.float64))[0])
    with torch.no_grad():
        for head in (model.heads.manoeuvre, model.heads.decision):
            head.weight.zero_()
            head.bias.fill_(-10.0)
        model.heads.manoeuvre.bias[cls] = 10.0
        model.heads.decision.bias[1 if land else 0] = 10.0
    extra = {"gaze_encoder": {"model": encoder}} if encoder else {}
    save_checkpoint(path, model, classes, DepthRange(0.0, 10.0), fps, epoch=1, **extra)
    return Path(path)
