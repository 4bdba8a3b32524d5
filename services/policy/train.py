"""``trepang policy train``: paper 000's manoeuvre and decision models (sec. III.B).

One config file (TOML or JSON, ``[model]`` = :class:`~services.policy.models.PolicyConfig`,
``[train]`` = :class:`TrainConfig`), command-line flags over it. The paper's recipe:
sequences of 8 steps, batch 32, RMSProp at lr 0.005 with decay 0.999, 50 epochs. "Decay" is
read as RMSProp's moving-average decay of the squared gradient (TensorFlow's
``RMSPropOptimizer(learning_rate, decay)``; torch's ``alpha``); the gradient norm is clipped at
``grad_clip`` (an LSTM at lr 0.005 otherwise diverges on some seeds). The two heads train
together on the shared LSTM: loss = manoeuvre cross entropy + ``decision_weight`` x decision
cross entropy over the balanced decision steps (:mod:`services.policy.data`).

The run folder gets ``last.pt`` (every epoch, with the optimiser: ``--resume``), ``best.pt``
(lowest test loss; the last epoch when there is no test split), ``log.jsonl`` (one line per
epoch) and ``clusters.png`` (Fig. 4: the commands and their clusters).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from services.policy import data as pd
from services.policy.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from services.policy.discretise import plot_clusters
from services.policy.evaluate import evaluate_runs, prepare
from services.policy.models import PolicyConfig, build_policy, masked_cross_entropy
from shared.settings import config_from_dict, load_tables


@dataclass
class TrainConfig:
    data: str | list = ""              # an exported dataset, or a list of them
    out: str = "runs/policy"
    epochs: int = 50
    batch_size: int = 32
    sequence: int = 8
    lr: float = 0.005
    rms_decay: float = 0.999
    grad_clip: float = 1.0
    decision_weight: float = 1.0
    clusters: int = 5
    seed: int = 0
    threads: int = 0
    device: str = "cpu"

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        return config_from_dict(cls, data, "train")


def load_config(path: Path | None) -> tuple[dict, TrainConfig]:
    tables = load_tables(path, ("model", "train"), "policy training config (see services/policy/configs/)")
    return tables["model"], TrainConfig.from_dict(tables["train"])


def _epoch_batches(prepared: dict, cfg: TrainConfig, rng: np.random.Generator):
    """The epoch's shuffled windows, batch by batch, as tensors."""
    lengths = [len(x) for x in prepared["decision"]]
    spans = pd.windows(lengths, cfg.sequence, int(rng.integers(cfg.sequence)))
    rng.shuffle(spans)
    keep = pd.balanced_decision_mask(prepared["decision"], rng)
    for start in range(0, len(spans), cfg.batch_size):
        chunk = spans[start:start + cfg.batch_size]
        batch = {name: pd.pad_windows(arrays, chunk, cfg.sequence)[0] for name, arrays in prepared.items()}
        _, mask = pd.pad_windows(prepared["decision"], chunk, cfg.sequence)
        batch["decision_mask"] = pd.pad_windows(keep, chunk, cfg.sequence)[0] & mask
        batch["mask"] = mask
        yield {k: torch.from_numpy(v) for k, v in batch.items()}


def forward(model, batch: dict, norm: dict | None = None):
    """The model on a batch of windows (either encoder); returns (manoeuvre, decision) logits."""
    if model.cfg.encoder == "gaze":
        man, dec, _ = model(batch["inputs"])
    else:
        mean = torch.tensor(norm["image_mean"]).view(1, 1, 3, 1, 1)
        std = torch.tensor(norm["image_std"]).view(1, 1, 3, 1, 1)
        images = (batch["images"].float() / 255.0 - mean) / std
        man, dec, _ = model(images, batch["depth"])
    return man, dec


def step_loss(model, batch: dict, cfg: TrainConfig, norm: dict | None = None) -> torch.Tensor:
    man, dec = forward(model, batch, norm)
    return masked_cross_entropy(man, batch["classes"], batch["mask"]) + \
        cfg.decision_weight * masked_cross_entropy(dec, batch["decision"], batch["decision_mask"])


def train(model_table: dict, cfg: TrainConfig, resume: Path | None = None, progress: bool = True) -> dict:
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    state = load_checkpoint(resume) if resume else None
    if state is not None:
        model_table, cfg = state["model"], TrainConfig.from_dict({**state["train"], "epochs": cfg.epochs})
    if not cfg.data:
        raise ValueError("no data: give --data, an exported dataset (see docs/policy.md)")
    model_cfg = PolicyConfig.from_dict(model_table)
    roots = [cfg.data] if isinstance(cfg.data, str) else list(cfg.data)
    runs, fps, encoder_info = pd.load_datasets(roots, features=model_cfg.encoder == "gaze")
    train_runs, test_runs = pd.split_runs(runs)
    if state is not None:
        model, classes, depth = model_from_checkpoint(state)
        norm = state["normalisation"]
    else:
        classes = pd.fit_targets(train_runs, cfg.clusters, cfg.seed)
        depth = pd.DepthRange.of(np.concatenate([r.depth_m for r in train_runs]))
        model_cfg.classes = classes.count
        model = build_policy(model_cfg)
        if model_cfg.encoder == "gaze":
            model.set_feature_stats(np.concatenate([r.features for r in train_runs]))
        norm = {"depth_min_m": depth.min_m, "depth_max_m": depth.max_m}
    prepared = prepare(model.cfg, train_runs, classes, depth)
    if model.cfg.encoder == "spatial_softmax" and "image_mean" not in norm:
        pixels = np.concatenate([p.reshape(3, -1) for p in prepared["images"]], axis=1)[:, ::97] / 255.0
        norm.update(image_mean=pixels.mean(1).tolist(), image_std=(pixels.std(1) + 1e-3).tolist())
    test_prepared = prepare(model.cfg, test_runs, classes, depth) if test_runs else None
    optimiser = torch.optim.RMSprop(model.parameters(), lr=cfg.lr, alpha=cfg.rms_decay)
    if state is not None:
        optimiser.load_state_dict(state["optimizer"])
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if state is None:
        plot_clusters(np.concatenate([r.action for r in train_runs]), classes, out / "clusters.png")
    first = int(state["epoch"]) + 1 if state else 1
    best = float(state.get("best_test_loss", np.inf)) if state else np.inf
    extra = {"gaze_encoder": encoder_info, "train": asdict(cfg)}
    metrics: dict = {}
    for epoch in range(first, cfg.epochs + 1):
        t0, losses = time.perf_counter(), []
        model.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        batches = list(_epoch_batches(prepared, cfg, rng))
        for batch in tqdm(batches, desc=f"policy ({model.cfg.encoder}) epoch {epoch}/{cfg.epochs}",
                          unit="batch", disable=not progress, leave=False):
            loss = step_loss(model, batch, cfg, norm)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimiser.step()
            losses.append(loss.item())
        model.eval()
        metrics = {"epoch": epoch, "train_loss": round(float(np.mean(losses)), 6)}
        if test_prepared is not None:
            result = evaluate_runs(model, test_prepared, classes, norm)
            metrics.update(test_loss=round(result["loss"], 6), test_top1=round(result["manoeuvre"]["top1"], 4),
                           test_decision_accuracy=round(result["decision"]["accuracy"], 4))
        score = metrics.get("test_loss", metrics["train_loss"])
        metrics["seconds"] = round(time.perf_counter() - t0, 2)
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(metrics) + "\n")
        common = dict(normalisation=norm, epoch=epoch, metrics=metrics, **extra)
        if score < best or test_prepared is None:
            best = score
            save_checkpoint(out / "best.pt", model, classes, depth, fps, best_test_loss=best, **common)
        save_checkpoint(out / "last.pt", model, classes, depth, fps, optimizer=optimiser.state_dict(),
                        best_test_loss=best, **common)
        if progress:
            print(json.dumps(metrics), flush=True)
    return {"out": str(out), "epochs": cfg.epochs, "classes": classes.count, "train_runs": len(train_runs),
            "test_runs": len(test_runs), "last": metrics, "best_test_loss": best}

