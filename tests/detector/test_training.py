"""The training recipe: a small model overfits 10 images, checkpoints carry what they need, resume works."""

import json
from pathlib import Path

import pytest
import torch

from services.detector.evaluate import run_eval
from services.detector.inference import CheckpointError, Detector, load_checkpoint
from services.detector.models import ModelConfig
from services.detector.train import TrainConfig, train


def micro_model() -> ModelConfig:
    """The smallest CenterNet: for tests of the training loop's bookkeeping, not of learning."""
    return ModelConfig(arch="centernet", input_scale=0.5, widths=[8, 8, 16, 16], blocks=[0, 0, 0], head_channels=8)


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
    assert "counting_online" not in saved          # stills are no video: boxes per frame only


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
    model = micro_model()
    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path), epochs=1, batch_size=5, eval_every=1)
    first = train(model, cfg, progress=False)
    cfg.epochs = 2
    second = train(model, cfg, resume=tmp_path / "last.pt", progress=False)
    assert first["epochs_done"] == 1 and second["epochs_done"] == 2
    assert second["steps"] == 2 * first["steps"]
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 2
    # and the result is a usable detector
    assert Detector(tmp_path / "last.pt", "cpu").classes == model.classes


def test_resuming_onto_other_validation_images_starts_best_afresh(tiny_voc, tmp_path):
    import shutil

    torch.manual_seed(0)
    model = micro_model()
    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path / "a"), epochs=1, batch_size=5, eval_every=1)
    train(model, cfg, progress=False)
    ckpt = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    ckpt["best"] = 1.0                                   # a bar no validation here can pass
    torch.save(ckpt, tmp_path / "a" / "start.pt")
    same = TrainConfig(data=str(tiny_voc), out=str(tmp_path / "same"), epochs=2, batch_size=5, eval_every=1)
    train(model, same, resume=tmp_path / "a" / "start.pt", progress=False)
    assert not (tmp_path / "same" / "best.pt").exists()  # the same images: the old best stands
    other_voc = shutil.copytree(tiny_voc, tmp_path / "other_voc")
    other = TrainConfig(data=str(other_voc), out=str(tmp_path / "other"), epochs=2, batch_size=5, eval_every=1)
    train(model, other, resume=tmp_path / "a" / "start.pt", progress=False)
    assert (tmp_path / "other" / "best.pt").exists()     # other images: measured afresh


def test_deformable_offsets_learn_at_their_own_rate(tiny_voc, tmp_path):
    """offset_lr_scale puts the R-FCN's offset layers (and only those) in a slower group."""
    from services.detector.models import build_model
    from services.detector.train import parameter_groups

    model = build_model(ModelConfig(arch="rfcn_improved", input_scale=1.0, head_channels=64))
    groups = parameter_groups(model, "rfcn_improved", 0.1)
    slow = {id(p) for p in groups[1]["params"]}
    names = {n for n, p in model.named_parameters() if id(p) in slow}
    assert groups[1]["lr_scale"] == 0.1 and names
    assert all("offset" in n for n in names)
    # the three deformable backbone convolutions and the two pooling branches, weight and bias each
    assert len(names) == 2 * 3 + 2 * 2, sorted(names)
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(model.parameters()))
    # the CenterNet's box "offset" head is an ordinary layer
    centernet = build_model(ModelConfig(arch="centernet"))
    assert len(parameter_groups(centernet, "centernet", 0.1)) == 1
    # in training the offsets step at a tenth of the rate: one AdamW step moves a weight by ~its
    # learning rate, so a zero-initialised offset weight ends near 1e-4 (1e-3 at the full rate)
    torch.manual_seed(0)
    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path), epochs=1, batch_size=5, eval_every=1, lr=1e-3,
                      warmup_steps=1, offset_lr_scale=0.1, train_limit=5)
    mc = ModelConfig(arch="rfcn_improved", input_scale=0.5, head_channels=64, deformable_psroi=False)
    train(mc, cfg, progress=False)
    state = load_checkpoint(tmp_path / "last.pt")["state_dict"]
    moved = state["stage5.1.conv2.offset.weight"].abs().max().item()
    assert 0 < moved <= 1.5e-4, moved        # one step (5 images, batch 5), warm-up step 0 at lr


def test_ddp_training_under_torchrun_two_processes(tiny_voc, tmp_path):
    """`torchrun --nproc-per-node 2` (DDP; gloo on CPU, the code path of several GPUs): the ranks
    split the data, only rank 0 writes, and a time budget stops both ranks together (a rank
    stopping alone would hang the other in its next all-reduce)."""
    import os
    import subprocess
    import sys

    from shared.launcher import free_port
    from tests.stack.conftest import REPO

    config = tmp_path / "ddp.toml"
    config.write_text('[model]\narch = "centernet"\ninput_scale = 0.5\nwidths = [8, 8, 16, 16]\n'
                      'blocks = [0, 0, 0]\nhead_channels = 8\n\n[train]\nbatch_size = 5\neval_every = 1\n'
                      'threads = 1\nwarmup_steps = 1\n')
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME="lo")

    def torchrun(out, *extra):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
               "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{free_port()}",
               "-m", "services.detector.train", "--config", str(config), "--data", str(tiny_voc),
               "--out", str(out), "--device", "cpu", "--no-progress", *extra]
        return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)

    proc = torchrun(tmp_path / "epochs", "--epochs", "3")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    log = [json.loads(line) for line in (tmp_path / "epochs" / "log.jsonl").read_text().splitlines()]
    # 10 images, 2 ranks of 5, batch 5: one step per epoch each (one process would take two)
    assert [r["epoch"] for r in log] == [1, 2, 3] and log[-1]["step"] == 3
    ckpt = load_checkpoint(tmp_path / "epochs" / "last.pt")
    assert ckpt["epoch"] == 3 and ckpt["step"] == 3
    assert Detector(tmp_path / "epochs" / "best.pt", "cpu").classes == ["sea_cucumber", "sea_urchin", "scallop"]

    proc = torchrun(tmp_path / "budget", "--epochs", "100000", "--max-minutes", "0.1")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    assert summary["stopped_by_time"] and 0 < summary["steps"] < 100000
    assert load_checkpoint(tmp_path / "budget" / "last.pt")["step"] == summary["steps"]


def test_init_grows_a_box_branch_and_a_residual_block_that_start_as_the_same_detector(tiny_model, tiny_voc,
                                                                                     tmp_path):
    """`train --init`: the trained weights go into a model with a 3x3 box branch and one more
    residual block at stride 4, which start as no-ops (same detections) and then train; weights
    of another shape are refused by name."""
    import numpy as np
    import pytest

    from services.detector.data import VOCDataset, load_rgb
    from services.detector.models import build_model
    from services.detector.train import init_weights

    trained = ModelConfig(**load_checkpoint(tiny_model)["model"])
    deeper = (trained.blocks[0] + 1, *trained.blocks[1:])
    grown_cfg = ModelConfig(**{**trained.to_dict(), "box_head_channels": 8, "blocks": deeper})
    grown = build_model(grown_cfg).eval()
    added = init_weights(grown, tiny_model, grown_cfg.classes)
    new_block = f"backbone.stage1.{deeper[0]}."          # index 0 is the stage's strided conv
    assert {name.split(".")[0] for name in added} == {"box_branch", "backbone"}
    assert all(name.startswith(("box_branch.", new_block)) for name in added)
    plain = Detector(tiny_model, "cpu")
    image = load_rgb(VOCDataset(tiny_voc, "test", tuple(trained.classes)).image_path(0))
    before = plain.predict(image)
    plain.model = grown                                  # the same serving path, the grown network
    same = plain.predict(image)
    assert len(before.scores) > 0 and np.allclose(same.boxes, before.boxes, atol=1e-4)

    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path / "grown"), epochs=2, batch_size=5, eval_every=1)
    summary = train(grown_cfg, cfg, progress=False, init=tiny_model)
    assert summary["steps"] == 4                         # a fresh schedule, not the checkpoint's epochs
    ckpt = load_checkpoint(tmp_path / "grown" / "last.pt")
    assert ckpt["model"]["box_head_channels"] == 8
    assert ckpt["state_dict"]["box_branch.1.weight"].abs().sum() > 0   # the branch has learned
    assert ckpt["state_dict"][new_block + "body.4.weight"].abs().sum() > 0   # so has the block

    wider = ModelConfig(**{**trained.to_dict(), "head_channels": trained.head_channels * 2})
    with pytest.raises(CheckpointError, match="do not fit"):
        init_weights(build_model(wider), tiny_model, wider.classes)
    shallower = ModelConfig(**{**trained.to_dict(), "blocks": (trained.blocks[0], trained.blocks[1] - 1, trained.blocks[2])})
    with pytest.raises(CheckpointError, match="do not fit"):            # a block may be added, not dropped
        init_weights(build_model(shallower), tiny_model, shallower.classes)
    with pytest.raises(ValueError, match="not both"):
        train(grown_cfg, cfg, resume=tiny_model, progress=False, init=tiny_model)


def test_weight_average_follows_the_decay_and_copies_integer_buffers():
    from services.detector.train import WeightAverage

    model = torch.nn.Sequential(torch.nn.Linear(2, 1, bias=False), torch.nn.BatchNorm1d(1))
    with torch.no_grad():
        model[0].weight.fill_(1.0)
    average = WeightAverage(model, decay=0.5)
    with torch.no_grad():
        model[0].weight.fill_(3.0)
        model[1].num_batches_tracked.fill_(7)
    average.update(model)            # first update: d = min(0.5, 2 / 11) = 2/11
    d = 2 / 11
    assert torch.allclose(average.model[0].weight, torch.full((1, 2), d * 1.0 + (1 - d) * 3.0))
    assert int(average.model[1].num_batches_tracked) == 7
    for _ in range(50):
        average.update(model)
    assert average.current_decay() == 0.5
    assert torch.allclose(average.model[0].weight, torch.full((1, 2), 3.0), atol=1e-6)
    assert not any(p.requires_grad for p in average.model.parameters())
    with pytest.raises(ValueError, match="ema_decay"):    # a decay of 1: weights that never move
        WeightAverage(model, decay=1.0)


def test_training_with_a_weight_average_ships_the_average_and_resumes_both(tiny_voc, tmp_path):
    torch.manual_seed(0)
    model = micro_model()
    cfg = TrainConfig(data=str(tiny_voc), out=str(tmp_path), epochs=2, batch_size=5, eval_every=1,
                      ema_decay=0.9, lr=1e-2)
    train(model, cfg, progress=False)
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["ema_updates"] == 4
    average, raw = ckpt["state_dict"], ckpt["train_state_dict"]
    assert set(average) == set(raw)
    # the average lags the raw weights: it is another set of weights, and it is what loads
    assert any(not torch.equal(average[k], raw[k]) for k in average if average[k].is_floating_point())
    assert Detector(tmp_path / "last.pt", "cpu").classes == model.classes
    cfg.epochs = 3
    train(model, cfg, resume=tmp_path / "last.pt", progress=False)
    assert load_checkpoint(tmp_path / "last.pt")["ema_updates"] == 6


def test_training_writes_its_learning_curve_and_the_curve_command_draws_runs(tiny_run, tmp_path):
    import json as _json

    from services.detector.curves import read_log
    from shared.cli import main as trepang

    run = Path(tiny_run["best"]).parent
    assert (run / "learning_curve.png").stat().st_size > 1000
    records = read_log(run / "log.jsonl")
    assert records and all("val_mAP50_all" in r for r in records)
    points = tmp_path / "points.json"
    points.write_text(_json.dumps([{"label": "earlier", "step": 0, "map50": 0.2},
                                   {"label": "earlier", "step": 10, "map50": 0.4, "map50_all": 0.3}]))
    out = tmp_path / "curve.png"
    assert trepang(["detector", "curve", "--log", str(run / "log.jsonl"), "--points", str(points),
                    "--step-offset", "10", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert trepang(["detector", "curve", "--log", str(tmp_path / "missing.jsonl"), "--out", str(out)]) == 2


def test_every_shipped_config_loads_and_the_gpu_stride_2_recipe_runs_end_to_end(tiny_voc, tmp_path):
    """The configs in services/detector/configs/ and experiments/detector/ parse and build; the stride-2 GPU recipe trains
    (here two epochs of the tiny set on the CPU, its batch and crop shrunk to fit) and writes
    best.pt and its learning curve."""
    from services.detector.models import build_model
    from services.detector.train import load_config

    repo = Path(__file__).resolve().parents[2]
    configs = sorted([*(repo / "services/detector/configs").glob("*.toml"), *(repo / "experiments/detector").glob("*.toml")])
    assert len(configs) >= 13
    assert any(p.name == "realtime_stride2_gpu.toml" for p in configs)
    for path in configs:
        model_cfg, _ = load_config(path)
        if model_cfg.arch == "centernet":
            build_model(model_cfg)
    model_cfg, cfg = load_config(configs[[p.name for p in configs].index("realtime_stride2_gpu.toml")])
    assert model_cfg.head_stride == 2 and cfg.train_difficult and cfg.device == "auto"
    cfg.data, cfg.out = str(tiny_voc), str(tmp_path / "stride2")
    cfg.epochs, cfg.batch_size, cfg.workers, cfg.threads, cfg.eval_every = 2, 5, 0, 1, 1
    cfg.train_crop, cfg.warmup_steps, cfg.max_minutes = [128, 96], 2, 0
    summary = train(model_cfg, cfg, progress=False)
    assert summary["steps"] == 4
    assert (tmp_path / "stride2" / "best.pt").exists() and (tmp_path / "stride2" / "learning_curve.png").exists()
    assert load_checkpoint(tmp_path / "stride2" / "best.pt")["model"]["head_stride"] == 2
