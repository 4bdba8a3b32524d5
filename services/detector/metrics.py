"""Evaluation as in paper 002: VOC average precision per class at IoU 0.5 and 0.7,
mAP for small / medium / large objects (Table 2), and the URPC counting error (eq. 24).

AP is the PASCAL VOC 2010+ definition the paper cites (Everingham et al. 2010):
detections of a class are sorted by score; each is matched greedily to the
unmatched ground-truth box of highest IoU in its image; IoU >= threshold is a
true positive, anything else a false positive; a match to a ``difficult`` box is
neither. AP is the area under the precision-recall curve after making precision
monotonically decreasing (all-point interpolation).

Object sizes (Table 2): "small: area < 28^2 pixel, medium: 28^2 < area < 49^2,
large: 49^2 < area". The paper leaves the edges open; we use half-open bins
``small = [0, 784)``, ``medium = [784, 2401)``, ``large = [2401, inf)`` with area the
box's width x height in the original image's pixels. For a size bin, ground
truth outside the bin is ignored (like a difficult box), and an unmatched
detection whose own area is outside the bin is ignored too (the COCO rule for
area ranges): a detector is not punished in the "small" table for its correct
large boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

SIZE_BINS: dict[str, tuple[float, float]] = {
    "small": (0.0, 28.0 ** 2),
    "medium": (28.0 ** 2, 49.0 ** 2),
    "large": (49.0 ** 2, float("inf")),
}


def box_area(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix [len(a), len(b)] of 0-based end-exclusive pixel boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the interpolated precision-recall curve (VOC 2010+, all points)."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


@dataclass
class ImageGT:
    boxes: np.ndarray
    labels: np.ndarray
    difficult: np.ndarray | None = None


@dataclass
class ImageDet:
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray


@dataclass
class ClassResult:
    ap: float
    n_gt: int
    n_det: int
    recall: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    precision: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


def average_precision(gts: Sequence[ImageGT], dets: Sequence[ImageDet], label: int, iou_threshold: float,
                      area_range: tuple[float, float] | None = None) -> ClassResult:
    """AP of one class over a set of images (see the module docstring for the rules)."""
    if len(gts) != len(dets):
        raise ValueError(f"{len(gts)} ground-truth images but {len(dets)} detection images")
    gt_boxes, gt_ignore, matched = [], [], []
    n_gt = 0
    for gt in gts:
        sel = np.asarray(gt.labels) == label
        boxes = np.asarray(gt.boxes, np.float64).reshape(-1, 4)[sel]
        ignore = (np.zeros(len(boxes), bool) if gt.difficult is None
                  else np.asarray(gt.difficult, bool)[sel].copy())
        if area_range is not None:
            area = box_area(boxes)
            ignore |= (area < area_range[0]) | (area >= area_range[1])
        gt_boxes.append(boxes)
        gt_ignore.append(ignore)
        matched.append(np.zeros(len(boxes), bool))
        n_gt += int((~ignore).sum())
    records = []  # (score, image index, box)
    for i, det in enumerate(dets):
        sel = np.asarray(det.labels) == label
        boxes = np.asarray(det.boxes, np.float64).reshape(-1, 4)[sel]
        for score, box in zip(np.asarray(det.scores, np.float64)[sel], boxes):
            records.append((float(score), i, box))
    records.sort(key=lambda r: -r[0])
    tp = np.zeros(len(records))
    fp = np.zeros(len(records))
    for d, (_, i, box) in enumerate(records):
        boxes = gt_boxes[i]
        best, best_iou = -1, 0.0
        if len(boxes):
            ious = box_iou(box[None], boxes)[0]
            # VOC: the best-overlapping box, matched or not, decides (a duplicate is an FP).
            best = int(np.argmax(ious))
            best_iou = float(ious[best])
        if best >= 0 and best_iou >= iou_threshold:
            if gt_ignore[i][best]:
                continue
            if not matched[i][best]:
                matched[i][best] = True
                tp[d] = 1
            else:
                fp[d] = 1
        else:
            if area_range is not None:
                area = float(box_area(box[None])[0])
                if area < area_range[0] or area >= area_range[1]:
                    continue
            fp[d] = 1
    keep = (tp + fp) > 0
    tp_c, fp_c = np.cumsum(tp[keep]), np.cumsum(fp[keep])
    if n_gt == 0:
        return ClassResult(float("nan"), 0, int(keep.sum()))
    recall = tp_c / n_gt
    precision = tp_c / np.maximum(tp_c + fp_c, 1e-12)
    return ClassResult(voc_ap(recall, precision), n_gt, int(keep.sum()), recall, precision)


def _nanmean(values: list[float]) -> float:
    vals = [v for v in values if not np.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


def evaluate(gts: Sequence[ImageGT], dets: Sequence[ImageDet], classes: Sequence[str],
             iou_thresholds: Sequence[float] = (0.5, 0.7)) -> dict:
    """The paper's Table 1 and Table 2 on one set of images.

    Returns ``{"iou": {"0.5": {"mAP", "AP": {class: ap}, "size": {bin: mAP}, "n_gt": {...}}, ...}}``
    plus the precision-recall curves in ``"pr"`` (for the report's plot). A class
    (or size bin) without ground truth has AP NaN and is left out of the mean.
    """
    result: dict = {"classes": list(classes), "iou": {}, "pr": {}}
    for thr in iou_thresholds:
        key = f"{thr:g}"
        per_class = {}
        for c, name in enumerate(classes):
            r = average_precision(gts, dets, c, thr)
            per_class[name] = r
            result["pr"].setdefault(key, {})[name] = {"recall": r.recall.tolist(), "precision": r.precision.tolist()}
        size = {}
        size_n = {}
        for bin_name, rng in SIZE_BINS.items():
            aps = [average_precision(gts, dets, c, thr, rng) for c in range(len(classes))]
            size[bin_name] = _nanmean([a.ap for a in aps])
            size_n[bin_name] = int(sum(a.n_gt for a in aps))
        result["iou"][key] = {
            "mAP": _nanmean([r.ap for r in per_class.values()]),
            "AP": {name: r.ap for name, r in per_class.items()},
            "n_gt": {name: r.n_gt for name, r in per_class.items()},
            "size": size,
            "size_n_gt": size_n,
        }
    return result


def counting_error(detected: Sequence[float], labelled: Sequence[float],
                   weights: Sequence[float] | None = None) -> float:
    """URPC online counting error, paper 002 eq. 24:

    ``error = sum_i w_i (t_i - g_i)^2 / sum_i g_i`` with ``sum_i w_i = 1, w_i >= 0``,
    t_i the number of detected and g_i of labelled objects of class i. Equal
    weights when none are given."""
    t = np.asarray(detected, np.float64)
    g = np.asarray(labelled, np.float64)
    if t.shape != g.shape or t.ndim != 1:
        raise ValueError("detected and labelled counts must be 1-D and of the same length")
    w = np.full(len(t), 1.0 / len(t)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != t.shape or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
        raise ValueError("weights must be non-negative, one per class, and sum to 1 (eq. 24)")
    if g.sum() <= 0:
        raise ValueError("eq. 24 needs at least one labelled object")
    return float(np.sum(w * (t - g) ** 2) / g.sum())


def sequence_counts(per_frame_labels: Sequence[Sequence[int]], n_classes: int) -> np.ndarray:
    """Counts per class over a video sequence: the sum over frames of the objects of each
    class in the frame. Our interpretation of t_i and g_i in eq. 24 (the paper does not
    say how objects seen in several frames are counted): both detections and labels are
    counted per frame, so a detector that misses an organism in some frames is charged
    for each of them."""
    counts = np.zeros(n_classes)
    for labels in per_frame_labels:
        for label in labels:
            counts[int(label)] += 1
    return counts
