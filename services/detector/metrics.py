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
    object_ids: np.ndarray | None = None    # identities in a video sequence (-1: none)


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


def score_difficult(gts: Sequence[ImageGT]) -> list[ImageGT]:
    """The same ground truth with every ``difficult`` box scored like any other (a miss is a
    false negative, a hit a true positive): the COCO reading, which has no difficult flag."""
    return [ImageGT(gt.boxes, gt.labels, None, gt.object_ids) for gt in gts]


def evaluate(gts: Sequence[ImageGT], dets: Sequence[ImageDet], classes: Sequence[str],
             iou_thresholds: Sequence[float] = (0.5, 0.7)) -> dict:
    """The paper's Table 1 and Table 2 on one set of images.

    Returns ``{"iou": {"0.5": {"mAP", "AP": {class: ap}, "size": {bin: mAP}, "n_gt": {...}}, ...}}``
    plus the precision-recall curves in ``"pr"`` (for the report's plot). A class
    (or size bin) without ground truth has AP NaN and is left out of the mean.
    ``difficult`` boxes are ignored (VOC); :func:`score_difficult` first scores them.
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


def distinct_organisms(gts: Sequence[ImageGT], n_classes: int) -> np.ndarray:
    """Eq. 24's g_i on a video sequence: how many distinct organisms of each class were seen,
    each counted once however many frames it is in. An organism counts if it is labelled and
    not ``difficult`` in at least one frame (what a person watching the video could count);
    boxes without an identity (-1) cannot be counted this way and are left out."""
    return distinct_organisms_history(gts, n_classes)[-1] if len(gts) else np.zeros(n_classes)


def distinct_organisms_history(gts: Sequence[ImageGT], n_classes: int) -> np.ndarray:
    """:func:`distinct_organisms` after each frame: [frames, classes], non-decreasing."""
    first_label: dict[int, int] = {}
    counts = np.zeros(n_classes)
    history = np.zeros((len(gts), n_classes))
    for f, gt in enumerate(gts):
        if gt.object_ids is not None:
            hard = np.zeros(len(gt.labels), bool) if gt.difficult is None else np.asarray(gt.difficult, bool)
            for oid, label, h in zip(np.asarray(gt.object_ids), np.asarray(gt.labels), hard):
                if oid >= 0 and not h and int(oid) not in first_label:
                    first_label[int(oid)] = int(label)
                    counts[int(label)] += 1
        history[f] = counts
    return history


@dataclass
class _Track:
    label: int
    box: np.ndarray                      # last box (or its prediction while coasting)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    hits: int = 1
    missed: int = 0
    counted: bool = False


def track_affinity(predicted: np.ndarray, boxes: np.ndarray, iou_threshold: float = 0.3,
                   gate: float = 1.5) -> np.ndarray:
    """How well each detection continues each track [tracks, detections], 0 = not at all.
    Overlap with the track's predicted box first (IoU >= ``iou_threshold``: affinity 0.3-1).
    A small organism moves further than its own size between frames while the vehicle turns
    (11 px a frame for a 13x7 px urchin in the simulator's cruise), so a track without a
    velocity yet would never overlap it: a detection whose centre lies within ``gate`` x the
    track box's mean side of the prediction, at 1/4 to 4x its area, still continues it, with a
    lower affinity (0-0.3, nearer is higher) so overlap always wins."""
    predicted = np.asarray(predicted, np.float64).reshape(-1, 4)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    iou = box_iou(predicted, boxes)
    pc = (predicted[:, :2] + predicted[:, 2:]) / 2
    dc = (boxes[:, :2] + boxes[:, 2:]) / 2
    dist = np.linalg.norm(pc[:, None, :] - dc[None, :, :], axis=2)
    side = np.sqrt(np.maximum(box_area(predicted), 1.0))[:, None]
    ratio = box_area(boxes)[None, :] / np.maximum(box_area(predicted), 1.0)[:, None]
    near = (dist <= gate * side) & (ratio >= 0.25) & (ratio <= 4.0)
    close = np.where(near, 0.3 * (1.0 - dist / (gate * side)), 0.0)
    return np.where(iou >= iou_threshold, iou, np.minimum(close, iou_threshold - 1e-6))


def count_tracks(frames: Sequence[tuple[np.ndarray, np.ndarray]], n_classes: int, iou_threshold: float = 0.3,
                 min_hits: int = 3, max_missed: int = 5) -> np.ndarray:
    """Eq. 24's t_i on a video: the organisms counted online (:func:`count_tracks_history`)."""
    history = count_tracks_history(frames, n_classes, iou_threshold, min_hits, max_missed)
    return history[-1] if len(history) else np.zeros(n_classes)


def count_tracks_history(frames: Sequence[tuple[np.ndarray, np.ndarray]], n_classes: int,
                         iou_threshold: float = 0.3, min_hits: int = 3, max_missed: int = 5) -> np.ndarray:
    """Eq. 24's t_i on a video sequence, frame by frame: distinct organisms counted online by tracking the
    detections from frame to frame, as a counting system on the vehicle must (it sees each
    organism in tens of frames and has to count it once).

    ``frames``: per frame, the detections' boxes [N, 4] and labels [N] (already thresholded by
    score), in time order. Each track predicts its next box from its last one plus its
    smoothed image velocity (the camera cruises, so organisms drift across the image); a
    detection joins the track of the same class it continues best (greedy on
    :func:`track_affinity`: overlap with the prediction, else a nearby centre), else it starts
    a track. A track is counted once, when it has
    ``min_hits`` detections (a single-frame false positive is not an organism); it is dropped
    after ``max_missed`` frames without one, so an organism lost for longer and found again is
    counted twice, as it would be online. Returns the running counts after each frame
    [frames, classes]."""
    tracks: list[_Track] = []
    counts = np.zeros(n_classes)
    history = np.zeros((len(frames), n_classes))
    for f, (boxes, labels) in enumerate(frames):
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        labels = np.asarray(labels, np.int64).reshape(-1)
        for t in tracks:
            t.box = t.box + np.tile(t.velocity, 2)
        taken = np.zeros(len(boxes), bool)
        matched: set[int] = set()
        if tracks and len(boxes):
            affinity = track_affinity(np.stack([t.box for t in tracks]), boxes, iou_threshold)
            same = np.array([t.label for t in tracks])[:, None] == labels[None, :]
            affinity = np.where(same, affinity, 0.0)
            for flat in np.argsort(-affinity, axis=None):
                ti, di = np.unravel_index(flat, affinity.shape)
                if affinity[ti, di] <= 0.0:
                    break
                if ti in matched or taken[di]:
                    continue
                t = tracks[ti]
                shift = (boxes[di, :2] + boxes[di, 2:]) / 2 - (t.box[:2] + t.box[2:]) / 2
                # the measured motion is velocity + shift (shift: off the prediction); keep half of it
                t.velocity = t.velocity + 0.5 * shift
                t.box, t.hits, t.missed = boxes[di].copy(), t.hits + 1, 0
                matched.add(ti)
                taken[di] = True
        for i, t in enumerate(tracks):
            if i not in matched:
                t.missed += 1
        tracks = [t for t in tracks if t.missed <= max_missed]
        tracks += [_Track(int(labels[i]), boxes[i].copy()) for i in np.flatnonzero(~taken)]
        for t in tracks:
            if not t.counted and t.hits >= min_hits:
                t.counted = True
                counts[t.label] += 1
        history[f] = counts
    return history
