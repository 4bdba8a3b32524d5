"""``trepang detector train``: the project's training recipe for every detector model.

A run is described by one config file (TOML or JSON) with a ``[model]`` table
(:class:`~services.detector.models.ModelConfig`) and a ``[train]`` table
(:class:`TrainConfig`); command-line flags override the file. The run folder
gets ``last.pt`` (every epoch, for ``--resume``), ``best.pt`` (best validation
mAP@0.5) and ``log.jsonl`` (losses and evaluations).

* Fixed seeds: Python, numpy and torch are seeded from ``seed``, and the
  augmentation stream of each epoch from ``seed + epoch`` (so a resumed run
  sees the same augmentations it would have).
* Mixed precision (fp16 autocast + GradScaler) when training on CUDA.
* Several GPUs: run under ``torchrun --nproc_per_node N -m services.detector.train ...``;
  each rank trains on its shard (DistributedSampler) in DistributedDataParallel,
  rank 0 evaluates and writes checkpoints. On CPU DDP uses the gloo backend.
* ``max_minutes`` bounds the wall time (the benchmark's "same time budget").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from services.detector.data import AugmentConfig, VOCDataset, photometric
from services.detector.train_args import add_arguments  # noqa: F401  (the options live without torch)
from services.detector.inference import PAD, CheckpointError, float_state, load_checkpoint, save_checkpoint
from services.detector.models import MEAN, STD, ModelConfig, build_model
from shared.settings import config_from_dict, load_tables


@dataclass
class TrainConfig:
    data: str = ""
    out: str = "runs/detector"
    train_split: str = "train"
    val_split: str = "val"
    epochs: int = 30
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    optimizer: str = "adamw"           # adamw | sgd
    warmup_steps: int = 100
    grad_clip: float = 10.0
    # Learning-rate factor of the deformable parts' offset layers (names containing "offset" in the
    # R-FCN; Dai et al. 2017 call it beta). They start at zero; under Adam every weight moves by
    # ~lr per step whatever its gradient, so at the backbone's rate the sampling grid jumps around
    # before the features mean anything (the improved R-FCN reached 0.15 val mAP where the same
    # model without deformable convolution had 0.75). The CenterNet's "offset" head is not touched.
    offset_lr_scale: float = 1.0
    # Exponential moving average of the weights (0 = off). With it on, validation, best.pt and
    # the checkpoints' `state_dict` (what eval, export and the service load) are the average; the
    # raw weights ride along as `train_state_dict` for --resume. See `WeightAverage`.
    ema_decay: float = 0.0
    seed: int = 0
    eval_every: int = 5                # epochs
    eval_limit: int = 200              # validation images per periodic evaluation
    max_minutes: float = 0.0           # 0 = no limit; the cosine schedule then runs on elapsed time
    train_limit: int = 0               # use only the first N training images (0 = all)
    train_difficult: bool = False      # train on `difficult` boxes too (VOCDataset.train_difficult)
    train_crop: list[int] | None = None  # [w, h]: train on random crops of the scaled frames (objects keep
                                         # their test-time scale; far cheaper steps on a CPU)
    workers: int = 0
    threads: int = 0                   # torch CPU threads (0 = torch's default)
    device: str = "auto"
    amp: bool = True                   # only takes effect on CUDA
    augment: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        return config_from_dict(cls, data, "train")


def load_config(path: Path | None) -> tuple[ModelConfig, TrainConfig]:
    tables = load_tables(path, ("model", "train"), "training config")
    return ModelConfig.from_dict(tables["model"]), TrainConfig.from_dict(tables["train"])


class TensorDataset(Dataset):
    """VOC samples scaled by the model's input scale, normalised, as tensors."""

    def __init__(self, voc: VOCDataset, scale: float, crop: list[int] | None = None) -> None:
        self.voc, self.scale, self.crop = voc, scale, crop
        # Colour jitter after downscaling: the same jitter on a quarter of the pixels.
        voc.colour_jitter = False
        self.mean = np.asarray(MEAN, np.float32) * 255
        self.std = np.asarray(STD, np.float32) * 255

    def __len__(self) -> int:
        return len(self.voc)

    def __getitem__(self, index: int):
        s = self.voc[index]
        h, w = s.image.shape[:2]
        nw, nh = int(round(w * self.scale)), int(round(h * self.scale))
        image = cv2.resize(s.image, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else s.image
        if self.voc.augment_cfg is not None:
            image = photometric(image, self.voc.augment_cfg, self.voc._rng)
        x = torch.from_numpy(((image.astype(np.float32) - self.mean) / self.std)).permute(2, 0, 1)
        boxes = torch.from_numpy(s.boxes * np.float32(nw / w)).reshape(-1, 4)
        boxes[:, 1::2] = torch.from_numpy(s.boxes[:, 1::2] * np.float32(nh / h)).reshape(-1, 2)
        labels = torch.from_numpy(s.labels)
        if self.crop:
            x, boxes, labels = self._random_crop(x, boxes, labels)
        return x, {"boxes": boxes, "labels": labels}

    def _random_crop(self, x: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor):
        """A crop of ``self.crop`` pixels, centred near a random object 70 % of the time
        (so crops are rarely empty); boxes whose centre leaves the crop are dropped."""
        cw, ch = self.crop
        _, h, w = x.shape
        cw, ch = min(cw, w), min(ch, h)
        rng = self.voc._rng
        if len(boxes) and rng.random() < 0.7:
            b = boxes[rng.randrange(len(boxes))]
            cx = float(b[0] + b[2]) / 2 + rng.uniform(-cw / 3, cw / 3)
            cy = float(b[1] + b[3]) / 2 + rng.uniform(-ch / 3, ch / 3)
            x0 = int(min(max(0, cx - cw / 2), w - cw))
            y0 = int(min(max(0, cy - ch / 2), h - ch))
        else:
            x0, y0 = rng.randint(0, w - cw), rng.randint(0, h - ch)
        x = x[:, y0:y0 + ch, x0:x0 + cw]
        if len(boxes):
            centre = (boxes[:, :2] + boxes[:, 2:]) / 2
            keep = (centre[:, 0] >= x0) & (centre[:, 0] < x0 + cw) & (centre[:, 1] >= y0) & (centre[:, 1] < y0 + ch)
            boxes, labels = boxes[keep].clone(), labels[keep]
            area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
            boxes[:, 0::2] = (boxes[:, 0::2] - x0).clamp(0, cw)
            boxes[:, 1::2] = (boxes[:, 1::2] - y0).clamp(0, ch)
            # A box cut to less than half by the crop would teach the size head to shrink
            # big organisms: drop it (its centre is in the crop, so this is rare).
            whole = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) >= 0.5 * area
            boxes, labels = boxes[whole], labels[whole]
        return x, boxes, labels


def collate(batch):
    h = max(x.shape[1] for x, _ in batch)
    w = max(x.shape[2] for x, _ in batch)
    h, w = math.ceil(h / PAD) * PAD, math.ceil(w / PAD) * PAD
    images = torch.zeros(len(batch), 3, h, w)
    for i, (x, _) in enumerate(batch):
        images[i, :, : x.shape[1], : x.shape[2]] = x
    return images, [t for _, t in batch]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _ModelPredictor:
    """Adapter so periodic evaluation uses the same code as ``trepang detector eval``."""

    def __init__(self, model: torch.nn.Module, cfg: ModelConfig, device: torch.device) -> None:
        self.model, self.cfg, self.device = model, cfg, device

    @torch.inference_mode()
    def __call__(self, images):
        from services.detector.inference import Prediction, preprocess

        was_training = self.model.training
        self.model.eval()
        start = time.perf_counter()
        tensor, factors = preprocess(images, self.cfg.input_scale, self.device)
        outs = self.model(tensor)
        ms = (time.perf_counter() - start) * 1000
        if was_training:
            self.model.train()
        preds = []
        for out, (fx, fy, w, h) in zip(outs, factors):
            b = out["boxes"].float().cpu().numpy().astype(np.float64).reshape(-1, 4)
            b[:, [0, 2]] = np.clip(b[:, [0, 2]] * fx, 0, w)
            b[:, [1, 3]] = np.clip(b[:, [1, 3]] * fy, 0, h)
            preds.append(Prediction(b, out["scores"].float().cpu().numpy(), out["labels"].cpu().numpy(), ms))
        return preds


def evaluate_model(model, cfg: ModelConfig, voc: VOCDataset, device) -> dict:
    from services.detector.evaluate import detect_dataset, summarize

    predictor = _ModelPredictor(model, cfg, device)
    old = getattr(model, "score_threshold", None)
    if old is not None:
        model.score_threshold = min(old, 0.01)
    try:
        gts, dets, lat = detect_dataset(predictor, voc, progress=False)
    finally:
        if old is not None:
            model.score_threshold = old
    return summarize(gts, dets, cfg.classes, lat)


def _subset(voc: VOCDataset, limit: int) -> VOCDataset:
    if not limit or len(voc) <= limit:
        return voc
    step = len(voc) / limit
    keep = sorted({int(i * step) for i in range(limit)})
    sub = VOCDataset.__new__(VOCDataset)
    sub.__dict__.update(voc.__dict__)
    sub.ids = [voc.ids[i] for i in keep]
    sub.annotations = [voc.annotations[i] for i in keep]
    return sub


def lr_at(step: int, total: int, cfg: TrainConfig, time_fraction: float = 0.0) -> float:
    """Linear warm-up, then cosine decay to 2 % over the run. Under a time budget the
    progress is the larger of the step and the time fraction, so a run cut by
    ``max_minutes`` still ends at a low learning rate."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = max(time_fraction, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def run_time_fraction(t0: float, max_minutes: float, world: int, device: torch.device) -> float:
    """The fraction of the time budget used (0 without one). Under DDP the ranks take the
    largest of theirs: each rank's clock differs by milliseconds (rank 0 also evaluates), and a
    rank that stopped alone, or stepped at another learning rate, would hang the others in
    their next all-reduce or let the replicas drift apart."""
    if max_minutes <= 0:
        return 0.0
    fraction = (time.monotonic() - t0) / (max_minutes * 60)
    if world > 1:
        agreed = torch.tensor([fraction], dtype=torch.float64, device=device)
        dist.all_reduce(agreed, op=dist.ReduceOp.MAX)
        fraction = float(agreed.item())
    return fraction


class WeightAverage:
    """Exponential moving average of a model's weights (Polyak averaging, as YOLOv5's ModelEMA
    and the Mean Teacher use it): after each optimiser step, every float parameter and buffer
    (batch-norm statistics included) becomes ``a = d a + (1 - d) w``, integer buffers (batch
    norm's step counter) are copied. The decay ramps up as ``d_t = min(decay, (1 + t) / (10 + t))``
    so that early updates are not dominated by the starting weights; ``decay`` 0.999 averages
    over about the last thousand steps. Why: a small model trained on a few thousand images ends
    its run with weights that still jump from step to step; the average sits between those
    jumps and generalises better, at no cost at inference (the same network, other weights)."""

    def __init__(self, model: torch.nn.Module, decay: float, updates: int = 0) -> None:
        import copy

        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema_decay must lie in (0, 1), got {decay}")
        self.decay, self.updates = decay, updates
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    def current_decay(self) -> float:
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = self.current_decay()
        live = model.state_dict()
        for name, avg in self.model.state_dict().items():
            if avg.dtype.is_floating_point:
                avg.mul_(d).add_(live[name].detach(), alpha=1.0 - d)
            else:
                avg.copy_(live[name])


def parameter_groups(model: torch.nn.Module, arch: str, offset_lr_scale: float) -> list[dict]:
    """Optimiser groups: the R-FCN's deformable offset layers at ``offset_lr_scale`` x the rate."""
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not arch.startswith("rfcn") or offset_lr_scale == 1.0:
        return [{"params": [p for _, p in trainable], "lr_scale": 1.0}]
    offsets = [p for n, p in trainable if "offset" in n]
    rest = [p for n, p in trainable if "offset" not in n]
    return [{"params": rest, "lr_scale": 1.0}, {"params": offsets, "lr_scale": offset_lr_scale}]


def _added_branches(model: torch.nn.Module, missing: list[str]) -> list[str]:
    """The model's additive branches (``additive_branches()``: a CenterNet's residual bodies and box
    branch) whose every weight is missing from the checkpoint: a config with more ``blocks`` or a
    ``box_head_channels`` the checkpoint lacks. Each gets its last layer zeroed, so it adds nothing
    and the grown model starts as exactly the checkpoint's detector (a block's input is post-ReLU,
    hence ``relu(x + 0) = x``; Goyal et al.'s zero-init residual); training then opens it.
    Returns their key prefixes. Models without additive branches (R-FCN, Faster R-CNN) grow none."""
    branches = model.additive_branches() if hasattr(model, "additive_branches") else {}
    missing_set = set(missing)
    added = []
    for name, branch in branches.items():
        # (batch norm's step counter is never reported missing: torch defaults it)
        keys = [f"{name}.{k}" for k in branch.state_dict() if not k.endswith("num_batches_tracked")]
        if keys and all(k in missing_set for k in keys):
            torch.nn.init.zeros_(branch[-1].weight)
            torch.nn.init.zeros_(branch[-1].bias)
            added.append(f"{name}.")
    return added


def init_weights(model: torch.nn.Module, path: Path, classes: list[str]) -> list[str]:
    """Load a checkpoint's weights into ``model`` (``train --init``); returns the added parameter
    names. Anything else that does not match is a clear error, never a silent partial load."""
    ckpt = load_checkpoint(path, classes)
    try:
        result = model.load_state_dict(float_state(ckpt), strict=False)
    except RuntimeError as exc:          # shapes differ (another width): the first lines name them
        detail = "; ".join(line.strip() for line in str(exc).splitlines()[1:4])
        raise CheckpointError(f"{path}: its weights do not fit this model config ({detail})") from None
    added = tuple(_added_branches(model, list(result.missing_keys)))
    bad_missing = [k for k in result.missing_keys if not k.startswith(added)]
    if bad_missing or result.unexpected_keys:
        raise CheckpointError(f"{path}: its weights do not fit this model config (missing {bad_missing[:5]}, "
                              f"unexpected {result.unexpected_keys[:5]}); only whole residual blocks and "
                              "the box branch may be added")
    return list(result.missing_keys)


def train(model_cfg: ModelConfig, cfg: TrainConfig, resume: Path | None = None, progress: bool = True,
          recipe: str = "", init: Path | None = None) -> dict:
    """Train; returns the final summary (best mAP, paths). Works alone or under torchrun."""
    from tqdm import tqdm

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed + rank)
    if not cfg.data:
        raise ValueError("no training data: give --data VOC_DIR (make one with `trepang detector dataset`)")
    augment_cfg = AugmentConfig(**cfg.augment)
    train_voc = VOCDataset(Path(cfg.data), cfg.train_split, tuple(model_cfg.classes), augment_cfg, cfg.seed,
                           train_difficult=cfg.train_difficult)
    if cfg.train_limit and len(train_voc) > cfg.train_limit:
        train_voc.ids = train_voc.ids[: cfg.train_limit]
        train_voc.annotations = train_voc.annotations[: cfg.train_limit]
    val_voc = _subset(VOCDataset(Path(cfg.data), cfg.val_split, tuple(model_cfg.classes)), cfg.eval_limit)
    model = build_model(model_cfg).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    groups = parameter_groups(model, model_cfg.arch, cfg.offset_lr_scale)
    if cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(groups, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "adamw":
        optimizer = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        raise ValueError(f"unknown optimizer {cfg.optimizer!r} (adamw or sgd)")
    use_amp = cfg.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    start_epoch, step, best, history = 0, 0, -1.0, []
    average: WeightAverage | None = None
    out = Path(cfg.out)
    if init is not None and resume is not None:
        raise ValueError("give --resume (continue a run) or --init (new run from its weights), not both")
    if init is not None:
        added = init_weights(model, init, model_cfg.classes)
        if rank == 0:
            print(f"train: weights from {init}" + (f"; new (start as no-ops): {', '.join(added)}" if added else ""),
                  file=sys.stderr)
    if resume is not None:
        ckpt = load_checkpoint(resume, model_cfg.classes)
        # a checkpoint written with the average on holds the average as `state_dict`
        averaged = "train_state_dict" in ckpt
        model.load_state_dict(float_state(ckpt, "train_state_dict" if averaged else "state_dict"))
        if cfg.ema_decay and averaged:
            average = WeightAverage(model, cfg.ema_decay, int(ckpt.get("ema_updates", 0)))
            average.model.load_state_dict(float_state(ckpt))
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, step = int(ckpt.get("epoch", 0)), int(ckpt.get("step", 0))
        best = float(ckpt.get("best", -1.0))
        history = list(ckpt.get("history", []))
        before = ckpt.get("train") or {}
        changed = [f"{key} {before.get(key)!r} -> {getattr(cfg, key)!r}" for key in ("data", "val_split", "eval_limit")
                   if before.get(key) != getattr(cfg, key)]
        if changed:
            # A best mAP measured on other validation images is no bar for these: carried over, it
            # kept a leg on a larger data set from ever writing best.pt (0.851 on the old 120
            # images against 0.843 on the new ones, 2026-12-14).
            if rank == 0:
                print(f"train: the validation set differs from the resumed run's ({', '.join(changed)}); "
                      "best.pt starts afresh", file=sys.stderr)
            best = -1.0
    if cfg.ema_decay and average is None:
        average = WeightAverage(model, cfg.ema_decay)
    # what is validated and written as the checkpoint's detector
    deployed = average.model if average is not None else model
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None, find_unused_parameters=True)
    tensors = TensorDataset(train_voc, model_cfg.input_scale, cfg.train_crop)
    sampler = torch.utils.data.distributed.DistributedSampler(tensors, world, rank, seed=cfg.seed) if world > 1 else None
    generator = torch.Generator().manual_seed(cfg.seed)
    loader = DataLoader(tensors, batch_size=cfg.batch_size, shuffle=sampler is None, sampler=sampler,
                        num_workers=cfg.workers, collate_fn=collate, drop_last=len(tensors) > cfg.batch_size,
                        generator=generator, persistent_workers=False,
                        worker_init_fn=lambda wid: train_voc.reseed(cfg.seed * 1000 + wid + random.randint(0, 1 << 30)))
    total_steps = cfg.epochs * max(1, len(loader))
    out.mkdir(parents=True, exist_ok=True)
    log_file = open(out / "log.jsonl", "a") if rank == 0 else None
    t0 = time.monotonic()
    time_fraction = 0.0
    stopped_early = False
    epoch = start_epoch
    last_eval: dict | None = None

    def checkpoint(path: Path, epoch_done: int, metrics: dict | None) -> None:
        extra = {"epoch": epoch_done, "step": step, "best": best, "history": history, "train": asdict(cfg),
                 "optimizer": optimizer.state_dict(), "metrics": metrics or {}, "recipe": recipe}
        if average is not None:
            extra.update(train_state_dict=model.state_dict(), ema_updates=average.updates)
        save_checkpoint(path, deployed, model_cfg, extra)

    for epoch in range(start_epoch, cfg.epochs):
        if sampler is not None:
            sampler.set_epoch(epoch)
        train_voc.reseed(cfg.seed * 1000 + epoch)
        net.train()
        sums: dict[str, float] = {}
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not progress or rank != 0, leave=False)
        for images, targets in bar:
            lr = lr_at(step, total_steps, cfg, time_fraction)
            for g in optimizer.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            images = images.to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
                losses = net(images, targets)
            loss = sum(losses.values())
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {loss.item()} at step {step}: lower the learning rate")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            if average is not None:
                average.update(model)
            step += 1
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            sums["total"] = sums.get("total", 0.0) + float(loss.detach())
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}", lr=f"{optimizer.param_groups[0]['lr']:.1e}")
            # checked after the step, so a budget spent at an epoch's end starts no empty epoch
            time_fraction = run_time_fraction(t0, cfg.max_minutes, world, device)
            if time_fraction >= 1.0:
                stopped_early = True
                break
        bar.close()
        n_batches = max(1, len(loader))
        record = {"epoch": epoch + 1, "step": step, "minutes": (time.monotonic() - t0) / 60,
                  **{f"loss_{k}": v / n_batches for k, v in sums.items()}}
        final = stopped_early or epoch + 1 == cfg.epochs
        if rank == 0 and ((epoch + 1) % max(1, cfg.eval_every) == 0 or final):
            last_eval = evaluate_model(deployed, model_cfg, val_voc, device)
            record["val_mAP50"] = last_eval["iou"]["0.5"]["mAP"]
            record["val_mAP70"] = last_eval["iou"]["0.7"]["mAP"]
            record["val_small50"] = last_eval["iou"]["0.5"]["size"]["small"]
            record["val_mAP50_all"] = last_eval["map50_all"]      # difficult boxes scored too
            m = record["val_mAP50"]
            if not math.isnan(m) and m > best:
                best = m
                history.append(record)
                checkpoint(out / "best.pt", epoch + 1, {k: v for k, v in last_eval.items() if k != "pr"})
            else:
                history.append(record)
            tqdm.write(f"epoch {epoch + 1}: loss {record.get('loss_total', 0):.3f}  val mAP@0.5 "
                       f"{record['val_mAP50']:.3f}  mAP@0.7 {record['val_mAP70']:.3f}  all {record['val_mAP50_all']:.3f}  "
                       f"(best {best:.3f})",
                       file=sys.stderr)
        else:
            history.append(record)
        if rank == 0:
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
            checkpoint(out / "last.pt", epoch + 1, {k: v for k, v in (last_eval or {}).items() if k != "pr"})
        if stopped_early:
            break
    if log_file is not None:
        log_file.close()
        _write_learning_curve(out)
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return {"best_mAP50": best, "epochs_done": epoch + 1 if cfg.epochs else 0, "steps": step,
            "minutes": (time.monotonic() - t0) / 60, "stopped_by_time": stopped_early,
            "best": str(out / "best.pt"), "last": str(out / "last.pt"), "history": history}


def _write_learning_curve(out: Path) -> None:
    """learning_curve.png from the run's log.jsonl (all of it: a resumed run's too). A plot that
    fails is a warning, never a failed training."""
    from services.detector.curves import plot_learning_curve, read_log

    try:
        plot_learning_curve([(out.name, read_log(out / "log.jsonl"), 0)], out / "learning_curve.png")
    except Exception as exc:  # matplotlib missing or broken: the checkpoints are what matter
        print(f"train: no learning_curve.png: {type(exc).__name__}: {exc}", file=sys.stderr)


def from_args(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig]:
    model_cfg, cfg = load_config(args.config)
    for name in ("data", "out", "epochs", "batch_size", "lr", "seed", "max_minutes", "device", "threads"):
        value = getattr(args, name, None)
        if value is not None:
            setattr(cfg, name, value)
    if getattr(args, "arch", None):
        model_cfg.arch = args.arch
    return model_cfg, cfg


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.detector.train",
                                     description="Train a Trepang detector (also under torchrun for DDP).")
    add_arguments(parser)
    args = parser.parse_args(argv)
    model_cfg, cfg = from_args(args)
    recipe = " ".join(["trepang detector train", *(argv if argv is not None else sys.argv[1:])])
    summary = train(model_cfg, cfg, args.resume, not args.no_progress, recipe, args.init)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
