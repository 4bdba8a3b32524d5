"""The detector models, one code base selected by :class:`ModelConfig.arch`:

* ``centernet``   — the real-time single-shot model, the CPU default (:mod:`.centernet`);
* ``rfcn``        — R-FCN as in paper 002 (plain anchors, no deformable parts) (:mod:`.rfcn`);
* ``rfcn_improved`` — the paper's improved R-FCN: 12 anchors 64^2..512^2, deformable
  convolution in the last stage, deformable PS-RoI pooling;
* ``frcnn_mnv3``  — torchvision's Faster R-CNN MobileNetV3-Large-FPN, the benchmark's
  reference point (trained from scratch on the same data).

Every model takes a batch of normalised images [B, 3, H, W] (H, W multiples of
32) and, in training, a list of targets ``{"boxes": [N, 4] input pixels,
"labels": [N] 0-based}``, returning a dict of losses; in inference a list of
``{"boxes", "scores", "labels"}`` in input pixels with 0-based labels.

This module imports torch: only the detector's processes import it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from shared.settings import config_from_dict

ARCHS = ("centernet", "rfcn", "rfcn_improved", "frcnn_mnv3")
# ImageNet statistics: a common, documented normalisation (no pretrained weights are used).
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


@dataclass
class ModelConfig:
    arch: str = "centernet"
    classes: list[str] = field(default_factory=lambda: ["sea_cucumber", "sea_urchin", "scallop"])
    input_scale: float = 0.5           # frames are scaled by this before the network (640x480 -> 320x240)
    backbone: str = "resnet18"         # R-FCN only
    widths: list[int] = field(default_factory=lambda: [24, 48, 96, 160])   # CenterNet only
    blocks: list[int] = field(default_factory=lambda: [1, 1, 1])           # CenterNet residual blocks per stage
    head_channels: int = 64
    box_head_channels: int = 0         # CenterNet: a 3x3 box branch of this width (0: the 1x1 heads alone)
    head_stride: int = 4               # CenterNet: output stride of the heads, 4 or 2 (small objects)
    score_threshold: float = 0.05
    max_detections: int = 100
    anchor_sizes: list[int] | None = None   # R-FCN: None = the arch's (128..512 plain, 64..512 improved)
    deformable_conv: bool | None = None     # R-FCN: None = the arch's default
    deformable_psroi: bool | None = None

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        cfg = config_from_dict(cls, data, "model")
        if cfg.arch not in ARCHS:
            raise ValueError(f"unknown arch {cfg.arch!r}; choose one of {ARCHS}")
        if not cfg.classes:
            raise ValueError("the class list is empty")
        return cfg

    def to_dict(self) -> dict:
        return asdict(self)


class FasterRCNNMobileNet(nn.Module):
    """torchvision's Faster R-CNN MobileNetV3-Large-FPN behind the common interface."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_fpn

        # Our images arrive normalised and already scaled: the internal transform
        # must neither normalise again nor resize (min/max size generous, mean 0 / std 1).
        self.net = fasterrcnn_mobilenet_v3_large_fpn(
            weights=None, weights_backbone=None, num_classes=len(cfg.classes) + 1,
            min_size=64, max_size=8192, image_mean=[0.0, 0.0, 0.0], image_std=[1.0, 1.0, 1.0],
            box_score_thresh=cfg.score_threshold, box_detections_per_img=cfg.max_detections,
            # RoI budget of a mobile detector (torchvision's own 320 px MobileNet variant keeps
            # 150 test proposals) and the RoI sampling of our R-FCN (128 per image): with the
            # defaults (2000 proposals, 512 sampled RoIs through a 12544x1024 FC layer) one
            # training step of 8 crops takes ~7 s on a CPU core and the reference never trains
            rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=300,
            rpn_pre_nms_top_n_test=500, rpn_post_nms_top_n_test=150, box_batch_size_per_image=128)
        self.net.transform.resize = lambda image, target=None: (image, target)  # type: ignore[method-assign]

    def forward(self, images: torch.Tensor, targets: list[dict] | None = None):
        if targets is not None:
            t = [{"boxes": x["boxes"].to(images.device).float(), "labels": x["labels"].to(images.device) + 1}
                 for x in targets]
            return self.net(list(images), t)
        out = self.net(list(images))
        return [{"boxes": o["boxes"], "scores": o["scores"], "labels": o["labels"] - 1} for o in out]


def build_model(cfg: ModelConfig) -> nn.Module:
    n = len(cfg.classes)
    if cfg.arch == "centernet":
        from services.detector.models.centernet import CenterNet

        return CenterNet(n, tuple(cfg.widths), cfg.head_channels, cfg.score_threshold, cfg.max_detections,
                         tuple(cfg.blocks), cfg.box_head_channels, cfg.head_stride)
    if cfg.arch in ("rfcn", "rfcn_improved"):
        from services.detector.models.rfcn import IMPROVED_ANCHORS, PLAIN_ANCHORS, RFCN

        improved = cfg.arch == "rfcn_improved"
        anchors = cfg.anchor_sizes or (IMPROVED_ANCHORS if improved else PLAIN_ANCHORS)
        return RFCN(n, cfg.backbone, tuple(anchors),
                    deformable_conv=improved if cfg.deformable_conv is None else cfg.deformable_conv,
                    deformable_psroi=improved if cfg.deformable_psroi is None else cfg.deformable_psroi,
                    head_channels=max(cfg.head_channels, 64), input_scale=cfg.input_scale,
                    score_threshold=cfg.score_threshold, max_detections=cfg.max_detections)
    if cfg.arch == "frcnn_mnv3":
        return FasterRCNNMobileNet(cfg)
    raise ValueError(f"unknown arch {cfg.arch!r}")
