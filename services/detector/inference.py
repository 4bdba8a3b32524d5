"""Checkpoints and inference: load a model with its config, class list and
normalisation, and turn RGB frames (any size) into boxes in the frame's pixels.

A checkpoint is a ``torch.save`` dict (see :func:`save_checkpoint`) that carries
everything needed to use it: the model config (architecture, classes, input
scale), the normalisation, the weights, and for resuming the optimiser state,
epoch and step. :class:`CheckpointError` names the file and what is wrong
(missing, not a Trepang checkpoint, other classes than expected).

Preprocessing: a frame is scaled by the model's ``input_scale`` (640x480 ->
320x240 by default) and padded at the right/bottom to a multiple of 32, so a
300x300 crop (paper 001) is seen at the same scale as a full frame, which is
what the model was trained on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from services.detector.models import MEAN, STD, ModelConfig, build_model
from shared.checkpoints import CheckpointError, load_torch, save_torch

FORMAT = "trepang-detector/1"
PAD = 32
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"


def save_checkpoint(path: Path, model: torch.nn.Module, cfg: ModelConfig, extra: dict[str, Any] | None = None,
                    half: bool = False) -> None:
    """Write a checkpoint atomically (a crash mid-save never leaves half a file).
    ``half`` stores float weights as float16 (the shipped model; loaded back as float32)."""
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "model": cfg.to_dict(), "classes": list(cfg.classes),
               "normalization": {"mean": list(MEAN), "std": list(STD)}, "state_dict": state, **(extra or {})}
    save_torch(path, payload)


def load_checkpoint(path: Path, expected_classes: Sequence[str] | None = None,
                    map_location: str | torch.device = "cpu") -> dict:
    ckpt = load_torch(path, FORMAT, "a Trepang detector checkpoint", map_location=map_location,
                      missing=f"model checkpoint {path} does not exist "
                              "(train one with `trepang detector train`, or use the shipped default)")
    classes = list(ckpt.get("classes") or [])
    if expected_classes is not None and list(expected_classes) != classes:
        raise CheckpointError(f"{path} detects classes {classes}, but {list(expected_classes)} are expected; "
                              "use a checkpoint trained on these classes or change the expected class list")
    return ckpt


def float_state(ckpt: dict, key: str = "state_dict") -> dict[str, torch.Tensor]:
    """A checkpoint's weights as float32 (exported checkpoints store them as float16). ``key``:
    which weights (a run with a weight average also holds its raw ones, ``train_state_dict``)."""
    return {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt[key].items()}


def model_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, ModelConfig]:
    cfg = ModelConfig.from_dict(ckpt["model"])
    model = build_model(cfg)
    try:
        model.load_state_dict(float_state(ckpt))
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint weights do not fit a {cfg.arch} model: {str(exc)[:300]}") from exc
    return model.to(device).eval(), cfg


def fold_batchnorm(module: torch.nn.Module) -> torch.nn.Module:
    """Fold every BatchNorm2d that directly follows a Conv2d in an ``nn.Sequential`` into the
    convolution (inference only: the statistics are frozen). Outputs are unchanged to float
    rounding; the CenterNet runs ~12 % faster on a CPU core. Modules that keep their norm
    layers as attributes (torchvision's ResNet blocks) are left as they are."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for child in module.children():
        if isinstance(child, torch.nn.Sequential):
            for i in range(len(child) - 1):
                conv, norm = child[i], child[i + 1]
                if isinstance(conv, torch.nn.Conv2d) and type(norm) is torch.nn.BatchNorm2d:
                    child[i] = fuse_conv_bn_eval(conv, norm)
                    child[i + 1] = torch.nn.Identity()
        fold_batchnorm(child)
    return module


@dataclass
class Prediction:
    boxes: np.ndarray       # [N, 4] frame pixels, x_min y_min x_max y_max
    scores: np.ndarray
    labels: np.ndarray      # 0-based class index
    latency_ms: float


def pick_device(requested: str = "auto") -> torch.device:
    if requested == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(requested)


def preprocess(images: Sequence[np.ndarray], scale: float, device: torch.device,
               channels_last: bool = False) -> tuple[torch.Tensor, list]:
    """Scale, normalise and pad a list of RGB uint8 frames into one batch tensor
    (``channels_last``: in the NHWC memory layout the frames already have, no copy)."""
    resized = []
    for image in images:
        h, w = image.shape[:2]
        nw, nh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
        resized.append(cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else image)
    bh = max(PAD, math.ceil(max(r.shape[0] for r in resized) / PAD) * PAD)
    bw = max(PAD, math.ceil(max(r.shape[1] for r in resized) / PAD) * PAD)
    batch = np.zeros((len(resized), bh, bw, 3), np.float32)
    mean = np.asarray(MEAN, np.float32) * 255
    std = np.asarray(STD, np.float32) * 255
    factors = []
    for i, (r, image) in enumerate(zip(resized, images)):
        batch[i, : r.shape[0], : r.shape[1]] = (r.astype(np.float32) - mean) / std
        factors.append((image.shape[1] / r.shape[1], image.shape[0] / r.shape[0], image.shape[1], image.shape[0]))
    tensor = torch.from_numpy(batch).permute(0, 3, 1, 2)
    tensor = tensor.contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    return tensor.to(device), factors


class Detector:
    """A loaded model that detects in RGB frames. Not thread-safe: one caller at a time."""

    def __init__(self, checkpoint: Path | str = DEFAULT_MODEL, device: str = "auto",
                 expected_classes: Sequence[str] | None = None, score_threshold: float | None = None) -> None:
        self.path = Path(checkpoint)
        self.device = pick_device(device)
        ckpt = load_checkpoint(self.path, expected_classes, map_location="cpu")
        self.model, self.cfg = model_from_checkpoint(ckpt, self.device)
        fold_batchnorm(self.model)
        # The CenterNet's convolutions run ~18 % faster on a CPU in the NHWC layout (measured on
        # the 2-core machine, bench/RESULTS.md); the R-FCNs' PS-RoI ops stay in the default layout.
        self.channels_last = self.cfg.arch == "centernet" and self.device.type == "cpu"
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.classes = list(self.cfg.classes)
        self.score_threshold = self.cfg.score_threshold if score_threshold is None else score_threshold
        self.name = f"{self.cfg.arch}:{self.path.name}"
        self.info = {k: ckpt.get(k) for k in ("epoch", "step", "metrics", "recipe") if k in ckpt}

    @torch.inference_mode()
    def predict_batch(self, images: Sequence[np.ndarray],
                      thresholds: Sequence[float | None] | None = None) -> list[Prediction]:
        """Boxes of each image down to its threshold (``thresholds``, one per image; None: the
        detector's ``score_threshold``)."""
        start = time.perf_counter()
        thresholds = list(thresholds) if thresholds is not None else [None] * len(images)
        tensor, factors = preprocess(images, self.cfg.input_scale, self.device, self.channels_last)
        outputs = self.model(tensor)
        results = []
        for out, (fx, fy, w, h), threshold in zip(outputs, factors, thresholds):
            boxes = out["boxes"].float().cpu().numpy().reshape(-1, 4).astype(np.float64)
            scores = out["scores"].float().cpu().numpy()
            labels = out["labels"].cpu().numpy().astype(np.int64)
            keep = scores >= (self.score_threshold if threshold is None else threshold)
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
            boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]] * fx, 0, w)
            boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]] * fy, 0, h)
            ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]) & np.isfinite(boxes).all(1)
            results.append(Prediction(boxes[ok], scores[ok], labels[ok], 0.0))
        latency = (time.perf_counter() - start) * 1000.0
        for r in results:
            r.latency_ms = latency
        return results

    def predict(self, image: np.ndarray) -> Prediction:
        return self.predict_batch([image])[0]

    @property
    def score_threshold(self) -> float:
        return self._score_threshold

    @score_threshold.setter
    def score_threshold(self, value: float) -> None:
        # The models pre-filter their candidates by their own threshold (before NMS, to bound
        # its cost); a Detector threshold below it must reach them, or it would change nothing.
        self._score_threshold = float(value)
        if hasattr(self.model, "score_threshold"):
            self.model.score_threshold = min(float(self.cfg.score_threshold), self._score_threshold)
