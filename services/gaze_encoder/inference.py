"""One frame through a gaze model: bottleneck features, predicted gaze point and map.

Plain torch, no bus: the service and any tool use it alike. The frame is preprocessed as in
training (whole frame resized to the model's square input, normalised with the
checkpoint's mean and std)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.gaze_encoder.checkpoint import load_checkpoint, model_from_checkpoint, resolve_device
from services.gaze_encoder.data import normalise, resize_square


@dataclass(frozen=True)
class Encoding:
    features: np.ndarray     # the bottleneck, float32 (512 for ResNet18)
    point: tuple[float, float]
    gaze_map: np.ndarray     # 64 x 64, sums to 1


def normalise_depth(depth_m: float, depth_min_m: float, depth_max_m: float) -> float:
    """Depth mapped linearly from [min, max] to [-1, 1] (paper 000 sec. II.B), clipped."""
    span = depth_max_m - depth_min_m
    return float(np.clip(2.0 * (depth_m - depth_min_m) / span - 1.0, -1.0, 1.0))


class GazeEncoder:
    """A loaded checkpoint, ready for frames (RGB uint8 H x W x 3)."""

    def __init__(self, path: Path, device: str = "auto") -> None:
        ckpt = load_checkpoint(path)
        self.device = resolve_device(device)
        self.model = model_from_checkpoint(ckpt, self.device)
        self.kind = ckpt["kind"]
        self.mean, self.std = ckpt["normalisation"]["mean"], ckpt["normalisation"]["std"]
        self.name = f"{Path(path).name} ({self.kind}, epoch {int(ckpt.get('epoch', 0))})"

    @torch.no_grad()
    def encode_batch(self, images_rgb: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(features N x 512 float32, predicted gaze points N x 2) of several frames at once."""
        size = self.model.cfg.image_size
        x = torch.from_numpy(np.stack([normalise(resize_square(im, size), self.mean, self.std) for im in images_rgb]))
        z, out = self.model(x.to(self.device))
        points, _ = self.model.predict(out)
        return z.float().cpu().numpy(), points.clamp(0, 1).float().cpu().numpy()

    @torch.no_grad()
    def encode(self, image_rgb: np.ndarray) -> Encoding:
        size = self.model.cfg.image_size
        x = torch.from_numpy(normalise(resize_square(image_rgb, size), self.mean, self.std))[None].to(self.device)
        z, out = self.model(x)
        points, maps = self.model.predict(out)
        u, v = (float(c) for c in points[0].clamp(0, 1).cpu())
        return Encoding(z[0].float().cpu().numpy(), (u, v), maps[0].float().cpu().numpy())
