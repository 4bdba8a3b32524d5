"""The live policy's stepping: the dataset's rate, held features, the landing latch."""

import json

import numpy as np
import pytest

from services.policy.checkpoint import CheckpointError
from services.policy.runner import LandingConfig, PolicyRunner
from shared.cli import main as trepang
from tests.policy.conftest import TINY_GAZE, TINY_SPATIAL


@pytest.fixture(scope="module")
def trained(policy_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("policy-run")
    config = out / "tiny.toml"
    config.write_text("[model]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in TINY_GAZE.items())
                      + "\n[train]\nepochs = 3\nbatch_size = 8\n")
    assert trepang(["policy", "train", "--data", str(policy_dataset), "--config", str(config), "--out", str(out / "run"),
                    "--no-progress"]) == 0
    return out / "run" / "best.pt"


def test_a_frame_steps_the_lstm_as_many_times_as_the_dataset_ticked(trained):
    runner = PolicyRunner(trained)                  # trained at 10 Hz
    f = np.zeros(16, np.float32)
    assert runner.observe(100.0, f, 3.0).steps == 1
    assert runner.observe(100.3, f, 3.0).steps == 3       # 0.3 s at 10 Hz: two held steps and the new one
    assert runner.observe(100.35, f, 3.0).steps == 1      # never fewer than one: the newest frame is answered
    out = runner.observe(110.0, f, 3.0)                   # a gap past the catch-up limit starts afresh
    assert out.steps == 1 and -1 <= out.surge <= 1 and 0 <= out.command_class < 625


def test_the_same_frames_give_the_same_commands_after_a_reset(trained):
    runner = PolicyRunner(trained)
    rng = np.random.default_rng(0)
    frames = [rng.normal(size=16).astype(np.float32) for _ in range(5)]
    first = [runner.observe(i * 0.1, f, 3.2) for i, f in enumerate(frames)]
    runner.reset()
    again = [runner.observe(i * 0.1, f, 3.2) for i, f in enumerate(frames)]
    assert [o.command_class for o in first] == [o.command_class for o in again]


def test_landing_latches_with_hysteresis_and_then_pumps_and_descends(trained):
    runner = PolicyRunner(trained, LandingConfig(enter_p=0.6, enter_steps=3, leave_p=0.3, leave_steps=2))
    for p, landing in [(0.9, False), (0.9, False), (0.9, True), (0.5, True), (0.1, True), (0.1, False)]:
        runner._latch(p)
        assert runner.landing is landing


def test_bad_features_are_refused_and_an_image_policy_cannot_run_live(trained, policy_dataset, tmp_path):
    runner = PolicyRunner(trained)
    with pytest.raises(ValueError, match="16"):
        runner.observe(0.0, np.zeros(8, np.float32), 3.0)
    with pytest.raises(ValueError, match="finite"):
        runner.observe(0.0, np.full(16, np.nan, np.float32), 3.0)
    config = tmp_path / "s.toml"
    config.write_text("[model]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in TINY_SPATIAL.items())
                      + "\n[train]\nepochs = 1\nbatch_size = 8\n")
    assert trepang(["policy", "train", "--data", str(policy_dataset), "--config", str(config), "--out",
                    str(tmp_path / "s"), "--no-progress"]) == 0
    with pytest.raises(CheckpointError, match="gaze encoder's features"):
        PolicyRunner(tmp_path / "s" / "best.pt")
