"""Paper 000's policy networks (sec. II.C, III.B).

* :class:`GazeLSTMPolicy` — the proposed one: the frozen gaze encoder's 512-d bottleneck plus
  the depth in [-1, 1] (513 inputs) into a two-layer LSTM; a manoeuvre head classifies the
  command into the 5^4 = 625 classes of :mod:`services.policy.discretise`, a decision head says
  servo (0) or land (1). The two tasks share the LSTM (Fig. 2: "the two subtasks, selected by
  a switch signal, share the same state representation input").
* :class:`SpatialSoftmaxPolicy` — the baseline of Fig. 6: an end-to-end network from the image,
  whose convolutional encoder ends in a spatial softmax (the expected image position of each
  feature map, Levine et al.'s keypoints), the keypoints plus depth into the same LSTM and heads.

Both take sequences (B x T x ...) and return per-step logits and the LSTM state, so training
runs on windows of 8 and the live policy one step at a time with the state carried.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from shared.settings import config_from_dict

ENCODERS = ("gaze", "spatial_softmax")


@dataclass
class PolicyConfig:
    encoder: str = "gaze"            # gaze: features from the gaze encoder; spatial_softmax: images
    feature_dim: int = 512           # the gaze encoder's bottleneck
    hidden: int = 513                # paper 000: "latent space size as 512 + 1"
    layers: int = 2
    classes: int = 625
    dropout: float = 0.0
    # the spatial-softmax baseline's image encoder
    image_size: int = 96
    channels: list[int] = field(default_factory=lambda: [32, 32, 32])
    keypoints: int = 32
    softmax_gain: float = 10.0       # the spatial softmax's initial inverse temperature (learned)

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder {self.encoder!r} is not one of {', '.join(ENCODERS)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        return config_from_dict(cls, d, "model")

    @property
    def input_dim(self) -> int:
        """The LSTM's input: features (or 2 coordinates per keypoint) plus the depth."""
        return (self.feature_dim if self.encoder == "gaze" else 2 * self.keypoints) + 1


class Heads(nn.Module):
    """Two-layer LSTM and the manoeuvre (625) and decision (2) heads."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.lstm = nn.LSTM(cfg.input_dim, cfg.hidden, num_layers=cfg.layers, batch_first=True,
                            dropout=cfg.dropout if cfg.layers > 1 else 0.0)
        self.manoeuvre = nn.Linear(cfg.hidden, cfg.classes)
        self.decision = nn.Linear(cfg.hidden, 2)

    def forward(self, x: torch.Tensor, state=None):
        h, state = self.lstm(x, state)
        return self.manoeuvre(h), self.decision(h), state


class GazeLSTMPolicy(nn.Module):
    """Input B x T x 513: the bottleneck features and the normalised depth, last.

    The features are standardised inside the model by the training features' per-dimension
    mean and std (buffers, so the checkpoint carries them and every user applies them alike):
    the encoder's ReLU bottleneck is all positive, of a scale set by its own training, and an
    LSTM fed it raw at RMSProp's lr 0.005 diverges in its first epoch."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.heads = Heads(cfg)
        self.register_buffer("feature_mean", torch.zeros(cfg.feature_dim))
        self.register_buffer("feature_std", torch.ones(cfg.feature_dim))

    def set_feature_stats(self, features) -> None:
        f = torch.as_tensor(features, dtype=torch.float32)
        self.feature_mean.copy_(f.mean(0))
        self.feature_std.copy_(f.std(0).clamp_min(1e-3))

    def forward(self, x: torch.Tensor, state=None):
        d = self.cfg.feature_dim
        x = torch.cat([(x[..., :d] - self.feature_mean) / self.feature_std, x[..., d:]], -1)
        return self.heads(x, state)


def spatial_softmax(maps: torch.Tensor, gain: torch.Tensor | float = 1.0) -> torch.Tensor:
    """B x C x H x W feature maps -> B x 2C expected (x, y) in [-1, 1] of each map's softmax
    of ``gain`` x the maps (Levine et al.'s softmax(a / alpha), gain = 1 / alpha)."""
    b, c, h, w = maps.shape
    p = torch.softmax(gain * maps.flatten(2), -1).view(b, c, h, w)
    ys = torch.linspace(-1, 1, h, device=maps.device)
    xs = torch.linspace(-1, 1, w, device=maps.device)
    ex = (p.sum(2) * xs).sum(-1)
    ey = (p.sum(3) * ys).sum(-1)
    return torch.stack([ex, ey], -1).flatten(1)


class KeypointEncoder(nn.Module):
    """Strided convolutions, a 1x1 convolution to ``keypoints`` maps, spatial softmax with a
    learned temperature. At temperature 1 the maps' softmax is nearly flat over the grid (the
    maps come out of batch norm at a scale of about 1), every keypoint sits near the centre
    whatever the picture, and the baseline learned nothing (it named the commonest class from its
    first epoch); Levine et al. learn the temperature, and a start at ``softmax_gain`` = 10 makes
    the keypoints move with the picture from the first step."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(cfg.channels):
            layers += [nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride=2 if i < 2 else 1, padding=2 if i == 0 else 1),
                       nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        layers.append(nn.Conv2d(c_in, cfg.keypoints, 1))
        self.conv = nn.Sequential(*layers)
        self.log_gain = nn.Parameter(torch.tensor(math.log(cfg.softmax_gain)))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return spatial_softmax(self.conv(images), self.log_gain.exp())


class SpatialSoftmaxPolicy(nn.Module):
    """Input: images B x T x 3 x S x S and depth B x T x 1."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = KeypointEncoder(cfg)
        self.heads = Heads(cfg)

    def forward(self, images: torch.Tensor, depth: torch.Tensor, state=None):
        b, t = images.shape[:2]
        keypoints = self.encoder(images.flatten(0, 1)).view(b, t, -1)
        return self.heads(torch.cat([keypoints, depth], -1), state)


def build_policy(cfg: PolicyConfig) -> nn.Module:
    return GazeLSTMPolicy(cfg) if cfg.encoder == "gaze" else SpatialSoftmaxPolicy(cfg)


def masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean cross entropy over the steps where ``mask`` is true (padding and left-out steps are
    not counted); 0 when none is."""
    flat = F.cross_entropy(logits.flatten(0, 1), target.flatten(), reduction="none")
    m = mask.flatten().float()
    return (flat * m).sum() / m.sum().clamp_min(1.0)
