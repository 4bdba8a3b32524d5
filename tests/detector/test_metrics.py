"""VOC AP, size bins and the counting error against hand-computed cases."""

import math

import numpy as np
import pytest

from services.detector.metrics import (SIZE_BINS, ImageDet, ImageGT, average_precision, box_iou, count_tracks,
                                       counting_error, distinct_organisms, evaluate, sequence_counts, voc_ap)


def test_iou_of_half_overlapping_boxes():
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[5, 0, 15, 10], [20, 20, 30, 30]]))
    assert iou[0, 0] == pytest.approx(50 / 150)
    assert iou[0, 1] == 0.0


def test_ap_hand_computed():
    # One image, 3 ground-truth boxes of class 0; 4 detections sorted by score:
    # TP, FP (no overlap), TP, duplicate of the first (FP).
    gt = ImageGT(np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], float), np.array([0, 0, 0]))
    det = ImageDet(np.array([[0, 0, 10, 10], [60, 60, 70, 70], [20, 20, 30, 30], [0, 0, 10, 10]], float),
                   np.array([0.9, 0.8, 0.7, 0.6]), np.array([0, 0, 0, 0]))
    r = average_precision([gt], [det], 0, 0.5)
    # precision/recall after each: (1, 1/3), (1/2, 1/3), (2/3, 2/3), (1/2, 2/3)
    # interpolated: p=1 on recall (0, 1/3], p=2/3 on (1/3, 2/3], 0 beyond -> AP = 1/3 + 2/9
    assert r.ap == pytest.approx(1 / 3 + 2 / 9)
    assert r.n_gt == 3
    assert voc_ap(np.array([1.0]), np.array([1.0])) == 1.0


def test_iou_threshold_07_is_stricter():
    gt = ImageGT(np.array([[0, 0, 10, 10]], float), np.array([0]))
    det = ImageDet(np.array([[0, 0, 10, 16]], float), np.array([0.9]), np.array([0]))   # IoU 100/160
    assert average_precision([gt], [det], 0, 0.5).ap == 1.0
    assert average_precision([gt], [det], 0, 0.7).ap == 0.0


def test_difficult_boxes_are_neither_tp_nor_fp():
    gt = ImageGT(np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float), np.array([0, 0]), np.array([False, True]))
    det = ImageDet(np.array([[20, 20, 30, 30], [0, 0, 10, 10]], float), np.array([0.9, 0.8]), np.array([0, 0]))
    r = average_precision([gt], [det], 0, 0.5)
    assert r.n_gt == 1 and r.ap == 1.0


def test_size_bin_edges_match_the_paper():
    # 28x28 = 784 is the first medium area; 27x29 = 783 is small; 49x49 = 2401 the first large.
    assert SIZE_BINS["small"] == (0.0, 784.0)
    assert SIZE_BINS["medium"] == (784.0, 2401.0)
    assert SIZE_BINS["large"][0] == 2401.0
    boxes = np.array([[0, 0, 27, 29], [100, 0, 128, 28], [200, 0, 248, 50], [300, 0, 349, 49]], float)
    gt = ImageGT(boxes, np.zeros(4, int))
    # The detector finds only the two boxes on either side of the small/medium edge ...
    det = ImageDet(boxes[:2], np.array([0.9, 0.8]), np.zeros(2, int))
    res = evaluate([gt], [det], ["sea_cucumber"])["iou"]["0.5"]
    assert res["size_n_gt"] == {"small": 1, "medium": 2, "large": 1}   # 48x50 = 2400 is medium
    assert res["size"]["small"] == 1.0
    # medium: one of two found (the 28x28); the small box's detection is outside the bin and ignored
    assert res["size"]["medium"] == pytest.approx(0.5)
    assert res["size"]["large"] == 0.0
    assert res["AP"]["sea_cucumber"] == pytest.approx(0.5)


def test_mean_skips_classes_without_ground_truth():
    gt = ImageGT(np.array([[0, 0, 10, 10]], float), np.array([0]))
    det = ImageDet(np.array([[0, 0, 10, 10]], float), np.array([0.9]), np.array([0]))
    res = evaluate([gt], [det], ["a", "b"])["iou"]["0.5"]
    assert res["mAP"] == 1.0 and math.isnan(res["AP"]["b"])


def test_counting_error_eq24():
    # t = (10, 4, 6), g = (8, 5, 6), w = (0.5, 0.3, 0.2): (0.5*4 + 0.3*1 + 0) / 19
    assert counting_error([10, 4, 6], [8, 5, 6], [0.5, 0.3, 0.2]) == pytest.approx(2.3 / 19)
    assert counting_error([8, 5, 6], [8, 5, 6]) == 0.0
    with pytest.raises(ValueError):
        counting_error([1, 2, 3], [1, 2, 3], [0.5, 0.5, 0.5])
    assert sequence_counts([[0, 0, 2], [1], []], 3).tolist() == [2, 1, 1]


def _box(x, y, size=10):
    return [x, y, x + size, y + size]


def test_online_counting_counts_each_tracked_organism_once():
    frames = []
    for f in range(12):
        boxes, labels = [], []
        boxes.append(_box(10 + 4 * f, 20)); labels.append(0)            # drifts right, seen throughout
        if f not in (5, 6):                                               # lost for 2 frames: the same track
            boxes.append(_box(10 + 3 * f, 80)); labels.append(1)
        if f < 3 or f >= 9:                                               # lost for 6 frames: a new track
            boxes.append(_box(200, 50 + 2 * f)); labels.append(2)
        if f in (4, 5):                                                   # a two-frame false positive
            boxes.append(_box(300, 300)); labels.append(0)
        boxes.append(_box(400 + 11 * f, 200)); labels.append(1)          # 11 px a frame: faster than its size
        frames.append((np.array(boxes, float), np.array(labels)))
    # one cucumber (the false positive never reaches 3 detections), two urchins, and the scallop
    # twice: lost for longer than max_missed, online it is another organism
    assert count_tracks(frames, 3, min_hits=3, max_missed=5).tolist() == [1, 2, 2]
    assert count_tracks(frames, 3, min_hits=3, max_missed=6).tolist() == [1, 2, 1]
    # the running count behind the report's plot
    from services.detector.metrics import count_tracks_history

    history = count_tracks_history(frames, 3, min_hits=3, max_missed=5)
    assert history.shape == (12, 3) and history[-1].tolist() == [1, 2, 2]
    assert history[1].tolist() == [0, 0, 0] and history[2].tolist() == [1, 2, 1]   # counted at the third sighting
    # another class at the same place is another organism
    relabelled = [(np.array([_box(50, 50)], float), np.array([0 if f < 3 else 1])) for f in range(6)]
    assert count_tracks(relabelled, 3).tolist() == [1, 1, 0]


def test_distinct_organisms_come_from_identities_seen_at_least_once_clearly():
    gts = [ImageGT(np.zeros((3, 4)), np.array([0, 1, 2]), np.array([False, True, False]), np.array([7, 8, -1])),
           ImageGT(np.zeros((2, 4)), np.array([0, 1]), np.array([False, True]), np.array([7, 8])),
           ImageGT(np.zeros((2, 4)), np.array([1, 2]), np.array([False, False]), np.array([9, 10]))]
    # 7 counted once; 8 only ever difficult; -1 has no identity; 9 and 10 once each
    assert distinct_organisms(gts, 3).tolist() == [1, 1, 1]


def test_map50_all_scores_the_difficult_boxes_that_map50_ignores(tmp_path):
    """Two classes, one image: class a's difficult box is missed, class b's is found. Ignored (VOC):
    both classes are perfect. Scored: a finds 1 of 2 (AP 0.5), b 2 of 2 (AP 1)."""
    import json

    from services.detector.evaluate import summarize, write_report

    gt = ImageGT(np.array([[0, 0, 20, 20], [40, 40, 48, 48], [100, 100, 130, 130], [200, 200, 230, 230]], float),
                 np.array([0, 0, 1, 1]), np.array([False, True, False, True]))
    det = ImageDet(np.array([[0, 0, 20, 20], [100, 100, 130, 130], [200, 200, 230, 230]], float),
                   np.array([0.9, 0.8, 0.7]), np.array([0, 1, 1]))
    result = summarize([gt], [det], ["a", "b"])
    assert result["map50"] == 1.0 and result["iou"]["0.5"]["AP"] == {"a": 1.0, "b": 1.0}
    assert result["map50_all"] == pytest.approx(0.75)
    assert result["iou_all"]["0.5"]["AP"] == {"a": pytest.approx(0.5), "b": 1.0}
    assert result["iou_all"]["0.5"]["n_gt"] == {"a": 2, "b": 2} and result["iou"]["0.5"]["n_gt"] == {"a": 1, "b": 1}
    # per size: a's boxes are small (400 and 64 px^2), b's medium (900)
    assert result["iou"]["0.5"]["size"]["small"] == 1.0
    assert result["iou_all"]["0.5"]["size"]["small"] == pytest.approx(0.5)
    assert result["iou"]["0.5"]["size"]["medium"] == result["iou_all"]["0.5"]["size"]["medium"] == 1.0
    assert result["boxes"] == {"total": 4, "difficult": 2}
    write_report(tmp_path, result, "hand-made")
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["map50"] == 1.0 and saved["map50_all"] == pytest.approx(0.75)
    assert saved["iou_all"]["0.5"]["AP"]["a"] == pytest.approx(0.5)
    report = (tmp_path / "report.md").read_text()
    assert "map50_all 75.00" in report and "hand-made, difficult scored | 75.00" in report
