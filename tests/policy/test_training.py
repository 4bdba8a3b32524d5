"""One training step lowers the loss; train and eval CLIs; eval reproduces from a checkpoint."""

import json

import numpy as np
import pytest
import torch

from services.policy import data as pd
from services.policy.models import PolicyConfig, build_policy, spatial_softmax
from services.policy.train import TrainConfig, _epoch_batches, step_loss
from services.policy.evaluate import prepare
from shared.cli import main as trepang
from tests.policy.conftest import TINY_GAZE, TINY_SPATIAL


def test_spatial_softmax_finds_each_maps_peak():
    maps = torch.full((1, 2, 9, 9), -50.0)
    maps[0, 0, 0, 8] = 50.0        # top right
    maps[0, 1, 4, 4] = 50.0        # centre
    np.testing.assert_allclose(spatial_softmax(maps)[0].numpy(), [1, -1, 0, 0], atol=1e-4)


@pytest.mark.parametrize("table", [TINY_GAZE, TINY_SPATIAL], ids=["gaze", "spatial_softmax"])
def test_one_training_step_lowers_the_loss_on_its_batch(policy_dataset, table):
    torch.manual_seed(0)
    cfg = TrainConfig(lr=0.005, batch_size=8)
    model_cfg = PolicyConfig.from_dict(table)
    runs, _ = pd.split_runs(pd.load_runs(policy_dataset, features=model_cfg.encoder == "gaze"))
    classes = pd.fit_targets(runs)
    model_cfg.classes = classes.count
    model = build_policy(model_cfg)
    depth = pd.DepthRange.of(np.concatenate([r.depth_m for r in runs]))
    norm = {"image_mean": [0.3, 0.3, 0.3], "image_std": [0.2, 0.2, 0.2]}
    batch = next(_epoch_batches(prepare(model_cfg, runs, classes, depth), cfg, np.random.default_rng(0)))
    assert batch["mask"].shape == (8, 8)
    optimiser = torch.optim.RMSprop(model.parameters(), lr=cfg.lr, alpha=cfg.rms_decay)
    before = float(step_loss(model, batch, cfg, norm))
    for _ in range(3):
        loss = step_loss(model, batch, cfg, norm)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert float(step_loss(model, batch, cfg, norm)) < before


def tiny_config(tmp_path, train: str):
    """A config file of the tiny gaze policy with these [train] lines."""
    config = tmp_path / "tiny.toml"
    config.write_text("[model]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in TINY_GAZE.items())
                      + f"\n[train]\n{train}\n")
    return config


def test_train_then_eval_reproduces_its_figures_from_the_checkpoint(policy_dataset, tmp_path, capsys):
    config = tiny_config(tmp_path, "epochs = 6\nbatch_size = 4\nlr = 0.003")
    out = tmp_path / "run"
    assert trepang(["policy", "train", "--data", str(policy_dataset), "--config", str(config), "--out", str(out),
                    "--no-progress"]) == 0
    assert {"best.pt", "last.pt", "log.jsonl", "clusters.png"} <= {p.name for p in out.iterdir()}
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(log) == 6 and log[-1]["train_loss"] < log[0]["train_loss"]
    ckpt = torch.load(out / "best.pt", weights_only=True)
    assert ckpt["fps"] == 10 and len(ckpt["classes"]["clusters"]) == 4 and ckpt["gaze_encoder"]["model"] == "synthetic"
    capsys.readouterr()
    report = tmp_path / "report"
    assert trepang(["policy", "eval", "--model", str(out / "best.pt"), "--data", str(policy_dataset),
                    "--json", str(tmp_path / "eval.json"), "--report", str(report)]) == 0
    row = json.loads((tmp_path / "eval.json").read_text())["rows"][0]
    assert row["loss"] == pytest.approx(ckpt["metrics"]["test_loss"], abs=1e-5)
    assert row["manoeuvre"]["top1"] == pytest.approx(ckpt["metrics"]["test_top1"], abs=1e-4)
    assert sum(map(sum, row["decision"]["confusion"])) == row["steps"] == 72
    assert set(row["phases"]) == {"approaching", "landing"}
    assert (report / "confusion.png").exists() and "top-1" in (report / "report.md").read_text()


def test_resume_goes_on_from_the_last_epoch(policy_dataset, tmp_path):
    config = tiny_config(tmp_path, "epochs = 2\nbatch_size = 8")
    out = tmp_path / "run"
    assert trepang(["policy", "train", "--data", str(policy_dataset), "--config", str(config), "--out", str(out),
                    "--no-progress"]) == 0
    assert trepang(["policy", "train", "--resume", str(out / "last.pt"), "--epochs", "3", "--no-progress"]) == 0
    epochs = [json.loads(line)["epoch"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert epochs == [1, 2, 3]


def test_bad_input_is_a_clear_error_not_a_traceback(policy_dataset, tmp_path, capsys):
    assert trepang(["policy", "train", "--data", str(tmp_path / "nowhere"), "--no-progress"]) == 2
    assert "no meta/info.json" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nepoch = 3\n")
    assert trepang(["policy", "train", "--data", str(policy_dataset), "--config", str(bad)]) == 2
    assert "unknown train config keys" in capsys.readouterr().err
    assert trepang(["policy", "eval", "--model", str(tmp_path / "none.pt"), "--data", str(policy_dataset)]) == 2
    assert "trepang policy train" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    assert trepang(["policy", "eval", "--model", str(tmp_path / "junk.pt"), "--data", str(policy_dataset)]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
