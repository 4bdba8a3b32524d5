"""Paper 000's three gaze models (sec. III.A, Fig. 5), on one ResNet18 encoder.

The encoder is torchvision's ResNet18 (``weights=None``: trained from scratch, nothing is
downloaded), its classifier removed. The bottleneck, 512-d, is the state the policy reads
(sec. II.B). ``bottleneck = "spatial"`` (the default) makes it a fully connected layer (and
ReLU) over the last stage's whole feature grid (512 x 4 x 4 at 112 px, 512 x 7 x 7 at
224 px); ``"pool"`` is ResNet18's global average pool. The paper does not say which; we take
the grid because the bottleneck must say *where* the organism is, and an average over the
grid throws the position away: a from-scratch network then has to recover it from padding
effects, which it learns slowly on our data. ``width`` scales the channels (64 is ResNet18;
8 gives a tiny net for tests, whose bottleneck is ``8 * width`` wide) and ``blocks`` the depth.

* **(a) ``map``** — a deconvolution decoder: 512 -> 256 x 4 x 4, four stride-2 transposed
  convolutions to 1 x 64 x 64 logits; the softmax over the 4096 cells is the predicted
  gaze map; loss KL(target || predicted), summed over cells, averaged over the batch.
  Predicted point: the centre of the arg-max cell (as the paper scores it).
* **(b) ``point``** — a linear layer to (u, v), sigmoid to 0..1; MSE loss (mean over the two
  coordinates and the batch). Its map, for drawing, is an isotropic Gaussian of fixed
  ``point_map_sigma`` (fraction of the image) at the point.
* **(c) ``mdn``** — a mixture density head, m = 4 (eq. 2-3): mixing weights by softmax,
  means by sigmoid (0..1), and one standard deviation per component (isotropic, as in
  Bishop's mixture density networks, which the paper follows) whose log is squashed
  smoothly into [ln 0.005, ln 1] image widths by a sigmoid (a hard clamp there has no
  gradient: a component pushed to the bound early, when every mean is far off, stays there and
  the loss stops moving); loss the negative log-likelihood (eq. 3) of the target point, averaged over
  the batch. Predicted point: **the mean of the most probable component** (not the
  mixture's mode, which has no closed form; with well-separated components they agree).
  Its map: the mixture's density on the 64 x 64 cell centres, normalised.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from services.gaze_encoder.data import MAP_SIZE
from shared.settings import config_from_dict

KINDS = {"a": "map", "b": "point", "c": "mdn"}
LOG_SIGMA_RANGE = (math.log(0.005), 0.0)   # sigma in [0.005, 1] image widths: keeps the NLL finite


@dataclass
class ModelConfig:
    kind: str = "a"                # a (map, KL) | b (point, MSE) | c (mixture density, NLL)
    width: int = 64                # ResNet channels of the first stage (64 = ResNet18)
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    image_size: int = 224
    mixtures: int = 4              # model (c)'s m
    point_map_sigma: float = 0.05  # model (b)'s drawn map
    bottleneck: str = "spatial"    # spatial (fc over the last feature grid) | pool (global average)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"model kind {self.kind!r} is not one of a (map), b (point), c (mixture)")
        self.blocks = tuple(int(b) for b in self.blocks)
        if len(self.blocks) != 4 or min(self.blocks) < 1:
            raise ValueError(f"blocks {self.blocks}: four stages of at least one block each")
        if self.bottleneck not in ("spatial", "pool"):
            raise ValueError(f"bottleneck {self.bottleneck!r} is not spatial or pool")
        if self.width < 4 or self.image_size < 32 or self.mixtures < 1:
            raise ValueError("width >= 4, image_size >= 32 and mixtures >= 1 are needed")

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        return config_from_dict(cls, data, "model")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        return d

    @property
    def feature_dim(self) -> int:
        return self.width * 8


def resnet_encoder(width: int = 64, blocks: tuple[int, ...] = (2, 2, 2, 2), bottleneck: str = "pool",
                   image_size: int = 224) -> nn.Module:
    """torchvision's ResNet (BasicBlock) without its classifier: image -> ``8 * width``
    features, the global average pool or (``spatial``) a linear layer and ReLU over the last
    stage's grid for ``image_size`` inputs."""
    from torchvision.models.resnet import BasicBlock, ResNet

    net = ResNet(BasicBlock, list(blocks))
    if width != 64:
        # torchvision fixes the stage widths at 64..512: rebuild the stages at ``width``
        net.inplanes = width
        net.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        net.bn1 = nn.BatchNorm2d(width)
        net.layer1 = net._make_layer(BasicBlock, width, blocks[0])
        net.layer2 = net._make_layer(BasicBlock, width * 2, blocks[1], stride=2)
        net.layer3 = net._make_layer(BasicBlock, width * 4, blocks[2], stride=2)
        net.layer4 = net._make_layer(BasicBlock, width * 8, blocks[3], stride=2)
    net.fc = nn.Identity()
    if bottleneck == "spatial":
        net.avgpool = nn.Identity()
        with torch.no_grad():
            net.eval()
            grid = net(torch.zeros(1, 3, image_size, image_size)).shape[1]
            net.train()
        net.fc = nn.Sequential(nn.Linear(grid, width * 8), nn.ReLU(inplace=True))
    return net


class MapDecoder(nn.Module):
    """Model (a)'s decoder: bottleneck -> 64 x 64 logits by transposed convolutions."""

    def __init__(self, features: int, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.fc = nn.Linear(features, channels * 4 * 4)
        layers: list[nn.Module] = []
        c = channels
        for _ in range(3):           # 4 -> 8 -> 16 -> 32
            layers += [nn.ConvTranspose2d(c, c // 2, 4, stride=2, padding=1), nn.BatchNorm2d(c // 2), nn.ReLU(True)]
            c //= 2
        layers.append(nn.ConvTranspose2d(c, 1, 4, stride=2, padding=1))   # 32 -> 64
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc(z)).view(-1, self.channels, 4, 4)
        return self.deconv(x).squeeze(1)


class GazeModel(nn.Module):
    """Encoder + the head of ``cfg.kind``. ``forward`` returns (bottleneck, head output)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = resnet_encoder(cfg.width, cfg.blocks, cfg.bottleneck, cfg.image_size)
        f = cfg.feature_dim
        if cfg.kind == "a":
            self.head = MapDecoder(f, cfg.width * 4)
        elif cfg.kind == "b":
            self.head = nn.Linear(f, 2)
        else:
            self.head = nn.Linear(f, cfg.mixtures * 4)   # logit, mean u, mean v, log sigma

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encoder(x)
        return z, self.head(z)

    # ------------------------------------------------------------------ heads' outputs
    def mixture(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Model (c): (log weights B x m, means B x m x 2 in 0..1, sigmas B x m)."""
        return mixture_params(out, self.cfg.mixtures)

    def loss(self, out: torch.Tensor, target_map: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
        kind = self.cfg.kind
        if kind == "a":
            return kl_loss(out, target_map)
        if kind == "b":
            return F.mse_loss(torch.sigmoid(out), point)
        return mdn_nll(*self.mixture(out), point)

    @torch.no_grad()
    def predict(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(points B x 2 in 0..1, maps B x 64 x 64 summing to 1) for every kind."""
        kind = self.cfg.kind
        if kind == "a":
            maps = torch.softmax(out.flatten(1), 1).view(-1, MAP_SIZE, MAP_SIZE)
            return map_argmax(maps), maps
        if kind == "b":
            points = torch.sigmoid(out)
            sigma = torch.full(points.shape[:1] + (1,), self.cfg.point_map_sigma, device=out.device)
            return points, render_mixture(torch.zeros_like(sigma), points[:, None, :], sigma)
        log_w, means, sigmas = self.mixture(out)
        best = log_w.argmax(1)
        points = means[torch.arange(len(best), device=out.device), best]
        return points, render_mixture(log_w, means, sigmas)


def kl_loss(logits: torch.Tensor, target_map: torch.Tensor) -> torch.Tensor:
    """KL(target || softmax(logits)) over the 64 x 64 cells (0 log 0 = 0), mean over the batch."""
    log_p = torch.log_softmax(logits.flatten(1), 1)
    return F.kl_div(log_p, target_map.flatten(1), reduction="batchmean")


def mixture_params(out: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    out = out.view(-1, m, 4)
    log_w = torch.log_softmax(out[..., 0], 1)
    means = torch.sigmoid(out[..., 1:3])
    lo, hi = LOG_SIGMA_RANGE
    sigmas = torch.exp(lo + (hi - lo) * torch.sigmoid(out[..., 3]))
    return log_w, means, sigmas


def mdn_nll(log_w: torch.Tensor, means: torch.Tensor, sigmas: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Eq. 3: -ln sum_i p(i) g_i(y), g_i an isotropic 2-D Gaussian; mean over the batch."""
    d2 = ((point[:, None, :] - means) ** 2).sum(-1)
    log_g = -d2 / (2 * sigmas ** 2) - 2 * torch.log(sigmas) - math.log(2 * math.pi)
    return -torch.logsumexp(log_w + log_g, 1).mean()


def cell_centres(device=None) -> torch.Tensor:
    """(64*64) x 2 (u, v) centres of the map's cells, row-major."""
    c = (torch.arange(MAP_SIZE, dtype=torch.float32, device=device) + 0.5) / MAP_SIZE
    v, u = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], 1)


def render_mixture(log_w: torch.Tensor, means: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """The mixture's density on the 64 x 64 cell centres, each map normalised to sum 1."""
    grid = cell_centres(means.device)                                      # C x 2
    d2 = ((grid[None, None] - means[:, :, None, :]) ** 2).sum(-1)          # B x m x C
    log_g = -d2 / (2 * sigmas[..., None] ** 2) - 2 * torch.log(sigmas[..., None])
    maps = torch.softmax(torch.logsumexp(log_w[..., None] + log_g, 1), 1)
    return maps.view(-1, MAP_SIZE, MAP_SIZE)


def map_argmax(maps: torch.Tensor) -> torch.Tensor:
    """(u, v) of the centre of each map's arg-max cell."""
    idx = maps.flatten(1).argmax(1)
    rows, cols = idx // MAP_SIZE, idx % MAP_SIZE
    return torch.stack([(cols.float() + 0.5) / MAP_SIZE, (rows.float() + 0.5) / MAP_SIZE], 1)


def build_model(cfg: ModelConfig) -> GazeModel:
    return GazeModel(cfg)
