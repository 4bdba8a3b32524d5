"""The shipped gaze model: small, carries how it was made, and makes peaked maps near the
organisms in the simulator's pictures (a guard against shipping a broken or untrained checkpoint)."""

import math

import numpy as np
import pytest

from services.gaze_encoder.checkpoint import load_checkpoint
from services.gaze_encoder.service import DEFAULT_MODEL

# On 24 fresh renders (measured 2026-12-22): the shipped model's maps have a mean entropy of
# 7.64 nats and its peak lies within 10 % of the image width of an organism in 14 of 22 frames
# with one; an untrained model's maps are uniform (8.317 nats, ln 4096 = 8.318) and its peak
# is that close in 1 to 13 of 22, by its initialisation.
MAX_MEAN_ENTROPY = math.log(64 * 64) - 0.3
MIN_NEAR_ORGANISM = 0.5
NEAR = 0.10             # of the image width


def test_shipped_model_is_small_quantised_and_carries_its_recipe():
    import torch

    assert DEFAULT_MODEL.stat().st_size < 30 * 2**20     # what the repository keeps a file under
    ckpt = load_checkpoint(DEFAULT_MODEL)
    assert ckpt["kind"] == "a" and ckpt["model"]["bottleneck"] == "spatial"
    assert "optimizer" not in ckpt
    assert {"mean", "std"} <= set(ckpt["normalisation"]) and ckpt["train"]["split"] == "episode"
    assert all(t.dtype.is_floating_point and t.element_size() == 2
               for t in ckpt["state_dict"].values() if t.dtype.is_floating_point)
    assert {"encoder.fc.0.weight", "head.fc.weight", "encoder.layer4.1.conv2.weight"} <= set(ckpt["quantised"])
    assert all(e["q"].dtype == torch.int8 for e in ckpt["quantised"].values())


def test_shipped_model_makes_peaked_maps_near_the_organisms_in_simulator_frames(tmp_path):
    from services.detector.data import VOCDataset
    from services.gaze_encoder.inference import GazeEncoder
    from shared.cli import main as trepang

    root = tmp_path / "sim"
    assert trepang(["sim", "dataset", "--out", str(root), "--images", "24", "--seed", "4243",
                    "--split", "0,0,1"]) == 0
    ds = VOCDataset(root, "all")
    encoder = GazeEncoder(DEFAULT_MODEL, "cpu")
    near, frames, entropy = 0, 0, []
    for i in range(len(ds)):
        sample = ds[i]
        if not len(sample.boxes):
            continue
        h, w = sample.image.shape[:2]
        enc = encoder.encode(sample.image)
        assert enc.features.shape == (512,) and enc.gaze_map.shape == (64, 64)
        assert enc.gaze_map.sum() == pytest.approx(1.0, abs=1e-3)
        p = enc.gaze_map.astype(np.float64) + 1e-12
        entropy.append(float(-(p * np.log(p)).sum()))
        centres = np.stack([(sample.boxes[:, 0] + sample.boxes[:, 2]) / 2 / w,
                            (sample.boxes[:, 1] + sample.boxes[:, 3]) / 2 / h], 1)
        d = np.hypot(centres[:, 0] - enc.point[0], (centres[:, 1] - enc.point[1]) * h / w)
        near += bool(d.min() <= NEAR)
        frames += 1
    assert frames >= 12
    assert np.mean(entropy) < MAX_MEAN_ENTROPY, f"maps nearly uniform: mean entropy {np.mean(entropy):.3f} nats"
    assert near / frames >= MIN_NEAR_ORGANISM, f"peak near an organism in {near} of {frames} frames"
