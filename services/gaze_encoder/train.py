"""``trepang encoder train``: paper 000's training of the three gaze models (sec. III.A).

One config file (TOML or JSON) with ``[model]`` (:class:`~services.gaze_encoder.models.ModelConfig`)
and ``[train]`` (:class:`TrainConfig`) tables; command-line flags override it. The paper's
optimiser for all three models: SGD, lr 0.001, momentum 0.9, weight decay 0.001. Early
stopping (``patience`` epochs without a lower test loss) is on for the kinds listed in
``patience`` (model (c) by default, as the paper had to).

The run folder gets ``last.pt`` (every epoch: weights, optimiser, early-stopping state, for
``--resume``), ``best.pt`` (lowest test loss) and ``log.jsonl`` (one line per epoch: the
running train loss with jitter, the test loss and prediction MSE). Seeds: torch and numpy
from ``seed``; the shuffle and jitter of epoch ``e`` from ``seed`` and ``e``, so a resumed
run draws what the uninterrupted one would have. A resumed run keeps its checkpoint's data
sets and optimiser settings (``RUN_FIELDS``); ``--epochs`` extends it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from services.gaze_encoder import data as gd
from services.gaze_encoder.checkpoint import load_checkpoint, model_from_checkpoint, resolve_device, save_checkpoint
from services.gaze_encoder.evaluate import run_model
from services.gaze_encoder.models import GazeModel, ModelConfig
from shared.settings import config_from_dict, load_tables


@dataclass
class TrainConfig:
    data: str = ""
    out: str = "runs/gaze-encoder"
    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 1e-3
    patience: dict = field(default_factory=lambda: {"c": 5})   # kind -> epochs without improvement
    split: str = "episode"             # episode | random (paper 000's 3:1 by frame)
    seed: int = 0
    max_samples: int = 0               # cap on train + test samples (0: all); the paper had 30,000
    two_crop: bool = True
    min_crop_mass: float = 0.5
    jitter: dict = field(default_factory=dict)   # brightness, contrast, gamma (data.JitterConfig)
    flip: bool = False                 # mirror half the training samples left to right
    cache_images: bool = False         # keep the resized images in memory after the first epoch
    workers: int = 0
    threads: int = 0                   # torch CPU threads (0: torch's default)
    device: str = "auto"
    stats_frames: int = 200            # training frames the normalisation is measured on

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        return config_from_dict(cls, data, "train")


# What a resumed run keeps from its checkpoint: the data sets it was measured on and its optimiser.
RUN_FIELDS = ("split", "seed", "max_samples", "two_crop", "min_crop_mass", "lr", "momentum", "weight_decay",
              "patience", "batch_size")


def load_config(path: Path | None) -> tuple[dict, TrainConfig]:
    """The ``[model]`` table (a dict: the kind comes from --model) and the TrainConfig."""
    tables = load_tables(path, ("model", "train"), "training config (see services/gaze_encoder/configs/)")
    return tables["model"], TrainConfig.from_dict(tables["train"])


def make_datasets(cfg: TrainConfig, image_size: int, mean=None, std=None):
    """(train dataset, test dataset, mean, std); the normalisation measured on the training
    frames unless given (a resumed run keeps its own)."""
    train_refs, train_s, test_s = gd.split_samples(gd.load_frames(cfg.data), cfg.split, cfg.seed, cfg.two_crop,
                                                   cfg.min_crop_mass, cfg.max_samples)
    if mean is None:
        mean, std = gd.image_stats(train_refs, image_size, cfg.stats_frames, cfg.seed)
    jitter = gd.JitterConfig(**cfg.jitter)
    train = gd.GazeDataset(train_s, image_size, mean, std, train=True, jitter_cfg=jitter, cache=cfg.cache_images,
                           seed=cfg.seed, flip=cfg.flip)
    test = gd.GazeDataset(test_s, image_size, mean, std, cache=cfg.cache_images)
    return train, test, mean, std


def _worker_init(worker_id: int) -> None:
    info = torch.utils.data.get_worker_info()
    ds = info.dataset
    ds._rng = np.random.default_rng([int(info.seed) % (2**32), worker_id])


def train(kind: str, model_overrides: dict, cfg: TrainConfig, resume: Path | None = None,
          progress: bool = True) -> dict[str, Any]:
    """Train model ``kind`` (a, b, c); returns the summary (also the last line of log.jsonl)."""
    from tqdm import tqdm

    if not cfg.data:
        raise ValueError("no dataset: give --data DIR (a `trepang export` folder with gaze maps)")
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    if resume is None and ((out / "log.jsonl").exists() or (out / "last.pt").exists()):
        raise ValueError(f"{out} holds another run: go on with --resume {out / 'last.pt'}, or name another --out")
    state: dict[str, Any] = {}
    if resume is not None:
        ckpt = load_checkpoint(resume)
        if ckpt["kind"] != kind:
            raise ValueError(f"{resume} is a model ({ckpt['kind']}) checkpoint, not ({kind})")
        model = model_from_checkpoint(ckpt, device).train()
        for name in RUN_FIELDS:        # the run's own sets and optimiser, whatever the command line says
            if name in ckpt.get("train", {}):
                setattr(cfg, name, ckpt["train"][name])
        mean, std = ckpt["normalisation"]["mean"], ckpt["normalisation"]["std"]
        state = ckpt
    else:
        model = GazeModel(ModelConfig.from_dict({**model_overrides, "kind": kind})).to(device)
        mean = std = None
    train_ds, test_ds, mean, std = make_datasets(cfg, model.cfg.image_size, mean, std)
    optimiser = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if "optimizer" in state:
        optimiser.load_state_dict(state["optimizer"])
    start = int(state.get("epoch", 0))
    best = float(state.get("best_test_loss", float("inf")))
    bad_epochs = int(state.get("bad_epochs", 0))
    patience = int(cfg.patience.get(kind, 0))
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.jsonl"
    summary: dict[str, Any] = {"kind": kind, "out": str(out), "train_samples": len(train_ds),
                               "test_samples": len(test_ds), "device": str(device), "epoch": start,
                               "best_test_loss": best}
    extra = {"train": asdict(cfg)}
    for epoch in range(start, cfg.epochs):
        if patience and bad_epochs >= patience:
            break
        t0 = time.perf_counter()
        train_ds.set_epoch(epoch)
        loader = DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=True, num_workers=cfg.workers,
                            generator=torch.Generator().manual_seed(cfg.seed * 1000 + epoch),
                            worker_init_fn=_worker_init if cfg.workers else None,
                            pin_memory=device.type == "cuda", drop_last=len(train_ds) > cfg.batch_size)
        model.train()
        running, seen = 0.0, 0
        bar = tqdm(loader, desc=f"({kind}) epoch {epoch + 1}/{cfg.epochs}", unit="batch", disable=not progress,
                   leave=False)
        for x, target, point in bar:
            x, target, point = x.to(device), target.to(device), point.to(device)
            _, out_ = model(x)
            loss = model.loss(out_, target, point)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            running += float(loss.detach()) * len(x)
            seen += len(x)
            bar.set_postfix(loss=f"{running / seen:.4f}")
        test = run_model(model, test_ds, device, cfg.batch_size)
        improved = test["loss"] < best
        if improved:
            best, bad_epochs = test["loss"], 0
        else:
            bad_epochs += 1
        record = {"epoch": epoch + 1, "train_loss": round(running / max(seen, 1), 6),
                  "test_loss": round(test["loss"], 6), "test_mse": round(test["mse"], 6),
                  "best_test_loss": round(best, 6), "seconds": round(time.perf_counter() - t0, 2)}
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if progress:
            print(f"({kind}) epoch {epoch + 1}: train {record['train_loss']:.4f} test {record['test_loss']:.4f} "
                  f"mse {record['test_mse']:.4f}{' (best)' if improved else ''}", flush=True)
        common = dict(epoch=epoch + 1, best_test_loss=best, bad_epochs=bad_epochs, metrics=record, **extra)
        if improved:
            save_checkpoint(out / "best.pt", model, mean, std, **common)
        save_checkpoint(out / "last.pt", model, mean, std, optimizer=optimiser.state_dict(), **common)
        summary.update(epoch=epoch + 1, best_test_loss=best, last=record)
    summary["stopped_early"] = bool(patience and bad_epochs >= patience and summary["epoch"] < cfg.epochs)
    return summary
