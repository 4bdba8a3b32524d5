"""R-FCN (Dai et al. 2016) and the improved R-FCN of paper 002, sec. III.

Architecture (paper 002 Fig. 6):

* a ResNet backbone (18, 50 or 101; trained from scratch here: no pretrained
  weights can be downloaded). As in R-FCN the last stage keeps stride 16 (its
  stride is removed and its 3x3 convolutions dilated by 2);
* an RPN (Fig. 8) on the stride-16 features of stage 4 (torchvision's
  ``AnchorGenerator``, ``RPNHead`` and ``RegionProposalNetwork``). Plain R-FCN
  has 9 anchors (scales 128^2, 256^2, 512^2 x ratios 1:1, 1:2, 2:1); the
  improved one 12 (scales 64^2 .. 512^2, sec. III.B.1);
* k x k = 3 x 3 position-sensitive score maps, k^2 (C+1) channels for the
  classes and 4 k^2 for class-agnostic box regression, a 1x1 convolution on
  the stage-5 features reduced to ``head_channels``;
* position-sensitive RoI pooling (``torchvision.ops.ps_roi_align``) and voting
  by averaging the k^2 bins, giving C+1 scores and 4 box deltas per RoI;
* loss eq. (1): ``L = L_cls + lambda [c* > 0] L_reg`` with cross-entropy and
  smooth-L1 (lambda = 1), on 128 RoIs per image of which up to 25 % foreground.

The improvements of sec. III.B.2:

* deformable convolution (eq. 2-4, Fig. 9a): the last three 3x3 convolutions of
  the last backbone stage (as Dai et al. 2017) are :class:`DeformableConv` — a plain convolution predicts
  2|R| = 18 offset channels (x and y for each of the 9 grid points p_n of R in
  eq. 2), and ``torchvision.ops.DeformConv2d`` samples the input at
  ``p0 + p_n + dp_n`` (eq. 4). The offset convolution starts at zero, so the
  untrained layer is exactly eq. 3;
* deformable position-sensitive RoI pooling (Fig. 9b): a 1x1 convolution makes
  2 k^2 (C+1) offset channels; plain PS-RoI pooling of them gives, for each RoI,
  bin and class, a normalised offset (dx, dy); each bin of the score maps is
  then pooled at its position shifted by ``gamma * (dx * w_roi, dy * h_roi)``
  with gamma = 0.1 (Dai et al. 2017). The box branch gets its own 2 k^2
  offset channels (class-agnostic like its boxes).

Anchor sizes are given in the original frame's pixels (the paper's numbers);
the model runs on frames scaled by ``input_scale``, so the anchors it generates
are scaled by the same factor and cover the same objects.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.models.detection import _utils as det_utils
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.rpn import AnchorGenerator, RegionProposalNetwork, RPNHead
from torchvision.ops import DeformConv2d, batched_nms, box_iou, ps_roi_align

PLAIN_ANCHORS = (128, 256, 512)
IMPROVED_ANCHORS = (64, 128, 256, 512)
ASPECT_RATIOS = (0.5, 1.0, 2.0)


class DeformableConv(nn.Module):
    """Deformable 3x3 convolution (paper 002 eq. 4): offsets from a plain conv, zero at start."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        kh, kw = conv.kernel_size
        self.offset = nn.Conv2d(conv.in_channels, 2 * kh * kw, conv.kernel_size, conv.stride, conv.padding,
                                conv.dilation, bias=True)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)
        self.conv = DeformConv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                                 conv.padding, conv.dilation, bias=conv.bias is not None)
        with torch.no_grad():
            self.conv.weight.copy_(conv.weight)
            if conv.bias is not None:
                self.conv.bias.copy_(conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x, self.offset(x))


def build_resnet_trunk(name: str, deformable: bool) -> tuple[nn.Module, nn.Module, int, int]:
    """(stem..stage4, stage5, channels of stage 4, channels of stage 5); stage 5 at stride 16."""
    factory = {"resnet18": torchvision.models.resnet18, "resnet34": torchvision.models.resnet34,
               "resnet50": torchvision.models.resnet50, "resnet101": torchvision.models.resnet101}
    if name not in factory:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(factory)}")
    bottleneck = name in ("resnet50", "resnet101")
    if bottleneck:
        net = factory[name](weights=None, replace_stride_with_dilation=[False, False, True])
    else:
        net = factory[name](weights=None)
        # BasicBlock refuses dilation > 1 at construction: remove the stride and dilate by hand.
        block0 = net.layer4[0]
        block0.conv1.stride = (1, 1)
        block0.downsample[0].stride = (1, 1)
        for i, block in enumerate(net.layer4):
            for conv in ((block.conv2,) if i == 0 else (block.conv1, block.conv2)):
                conv.dilation, conv.padding = (2, 2), (2, 2)
    if deformable:
        # The last three 3x3 convolutions of the last stage, as Dai et al. (2017) do for
        # ResNet-101 (res5a-c); in ResNet-18/34 these are block0.conv2, block1.conv1, block1.conv2.
        convs = [(b, "conv2") for b in net.layer4] if bottleneck else \
            [(b, a) for b in net.layer4 for a in ("conv1", "conv2")]
        for block, attr in convs[-3:]:
            setattr(block, attr, DeformableConv(getattr(block, attr)))
    trunk = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3)
    c4 = 1024 if bottleneck else 256
    c5 = 2048 if bottleneck else 512
    return trunk, net.layer4, c4, c5


def deformable_ps_roi_pool(score_maps: torch.Tensor, rois: torch.Tensor, offsets: torch.Tensor, k: int,
                           spatial_scale: float, sampling_ratio: int = 2, gamma: float = 0.1) -> torch.Tensor:
    """Deformable position-sensitive RoI pooling (paper 002 Fig. 9b).

    ``score_maps`` [B, k*k*C, H, W] in ``ps_roi_align``'s channel layout (channel
    ``(c*k + i)*k + j`` is class c's map for bin row i, column j); ``rois`` [R, 5]
    (batch index, x1, y1, x2, y2 in input pixels); ``offsets`` [R, 2C, k, k] (or [R, 2, k, k],
    shared by all C outputs), the normalised (dx, dy) of each bin and class
    (channel 2c is dx, 2c+1 dy).
    Returns [R, C, k, k]. Each bin averages ``sampling_ratio^2`` bilinear samples at
    the same positions as ``ps_roi_align`` (which it equals when the offsets are 0),
    shifted by ``gamma * (dx * roi_width, dy * roi_height)``.
    """
    b, ch, h, w = score_maps.shape
    c = ch // (k * k)
    r = rois.shape[0]
    out = score_maps.new_zeros(r, c, k, k)
    if r == 0:
        return out
    s = sampling_ratio
    x1 = rois[:, 1] * spatial_scale - 0.5
    y1 = rois[:, 2] * spatial_scale - 0.5
    roi_w = (rois[:, 3] * spatial_scale - 0.5 - x1).clamp(min=0.1)
    roi_h = (rois[:, 4] * spatial_scale - 0.5 - y1).clamp(min=0.1)
    bin_w, bin_h = roi_w / k, roi_h / k
    grid = (torch.arange(s, device=rois.device, dtype=score_maps.dtype) + 0.5) / s          # [S]
    bins = torch.arange(k, device=rois.device, dtype=score_maps.dtype)                       # [k]
    # sample x of (roi, bin column j, sample sx): x1 + (j + grid) * bin_w  -> [R, k, S]
    sx = x1[:, None, None] + (bins[None, :, None] + grid[None, None, :]) * bin_w[:, None, None]
    sy = y1[:, None, None] + (bins[None, :, None] + grid[None, None, :]) * bin_h[:, None, None]
    # one (dx, dy) per class, or one pair shared by all outputs (the class-agnostic box branch)
    off = offsets.view(r, -1, 2, k, k).expand(r, c, 2, k, k)
    dx = gamma * off[:, :, 0] * roi_w[:, None, None, None]                                  # [R, C, k(i), k(j)]
    dy = gamma * off[:, :, 1] * roi_h[:, None, None, None]
    # positions [R, C, i, j, S(y), S(x)]
    px = sx[:, None, None, :, None, :] + dx[..., None, None]
    py = sy[:, None, :, None, :, None] + dy[..., None, None]
    px, py = torch.broadcast_tensors(px, py)
    # torchvision's bilinear rule: a sample beyond one pixel outside the map is 0, else clamped.
    valid = ((px >= -1) & (px <= w) & (py >= -1) & (py <= h)).to(score_maps.dtype)
    gx = px.clamp(0, w - 1) / max(w - 1, 1) * 2 - 1
    gy = py.clamp(0, h - 1) / max(h - 1, 1) * 2 - 1
    batch_index = rois[:, 0].long()
    for bi in torch.unique(batch_index).tolist():
        sel = (batch_index == bi).nonzero(as_tuple=True)[0]
        n = sel.numel()
        # one single-channel "image" per (class, i, j): sample all RoIs' points of that bin at once
        maps = score_maps[bi].view(c * k * k, 1, h, w)
        g = torch.stack([gx[sel], gy[sel]], -1)                                   # [n, C, k, k, S, S, 2]
        g = g.permute(1, 2, 3, 0, 4, 5, 6).reshape(c * k * k, n, s * s, 2)
        sampled = F.grid_sample(maps, g, mode="bilinear", padding_mode="border", align_corners=True)
        v = valid[sel].permute(1, 2, 3, 0, 4, 5).reshape(c * k * k, 1, n, s * s)
        pooled = (sampled * v).mean(-1).view(c, k, k, n).permute(3, 0, 1, 2)
        out[sel] = pooled
    return out


class PSRoIHead(nn.Module):
    """k x k position-sensitive score maps, (deformable) PS-RoI pooling and voting."""

    def __init__(self, in_channels: int, num_classes: int, k: int, deformable: bool, spatial_scale: float) -> None:
        super().__init__()
        self.k, self.num_classes, self.deformable, self.spatial_scale = k, num_classes, deformable, spatial_scale
        self.cls_maps = nn.Conv2d(in_channels, k * k * (num_classes + 1), 1)
        self.box_maps = nn.Conv2d(in_channels, k * k * 4, 1)
        nn.init.normal_(self.cls_maps.weight, std=0.01)
        nn.init.zeros_(self.cls_maps.bias)
        nn.init.normal_(self.box_maps.weight, std=0.001)
        nn.init.zeros_(self.box_maps.bias)
        if deformable:
            self.cls_offsets = nn.Conv2d(in_channels, k * k * 2 * (num_classes + 1), 1)
            self.box_offsets = nn.Conv2d(in_channels, k * k * 2, 1)
            for conv in (self.cls_offsets, self.box_offsets):
                nn.init.zeros_(conv.weight)
                nn.init.zeros_(conv.bias)

    def _pool(self, maps: torch.Tensor, rois: torch.Tensor, offset_conv: nn.Module | None,
              feat: torch.Tensor) -> torch.Tensor:
        if offset_conv is None:
            return ps_roi_align(maps, rois, self.k, self.spatial_scale, sampling_ratio=2)
        offsets = ps_roi_align(offset_conv(feat), rois, self.k, self.spatial_scale, sampling_ratio=2)
        return deformable_ps_roi_pool(maps, rois, offsets, self.k, self.spatial_scale, sampling_ratio=2)

    def forward(self, feat: torch.Tensor, rois: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cls = self._pool(self.cls_maps(feat), rois, self.cls_offsets if self.deformable else None, feat)
        box = self._pool(self.box_maps(feat), rois, self.box_offsets if self.deformable else None, feat)
        return cls.mean((2, 3)), box.mean((2, 3))      # voting: average of the k^2 bins


class RFCN(nn.Module):
    def __init__(self, num_classes: int, backbone: str = "resnet18", anchor_sizes=PLAIN_ANCHORS,
                 aspect_ratios=ASPECT_RATIOS, deformable_conv: bool = False, deformable_psroi: bool = False,
                 k: int = 3, head_channels: int = 256, input_scale: float = 0.5,
                 rois_per_image: int = 128, fg_fraction: float = 0.25, score_threshold: float = 0.05,
                 max_detections: int = 100, test_rois: int = 300) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.score_threshold, self.max_detections = score_threshold, max_detections
        self.trunk, self.stage5, c4, c5 = build_resnet_trunk(backbone, deformable_conv)
        self.reduce = nn.Sequential(nn.Conv2d(c5, head_channels, 1), nn.ReLU(inplace=True))
        sizes = tuple(max(8, int(round(s * input_scale))) for s in anchor_sizes)
        self.anchor_generator = AnchorGenerator(sizes=(sizes,), aspect_ratios=(tuple(aspect_ratios),))
        rpn_head = RPNHead(c4, self.anchor_generator.num_anchors_per_location()[0])
        self.rpn = RegionProposalNetwork(
            self.anchor_generator, rpn_head, fg_iou_thresh=0.7, bg_iou_thresh=0.3, batch_size_per_image=256,
            positive_fraction=0.5, pre_nms_top_n=dict(training=2000, testing=1000),
            post_nms_top_n=dict(training=600, testing=test_rois), nms_thresh=0.7)
        self.head = PSRoIHead(head_channels, num_classes, k, deformable_psroi, 1.0 / 16)
        self.box_coder = det_utils.BoxCoder((10.0, 10.0, 5.0, 5.0))
        self.matcher = det_utils.Matcher(0.5, 0.5, allow_low_quality_matches=False)
        self.sampler = det_utils.BalancedPositiveNegativeSampler(rois_per_image, fg_fraction)

    def forward(self, images: torch.Tensor, targets: list[dict] | None = None):
        c4 = self.trunk(images)
        feat = self.reduce(self.stage5(c4))
        sizes = [tuple(images.shape[-2:])] * images.shape[0]
        image_list = ImageList(images, sizes)
        rpn_targets = None
        if targets is not None:
            # torchvision's RPN expects 1-based labels and boxes on the input scale
            rpn_targets = [{"boxes": t["boxes"].to(images.device).float(), "labels": t["labels"].to(images.device) + 1}
                           for t in targets]
        proposals, rpn_losses = self.rpn(image_list, OrderedDict([("0", c4)]), rpn_targets)
        if targets is not None:
            rois, labels, reg_targets = self._sample_rois(proposals, rpn_targets)
            cls_logits, deltas = self.head(feat, rois)
            loss_cls = F.cross_entropy(cls_logits, labels)
            fg = labels > 0
            loss_box = (F.smooth_l1_loss(deltas[fg], reg_targets[fg], beta=1 / 9, reduction="sum")
                        / max(1, labels.numel()))
            return {"rpn_objectness": rpn_losses["loss_objectness"], "rpn_box": rpn_losses["loss_rpn_box_reg"],
                    "cls": loss_cls, "box": loss_box}
        rois = torch.cat([torch.cat([torch.full((len(p), 1), i, dtype=p.dtype, device=p.device), p], 1)
                          for i, p in enumerate(proposals)])
        cls_logits, deltas = self.head(feat, rois)
        return self._postprocess(rois, cls_logits, deltas, sizes[0], len(proposals))

    @torch.no_grad()
    def _sample_rois(self, proposals: list[torch.Tensor], targets: list[dict]):
        all_rois, all_labels, all_targets = [], [], []
        for i, (props, t) in enumerate(zip(proposals, targets)):
            gt_boxes, gt_labels = t["boxes"], t["labels"]
            props = torch.cat([props, gt_boxes]) if len(gt_boxes) else props
            if len(gt_boxes):
                matched = self.matcher(box_iou(gt_boxes, props))
                idx = matched.clamp(min=0)
                labels = gt_labels[idx].clone()
                labels[matched < 0] = 0
                matched_boxes = gt_boxes[idx]
            else:
                labels = torch.zeros(len(props), dtype=torch.int64, device=props.device)
                matched_boxes = torch.zeros_like(props)
            pos, neg = self.sampler([labels])
            keep = torch.where(pos[0] | neg[0])[0]
            props, labels, matched_boxes = props[keep], labels[keep], matched_boxes[keep]
            all_rois.append(torch.cat([torch.full((len(props), 1), i, dtype=props.dtype, device=props.device),
                                       props], 1))
            all_labels.append(labels)
            all_targets.append(self.box_coder.encode_single(matched_boxes, props))
        return torch.cat(all_rois), torch.cat(all_labels), torch.cat(all_targets)

    def _postprocess(self, rois, cls_logits, deltas, size, batch) -> list[dict[str, torch.Tensor]]:
        h, w = size
        boxes = self.box_coder.decode_single(deltas, rois[:, 1:])
        boxes[:, 0::2] = boxes[:, 0::2].clamp(0, w)
        boxes[:, 1::2] = boxes[:, 1::2].clamp(0, h)
        probs = F.softmax(cls_logits.float(), -1)[:, 1:]
        out = []
        for i in range(batch):
            sel = rois[:, 0] == i
            b, p = boxes[sel], probs[sel]
            n, c = p.shape
            labels = torch.arange(c, device=p.device).repeat(n)
            b = b.repeat_interleave(c, 0)
            s = p.reshape(-1)
            keep = s >= self.score_threshold
            b, s, labels = b[keep], s[keep], labels[keep]
            wide = (b[:, 2] - b[:, 0] >= 1) & (b[:, 3] - b[:, 1] >= 1)
            b, s, labels = b[wide], s[wide], labels[wide]
            keep = batched_nms(b, s, labels, 0.3)[: self.max_detections]
            out.append({"boxes": b[keep], "scores": s[keep], "labels": labels[keep]})
        return out
