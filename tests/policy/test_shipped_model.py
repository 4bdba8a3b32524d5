"""The shipped policy: small, carries how it was made, learned on the shipped gaze encoder's
features, and in the simulator's pictures does what the demonstrations did where they agree most
(a guard against shipping a broken or untrained checkpoint, not a measure of how well it flies:
docs/policy.md has those figures)."""

from __future__ import annotations

import numpy as np
import pytest

from services.gaze_encoder.service import DEFAULT_MODEL as ENCODER
from services.policy.checkpoint import load_checkpoint
from services.policy.service import DEFAULT_MODEL

SEEDS = (600, 601, 602, 603)
FRAMES = 15                     # one second at the camera's 15 Hz


def test_shipped_policy_is_small_and_carries_its_recipe():
    from services.gaze_encoder.features import file_sha256

    assert DEFAULT_MODEL.stat().st_size < 30 * 2**20     # what the repository keeps a file under
    ckpt = load_checkpoint(DEFAULT_MODEL)
    assert "optimizer" not in ckpt
    m = ckpt["model"]
    assert (m["encoder"], m["feature_dim"], m["hidden"], m["layers"], m["classes"]) == ("gaze", 512, 513, 2, 625)
    assert len(ckpt["classes"]["axes"]) == 4 and ckpt["fps"] == 33.0
    assert ckpt["gaze_encoder"]["checkpoint_sha256"] == file_sha256(ENCODER), \
        "the shipped policy must have learned on the shipped encoder's features"
    assert ckpt["train"]["lr"] == 0.005 and ckpt["train"]["sequence"] == 8 and ckpt["train"]["batch_size"] == 32


@pytest.fixture(scope="module")
def shipped():
    """The shipped policy and encoder, loaded once for the scenes."""
    import torch

    from services.gaze_encoder.inference import GazeEncoder
    from services.policy.runner import PolicyRunner

    torch.set_num_threads(1)
    return PolicyRunner(DEFAULT_MODEL), GazeEncoder(ENCODER, "cpu")


@pytest.mark.parametrize("seed", SEEDS)
def test_shipped_policy_approaches_an_organism_straight_ahead(seed, shipped):
    """Every demonstration surged at an organism centred ahead at the start height, and none
    landed there; an untrained network names one fixed class, surge forward for half of them."""
    from evaluation.policy.episodes import EvalSettings, frame_features, make_world

    runner, encoder = shipped
    runner.reset()                      # a new attempt per scene
    world = make_world(seed, EvalSettings(currents=False, pushes=False, push=None), camera=True)
    surges, p_land = [], []
    for _ in range(FRAMES):
        out = runner.observe(world.time_s, frame_features(world, encoder), world.depth_m)
        surges.append(out.surge)
        p_land.append(out.p_land)
        world.step(1.0 / 15.0)          # disarmed: the vehicle stays where it starts
    assert np.mean(np.asarray(surges) > 0) >= 0.8, f"surge commands {surges}"
    assert np.mean(p_land) < 0.5, f"P(land) {p_land}"

