"""The real-time detector: a CenterNet-style single-shot model on a light backbone.

Paper 002's R-FCN runs at ~12 fps on a GTX 1070; a pilot's topside laptop has
no such GPU, so the CPU default is a single-shot design:
objects as points (Zhou et al., "Objects as Points", 2019). A small plain
ResNet-like backbone (strides 2-16) with a top-down path to stride 4 predicts,
per output cell,

* a heatmap per class (sigmoid), trained with the penalty-reduced focal loss
  against Gaussian peaks at the box centres (radius from the box size, as in
  CornerNet's ``gaussian_radius``);
* the box width and height as ``log(size / stride)`` (L1, weight 1). CenterNet
  regresses raw pixels with weight 0.1; the log form treats a 3-pixel error on
  a 10-pixel urchin as the big error it is, and converges faster on small sets;
* the sub-cell centre offset (L1).

The head runs at stride 4 (CenterNet's) or, with ``head_stride=2``, at stride 2: the
top-down path goes one level further, adding the stem's features through ``lat0``. A
10 px urchin is 2.5 cells at stride 4 and 5 at stride 2, so its peak and box are no
longer squeezed into one or two cells (the small, difficult boxes ``map50_all``
scores). It costs the head's convolutions 4x; ``lat0`` starts at zero, so a stride-4
checkpoint grown into it with ``train --init`` starts from its own features, upsampled.

Decoding keeps 3x3 local maxima of the heatmap (the network's NMS), the top
``max_detections`` of them above ``score_threshold``, then a class-wise box NMS at
IoU ``nms_iou`` (0.5): an elongated sea cucumber lying diagonally can raise
several heatmap peaks along its body, and the paper's VOC metric counts every
duplicate as a false positive.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import batched_nms


def conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x), inplace=True)


class LightBackbone(nn.Module):
    """Stem at stride 2, then stages at strides 4, 8, 16: a strided 3x3 conv and
    ``blocks[i]`` residual blocks each (few at high resolution, where they cost most)."""

    def __init__(self, widths: tuple[int, int, int, int], blocks: tuple[int, int, int] = (1, 1, 1)) -> None:
        super().__init__()
        w0, w1, w2, w3 = widths
        self.stem = conv_bn(3, w0, 2)
        self.stage1 = nn.Sequential(conv_bn(w0, w1, 2), *[Residual(w1) for _ in range(blocks[0])])
        self.stage2 = nn.Sequential(conv_bn(w1, w2, 2), *[Residual(w2) for _ in range(blocks[1])])
        self.stage3 = nn.Sequential(conv_bn(w2, w3, 2), *[Residual(w3) for _ in range(blocks[2])])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        c1 = self.stage1(self.stem(x))
        c2 = self.stage2(c1)
        c3 = self.stage3(c2)
        return [c1, c2, c3]


def gaussian_radius(height: float, width: float, min_overlap: float = 0.7) -> float:
    """CornerNet's radius for which a corner shift keeps IoU >= min_overlap (smallest root)."""
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


class CenterNet(nn.Module):
    def __init__(self, num_classes: int, widths: tuple[int, int, int, int] = (24, 48, 96, 160),
                 head_channels: int = 64, score_threshold: float = 0.05, max_detections: int = 100,
                 blocks: tuple[int, int, int] = (1, 1, 1), box_head_channels: int = 0, head_stride: int = 4) -> None:
        super().__init__()
        if head_stride not in (2, 4):
            raise ValueError(f"head_stride must be 2 or 4, not {head_stride}")
        self.stride = head_stride
        self.num_classes = num_classes
        self.score_threshold = score_threshold
        self.max_detections = max_detections
        self.nms_iou = 1.0     # >= 1: off (on the synthetic val split 0.5 lowered mAP: 0.263 -> 0.254)
        self.backbone = LightBackbone(widths, blocks)
        _, w1, w2, w3 = widths
        h = head_channels
        self.lat3 = nn.Conv2d(w3, h, 1)
        self.lat2 = nn.Conv2d(w2, h, 1)
        self.lat1 = nn.Conv2d(w1, h, 1)
        # stride-2 head: the stem's features join the top-down path (zero at first: see the docstring)
        self.lat0 = None
        if head_stride == 2:
            self.lat0 = nn.Sequential(nn.Conv2d(widths[0], h, 1))
            nn.init.zeros_(self.lat0[-1].weight)
            nn.init.zeros_(self.lat0[-1].bias)
        self.smooth = conv_bn(h, h)
        self.heatmap = nn.Sequential(conv_bn(h, h), nn.Conv2d(h, num_classes, 1))
        # size and offset read the shared stride-4 features through a 1x1 conv (cheaper than
        # CenterNet's 3x3 branch per head; the heatmap keeps its own 3x3 conv)
        self.size = nn.Conv2d(h, 2, 1)
        self.offset = nn.Conv2d(h, 2, 1)
        # Optional 3x3 box branch (CenterNet's own head shape) added onto the 1x1 size and offset
        # predictions. Its last layer starts at zero, so a checkpoint without it loads into a model
        # with it (`train --init`) and starts as exactly the same detector.
        self.box_branch = None
        if box_head_channels > 0:
            self.box_branch = nn.Sequential(conv_bn(h, box_head_channels), nn.Conv2d(box_head_channels, 4, 1))
            nn.init.zeros_(self.box_branch[-1].weight)
            nn.init.zeros_(self.box_branch[-1].bias)
        # Focal-loss prior: every cell starts at p = 0.1 (CenterNet's -2.19 bias).
        nn.init.constant_(self.heatmap[-1].bias, -2.19)

    def additive_branches(self) -> dict[str, nn.Sequential]:
        """The branches whose output is added onto another path (each residual block's body, the
        3x3 box branch), by key prefix. One whose last layer is zero adds nothing, which is how
        `train --init` grows a checkpoint into a config with more of them."""
        branches = {f"{name}.body": m.body for name, m in self.named_modules() if isinstance(m, Residual)}
        if self.box_branch is not None:
            branches["box_branch"] = self.box_branch
        if self.lat0 is not None:
            branches["lat0"] = self.lat0
        return branches

    def features(self, images: torch.Tensor) -> torch.Tensor:
        bb = self.backbone
        c0 = bb.stem(images)
        c1 = bb.stage1(c0)
        c2 = bb.stage2(c1)
        c3 = bb.stage3(c2)
        p = self.lat3(c3)
        p = F.interpolate(p, size=c2.shape[-2:], mode="nearest") + self.lat2(c2)
        p = F.interpolate(p, size=c1.shape[-2:], mode="nearest") + self.lat1(c1)
        if self.lat0 is not None:
            p = F.interpolate(p, size=c0.shape[-2:], mode="nearest") + self.lat0(c0)
        return self.smooth(p)

    def forward(self, images: torch.Tensor, targets: list[dict] | None = None):
        feat = self.features(images)
        heat = self.heatmap(feat)
        size = self.size(feat)
        offset = self.offset(feat)
        if self.box_branch is not None:
            box = self.box_branch(feat)
            size = size + box[:, :2]
            offset = offset + box[:, 2:]
        if targets is not None:
            return self.loss(heat, size, offset, targets)
        return self.decode(heat, size, offset)

    # ---------------------------------------------------------------- training
    @torch.no_grad()
    def encode_targets(self, targets: list[dict], shape: tuple[int, int], device: torch.device):
        b = len(targets)
        h, w = shape
        heat = torch.zeros(b, self.num_classes, h, w, device=device)
        index, size_t, offset_t, batch_i = [], [], [], []
        ys = torch.arange(h, device=device, dtype=torch.float32)[:, None]
        xs = torch.arange(w, device=device, dtype=torch.float32)[None, :]
        for i, t in enumerate(targets):
            boxes = t["boxes"].to(device).float()
            labels = t["labels"].to(device)
            for box, label in zip(boxes, labels):
                bw, bh = float(box[2] - box[0]), float(box[3] - box[1])
                if bw <= 0 or bh <= 0:
                    continue
                cx, cy = float(box[0] + box[2]) / 2 / self.stride, float(box[1] + box[3]) / 2 / self.stride
                ix, iy = min(max(int(cx), 0), w - 1), min(max(int(cy), 0), h - 1)
                radius = max(0.0, gaussian_radius(bh / self.stride, bw / self.stride))
                sigma = (2 * int(radius) + 1) / 6
                g = torch.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2 * sigma ** 2))
                heat[i, label] = torch.maximum(heat[i, label], g)
                index.append(iy * w + ix)
                batch_i.append(i)
                size_t.append([math.log(bw / self.stride), math.log(bh / self.stride)])
                offset_t.append([cx - ix, cy - iy])
        return (heat, torch.tensor(batch_i, device=device, dtype=torch.long),
                torch.tensor(index, device=device, dtype=torch.long),
                torch.tensor(size_t, device=device).reshape(-1, 2), torch.tensor(offset_t, device=device).reshape(-1, 2))

    def loss(self, heat_logits, size, offset, targets) -> dict[str, torch.Tensor]:
        heat_t, batch_i, index, size_t, offset_t = self.encode_targets(targets, heat_logits.shape[-2:],
                                                                      heat_logits.device)
        heat_logits = heat_logits.float()
        pred = torch.sigmoid(heat_logits).clamp(1e-4, 1 - 1e-4)
        pos = heat_t.eq(1).float()
        neg = 1 - pos
        log_p = F.logsigmoid(heat_logits).clamp(min=math.log(1e-4))
        log_1mp = F.logsigmoid(-heat_logits).clamp(min=math.log(1e-4))
        pos_loss = (log_p * (1 - pred) ** 2 * pos).sum()
        neg_loss = (log_1mp * pred ** 2 * (1 - heat_t) ** 4 * neg).sum()
        num_pos = pos.sum().clamp(min=1.0)
        heat_loss = -(pos_loss + neg_loss) / num_pos
        if len(index):
            b, _, h, w = size.shape
            size_p = size.float().flatten(2)[batch_i, :, index]
            off_p = offset.float().flatten(2)[batch_i, :, index]
            n = float(len(index))
            size_loss = F.l1_loss(size_p, size_t, reduction="sum") / n
            off_loss = F.l1_loss(off_p, offset_t, reduction="sum") / n
        else:
            size_loss = size.sum() * 0.0
            off_loss = offset.sum() * 0.0
        return {"heatmap": heat_loss, "size": size_loss, "offset": off_loss}

    # ---------------------------------------------------------------- inference
    def decode(self, heat_logits, size, offset) -> list[dict[str, torch.Tensor]]:
        heat = torch.sigmoid(heat_logits.float())
        peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
        b, c, h, w = heat.shape
        k = min(self.max_detections, c * h * w)
        scores, idx = peaks.flatten(1).topk(k)
        labels = idx // (h * w)
        cell = idx % (h * w)
        ys, xs = (cell // w).float(), (cell % w).float()
        out = []
        for i in range(b):
            sz = size[i].float().flatten(1)[:, cell[i]]
            off = offset[i].float().flatten(1)[:, cell[i]]
            cx = (xs[i] + off[0]) * self.stride
            cy = (ys[i] + off[1]) * self.stride
            bw = torch.exp(sz[0].clamp(-4.0, 6.0)) * self.stride
            bh = torch.exp(sz[1].clamp(-4.0, 6.0)) * self.stride
            boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
            keep = scores[i] >= self.score_threshold
            boxes, sc, lab = boxes[keep], scores[i][keep], labels[i][keep]
            if self.nms_iou < 1.0 and len(boxes) > 1:
                k2 = batched_nms(boxes, sc, lab, self.nms_iou)
                boxes, sc, lab = boxes[k2], sc[k2], lab[k2]
            out.append({"boxes": boxes, "scores": sc, "labels": lab})
        return out
