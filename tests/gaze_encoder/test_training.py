"""Training and evaluation on a tiny dataset: a step lowers the loss, resume goes on where it
stopped, eval reproduces the training's figures from the saved checkpoint, and the CLI."""

from __future__ import annotations

import json

import pytest
import torch
from torch.utils.data import DataLoader

from services.gaze_encoder.checkpoint import CheckpointError, load_checkpoint
from services.gaze_encoder.evaluate import run_eval
from services.gaze_encoder.models import GazeModel, ModelConfig
from services.gaze_encoder.train import TrainConfig, load_config, make_datasets, train
from shared.cli import main as trepang
from tests.gaze_encoder.conftest import TINY


def _cfg(data, out, **kw):
    return TrainConfig(data=str(data), out=str(out), batch_size=8, device="cpu", threads=1, **kw)


@pytest.mark.parametrize("kind", ["a", "b", "c"])
def test_one_training_step_lowers_the_loss(kind, gaze_dataset, tmp_path):
    torch.manual_seed(0)
    train_ds, _, _, _ = make_datasets(_cfg(gaze_dataset, tmp_path), 64)
    train_ds.train = False                      # the same batch twice: no jitter
    x, target, point = next(iter(DataLoader(train_ds, batch_size=16)))
    model = GazeModel(ModelConfig(kind=kind, **TINY))
    optimiser = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, weight_decay=1e-3)
    before = model.loss(model(x)[1], target, point)
    loss_before = float(before.detach())
    optimiser.zero_grad()
    before.backward()
    optimiser.step()
    with torch.no_grad():
        after = model.loss(model(x)[1], target, point)
    assert float(after) < loss_before


def test_train_resume_and_eval_reproduces_the_figures(gaze_dataset, tmp_path):
    run = tmp_path / "run"
    first = train("a", dict(TINY), _cfg(gaze_dataset, run, epochs=2, max_samples=40), progress=False)
    assert (first["train_samples"], first["test_samples"]) == (30, 10)   # of 48 + 16, by the cap
    assert first["epoch"] == 2 and (run / "best.pt").exists() and (run / "last.pt").exists()
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["kind"] == "a" and ckpt["model"]["width"] == 8 and len(ckpt["normalisation"]["mean"]) == 3
    assert "optimizer" in ckpt and ckpt["train"]["lr"] == 0.001 and ckpt["epoch"] == 2
    resumed = train("a", {}, _cfg(gaze_dataset, run, epochs=3), resume=run / "last.pt", progress=False)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2, 3] and resumed["epoch"] == 3
    assert resumed["test_samples"] == 10                 # the run's own sets, kept from its checkpoint
    with pytest.raises(ValueError, match="holds another run"):
        train("a", {}, _cfg(gaze_dataset, run, epochs=4), progress=False)      # a new run into an old folder
    with pytest.raises(ValueError, match="not \\(b\\)"):
        train("b", {}, _cfg(gaze_dataset, run, epochs=4), resume=run / "last.pt", progress=False)

    best = min(log, key=lambda r: r["test_loss"])
    summary = run_eval([run / "best.pt"], gaze_dataset, tmp_path / "t.json", tmp_path / "report", "cpu")
    row = summary["rows"][0]
    assert row["test_loss"] == pytest.approx(best["test_loss"], abs=1e-5)
    assert row["prediction_mse"] == pytest.approx(best["test_mse"], abs=1e-5)
    assert (row["train_samples"], row["test_samples"]) == (30, 10)       # the same sets as training
    assert row["test_frames"] <= 8 and row["approach_frames"] > 0 and 0 <= row["approach_within_5pct"] <= 1
    # the maker's operator always looks at the blob it approaches
    assert row["true_gaze_within_5pct"] > 0.9 and row["approach_frames_with_target"] == row["approach_frames"]
    again = run_eval([run / "best.pt"], gaze_dataset, None, None, "cpu")
    assert again["rows"][0] == row
    assert json.loads((tmp_path / "t.json").read_text())["rows"][0] == row
    assert (tmp_path / "report" / "sheet.jpg").stat().st_size > 1000
    assert "| (a) | episode |" in (tmp_path / "report" / "report.md").read_text()


def test_model_c_stops_early(gaze_dataset, tmp_path):
    summary = train("c", dict(TINY), _cfg(gaze_dataset, tmp_path / "c", epochs=30, patience={"c": 1}, lr=1e-6),
                    progress=False)
    assert summary["stopped_early"] and summary["epoch"] < 30


def test_cli_trains_and_evaluates_three_models(gaze_dataset, tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text('[model]\nwidth = 8\nblocks = [1, 1, 1, 1]\nimage_size = 64\n'
                      '[train]\nepochs = 1\nbatch_size = 16\ndevice = "cpu"\nthreads = 1\n')
    assert load_config(config)[1].epochs == 1
    models = []
    for kind in "abc":
        out = tmp_path / kind
        assert trepang(["encoder", "train", "--model", kind, "--data", str(gaze_dataset), "--config", str(config),
                        "--out", str(out), "--no-progress"]) == 0
        models += ["--model", str(out / "best.pt")]
    table = tmp_path / "table.json"
    assert trepang(["encoder", "eval", *models, "--data", str(gaze_dataset), "--json", str(table),
                    "--report", str(tmp_path / "rep"), "--device", "cpu"]) == 0
    rows = json.loads(table.read_text())["rows"]
    assert [r["model"] for r in rows] == ["a", "b", "c"]
    assert rows[2]["paper"] == {"train_loss": 0.1676, "test_loss": 1.3896, "prediction_mse": 0.0809}
    assert "| (c) |" in capsys.readouterr().out
    # errors say what to do, with exit status 2
    assert trepang(["encoder", "eval", "--model", str(tmp_path / "none.pt"), "--data", str(gaze_dataset)]) == 2
    assert "trepang encoder train" in capsys.readouterr().err
    assert trepang(["encoder", "train", "--model", "a", "--data", str(tmp_path), "--no-progress"]) == 2
    with pytest.raises(CheckpointError):
        load_checkpoint(config)


def test_a_shipped_checkpoint_is_half_the_size_and_predicts_the_same(tmp_path):
    import torch

    from services.gaze_encoder.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint, ship_checkpoint

    model = GazeModel(ModelConfig(kind="a", **TINY))
    trained = tmp_path / "best.pt"
    save_checkpoint(trained, model, [0.4, 0.5, 0.4], [0.2, 0.2, 0.2], epoch=3, optimizer={"big": torch.zeros(10000)})
    size, drift = ship_checkpoint(trained, tmp_path / "default.pt")
    shipped = load_checkpoint(tmp_path / "default.pt")
    assert "optimizer" not in shipped and shipped["epoch"] == 3 and shipped["normalisation"]["mean"] == [0.4, 0.5, 0.4]
    assert all(v.dtype == torch.float16 for v in shipped["state_dict"].values() if v.is_floating_point())
    assert size < 0.6 * trained.stat().st_size and drift < 0.05
    assert next(model_from_checkpoint(shipped).parameters()).dtype == torch.float32   # runs in float32


def test_shipping_stores_the_big_weights_in_int8_per_row_and_loads_them_back(tmp_path, monkeypatch):
    import torch

    from services.gaze_encoder import checkpoint
    from services.gaze_encoder.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint, ship_checkpoint

    w = torch.randn(6, 4, 3, 3) * torch.tensor([1e-3, 1e-2, 0.1, 1.0, 10.0, 0.0])[:, None, None, None]
    q = checkpoint.quantised_rows(w)
    assert q["q"].dtype == torch.int8 and q["scale"].shape == (6,)
    back = checkpoint.dequantised({"w": q})["w"]
    # each row within half its own step: small rows keep their precision beside big ones
    assert torch.all((back - w).abs() <= q["scale"][:, None, None, None] / 2 + 1e-12)
    assert torch.all(back[5] == 0)

    monkeypatch.setattr(checkpoint, "QUANTISE_MIN_ELEMENTS", 2000)   # the tiny model's biggest layers
    model = GazeModel(ModelConfig(kind="a", **TINY))
    trained = tmp_path / "best.pt"
    save_checkpoint(trained, model, [0.4, 0.5, 0.4], [0.2, 0.2, 0.2], epoch=3)
    size, drift = ship_checkpoint(trained, tmp_path / "default.pt")
    shipped = load_checkpoint(tmp_path / "default.pt")
    big = {k for k, v in model.state_dict().items() if v.dim() >= 2 and v.numel() >= 2000}
    assert big and set(shipped["quantised"]) == big and not big & set(shipped["state_dict"])
    assert drift < 0.05
    loaded = model_from_checkpoint(shipped).state_dict()
    for name in big:
        assert torch.allclose(loaded[name], model.state_dict()[name], atol=float(shipped["quantised"][name]["scale"].max()))
    # shipping a shipped checkpoint again (a re-quantisation) keeps it loadable
    ship_checkpoint(tmp_path / "default.pt", tmp_path / "again.pt")
    model_from_checkpoint(load_checkpoint(tmp_path / "again.pt"))
