"""The training recipe: a small model overfits 10 images, checkpoints carry what they need, resume works."""

import json

import torch

from services.detector.evaluate import run_eval
from services.detector.inference import CheckpointError, Detector, load_checkpoint
from services.detector.models import ModelConfig
from services.detector.train import TrainConfig, train


def test_small_model_overfits_ten_images(tiny_run, tiny_voc, tmp_path):
    history = tiny_run["history"]
    assert history[-1]["loss_total"] < 0.5 * history[0]["loss_total"]
    result = run_eval(tiny_run["best"], tiny_voc, "test", "cpu", tmp_path / "report", tmp_path / "m.json",
                      progress=False)
    assert result["iou"]["0.5"]["mAP"] > 0.9, result["iou"]["0.5"]
    assert (tmp_path / "report" / "report.md").read_text().count("|") > 10
    assert (tmp_path / "report" / "pr_curve.png").stat().st_size > 1000
    assert (tmp_path / "report" / "examples.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "m.json").read_text())
    assert saved["iou"]["0.5"]["mAP"] == result["iou"]["0.5"]["mAP"]
    assert saved["counting"]["error"] >= 0


def test_checkpoint_carries_config_classes_and_normalisation(tiny_model):
    ckpt = load_checkpoint(tiny_model)
    assert ckpt["classes"] == ["sea_cucumber", "sea_urchin", "scallop"]
    assert ckpt["model"]["arch"] == "centernet" and ckpt["normalization"]["mean"]
    assert "optimizer" in ckpt and ckpt["epoch"] >= 1
    try:
        load_checkpoint(tiny_model, expected_classes=["sea_cucumber", "starfish"])
    except CheckpointError as exc:
        assert "starfish" in str(exc) and "expected" in str(exc)
    else:
        raise AssertionError("a checkpoint of other classes was accepted")


def test_resume_continues_from_the_saved_epoch(tiny_voc, tmp_path):
    torch.manual_seed(0)
    model = ModelConfig(arch="centernet", input_scale=0.5, widths=[8, 8, 16, 16], blocks=[0, 0, 0],
                        head_channels=8)
    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path), epochs=1, batch_size=5, eval_every=1)
    first = train(model, cfg, progress=False)
    cfg.epochs = 2
    second = train(model, cfg, resume=tmp_path / "last.pt", progress=False)
    assert first["epochs_done"] == 1 and second["epochs_done"] == 2
    assert second["steps"] == 2 * first["steps"]
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 2
    # and the result is a usable detector
    assert Detector(tmp_path / "last.pt", "cpu").classes == model.classes
