"""Gaze-model checkpoints: the weights with everything needed to use them again.

A checkpoint is a ``torch.save`` dict: ``format``, ``kind`` (a, b, c), ``model`` (the
:class:`~services.gaze_encoder.models.ModelConfig`), ``normalisation`` (the image ``mean`` and
``std`` the model was trained with), ``train`` (the training config), ``epoch``,
``state_dict``; a training checkpoint (``last.pt``) also holds ``optimizer`` and the early
stopping state for ``--resume``. A shipped checkpoint (format 2) keeps its largest weights as
``int8`` with one float32 scale per output row under ``quantised`` and the rest in half
precision in ``state_dict``; loading puts them back in float32. Loaded with
``weights_only=True``: plain data only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from services.gaze_encoder.models import GazeModel, ModelConfig
from shared.checkpoints import CheckpointError, load_torch, save_torch  # CheckpointError: callers import it from here

FORMAT = "trepang-gaze-encoder"
FORMAT_VERSION = 2
# Weights with at least this many elements ship as int8 with per-row scales: ResNet18's
# layer4 convolutions and the spatial bottleneck and decoder FCs, 80 % of the weights.
# Symmetric per-output-channel scales are the usual weight quantisation; the drift it causes on
# the predicted gaze point is measured and printed by ``trepang encoder ship``.
QUANTISE_MIN_ELEMENTS = 1 << 20


def save_checkpoint(path: Path, model: GazeModel, mean: list[float], std: list[float], **extra: Any) -> None:
    ckpt = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": model.cfg.kind,
            "model": model.cfg.to_dict(), "normalisation": {"mean": list(mean), "std": list(std)},
            "state_dict": model.state_dict(), **extra}
    save_torch(path, ckpt)


def load_checkpoint(path: Path) -> dict[str, Any]:
    return load_torch(path, FORMAT, "a gaze-encoder checkpoint", version=FORMAT_VERSION,
                      missing=f"no gaze model at {path}: train one with `trepang encoder train`")


def model_from_checkpoint(ckpt: dict[str, Any], device: torch.device | str = "cpu") -> GazeModel:
    try:
        model = GazeModel(ModelConfig.from_dict(ckpt["model"]))
        model.load_state_dict({**ckpt["state_dict"], **dequantised(ckpt.get("quantised", {}))})
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"checkpoint does not describe a gaze model: {exc}") from exc
    return model.to(device).eval()


# What a shipped checkpoint keeps: enough to run and to say how it was made (no optimiser state).
SHIPPED_KEYS = ("format", "format_version", "kind", "model", "normalisation", "train", "epoch", "metrics")


def quantised_rows(weight: torch.Tensor) -> dict[str, torch.Tensor]:
    """``weight`` as int8 ``q`` and a float32 ``scale`` per output row (dim 0): w ~ q * scale."""
    rows = weight.float().reshape(weight.shape[0], -1)
    scale = (rows.abs().amax(dim=1) / 127.0).clamp_min(1e-12)
    q = torch.round(rows / scale[:, None]).clamp(-127, 127).to(torch.int8)
    return {"q": q.reshape(weight.shape), "scale": scale}


def dequantised(quantised: dict[str, dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    out = {}
    for name, entry in quantised.items():
        q, scale = entry["q"], entry["scale"]
        out[name] = (q.float().reshape(q.shape[0], -1) * scale[:, None]).reshape(q.shape)
    return out


def ship_checkpoint(src: Path, dst: Path) -> tuple[int, float]:
    """Write ``src`` as the checkpoint to ship: no optimiser, the weights of at least
    ``QUANTISE_MIN_ELEMENTS`` in int8 with per-row scales, the rest in half precision (the spatial
    model's 73 MB become 20 MB; loading casts all back to float32). Returns (bytes written, the
    largest difference of the predicted gaze point between the two on a fixed input, in
    normalised image coordinates)."""
    ckpt = load_checkpoint(src)
    shipped = {k: ckpt[k] for k in SHIPPED_KEYS if k in ckpt}
    shipped["format_version"] = FORMAT_VERSION
    state = {**ckpt["state_dict"], **dequantised(ckpt.get("quantised", {}))}
    big = {k for k, v in state.items() if v.is_floating_point() and v.dim() >= 2 and v.numel() >= QUANTISE_MIN_ELEMENTS}
    shipped["quantised"] = {k: quantised_rows(state[k]) for k in sorted(big)}
    shipped["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in state.items() if k not in big}
    dst = Path(dst)
    save_torch(dst, shipped)
    full, half = model_from_checkpoint(ckpt), model_from_checkpoint(load_checkpoint(dst))
    size = int(full.cfg.image_size)
    x = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        drift = float((full.predict(full(x)[1])[0] - half.predict(half(x)[1])[0]).abs().max())
    return dst.stat().st_size, drift


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU; ``cuda`` without a GPU is a clear error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for but torch sees no CUDA GPU: use --device cpu")
    return device
