"""Fixtures of the detector tests: a tiny VOC set and a small model trained on it once per session."""

from __future__ import annotations

import pytest

from services.detector.models import ModelConfig
from tests.detector.voc_maker import make_voc

TINY_MODEL = dict(arch="centernet", input_scale=1.0, widths=[16, 24, 32, 48], blocks=[0, 1, 1],
                  head_channels=24, score_threshold=0.05)


@pytest.fixture(scope="session")
def tiny_voc(tmp_path_factory):
    """10 drawn 160x128 frames, every split the same 10 (an overfitting set)."""
    return make_voc(tmp_path_factory.mktemp("voc") / "tiny", 10, seed=11, size=(160, 128), min_obj=20,
                    max_obj=50, max_objects=3)


@pytest.fixture(scope="session")
def tiny_run(tiny_voc, tmp_path_factory):
    """Train the small CenterNet on the 10 images (the recipe of `trepang detector train`)."""
    import torch

    from services.detector.train import TrainConfig, train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(data=str(tiny_voc), out=str(out), epochs=50, batch_size=5, lr=1e-2, warmup_steps=5,
                      eval_every=25, seed=0, augment={"crop_prob": 0.0, "brightness": 0.05, "contrast": 0.05,
                                                      "gamma": 0.05, "hflip": True})
    summary = train(ModelConfig(**TINY_MODEL), cfg, progress=False, recipe="tests")
    return summary


@pytest.fixture(scope="session")
def tiny_model(tiny_run):
    from pathlib import Path

    return Path(tiny_run["best"])
