"""The shipped default model: loads with the expected classes and finds organisms in the
simulator's images (a guard against shipping a broken or untrained checkpoint)."""

import numpy as np

from services.detector.data import VOCDataset
from services.detector.evaluate import detect_dataset
from services.detector.inference import DEFAULT_MODEL, Detector, load_checkpoint
from services.detector.metrics import evaluate

# The shipped model's test-split mAP@0.5 is in docs/detector.md; on 16 fresh renders a
# working model stays far above this floor, an untrained one scores ~0.
MIN_MAP50 = 0.25


def test_default_model_is_small_and_carries_its_recipe():
    assert DEFAULT_MODEL.stat().st_size < 30 * 2**20
    ckpt = load_checkpoint(DEFAULT_MODEL, expected_classes=["sea_cucumber", "sea_urchin", "scallop"])
    assert ckpt["model"]["arch"] == "centernet"
    assert "detector train" in ckpt["recipe"] and "optimizer" not in ckpt


def test_default_model_detects_organisms_in_simulator_frames(tmp_path):
    from shared.cli import main as trepang

    root = tmp_path / "sim"
    assert trepang(["sim", "dataset", "--out", str(root), "--images", "16", "--seed", "4242",
                    "--split", "0,0,1"]) == 0
    ds = VOCDataset(root, "all")
    det = Detector(DEFAULT_MODEL, "cpu")
    det.score_threshold = 0.01
    gts, dets, lat = detect_dataset(det.predict_batch, ds, progress=False)
    res = evaluate(gts, dets, det.classes)["iou"]["0.5"]
    assert res["mAP"] > MIN_MAP50, res
    assert all(np.all(d.boxes[:, 2] <= 640) and np.all(d.boxes[:, 3] <= 480) for d in dets)


def test_the_served_model_detects_exactly_what_the_trained_one_does(tmp_path):
    """The Detector folds batch norm into the convolutions and runs NHWC on a CPU for speed;
    the boxes and scores must stay those of the checkpoint's own network."""
    import torch

    from services.detector.inference import model_from_checkpoint, preprocess
    from shared.cli import main as trepang

    root = tmp_path / "sim"
    assert trepang(["sim", "dataset", "--out", str(root), "--images", "2", "--seed", "77", "--split", "0,0,1"]) == 0
    ds = VOCDataset(root, "all")
    frame = ds[0].image
    det = Detector(DEFAULT_MODEL, "cpu")
    assert det.channels_last and not any(isinstance(m, torch.nn.BatchNorm2d) for m in det.model.modules())
    plain, cfg = model_from_checkpoint(load_checkpoint(DEFAULT_MODEL))
    with torch.inference_mode():
        tensor, _ = preprocess([frame], cfg.input_scale, torch.device("cpu"))
        ref = plain(tensor)[0]
    got = det.predict(frame)
    # the reference as the Detector reports it: boxes in frame pixels, clipped to the frame, those
    # left without area dropped; then the same detections in the same (score) order. Compare the
    # confident ones (a score within float rounding of the threshold may fall either side of it).
    boxes = np.clip(ref["boxes"].numpy() / cfg.input_scale, 0, [640, 480, 640, 480])
    keep = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]) & (ref["scores"].numpy() >= 0.1)
    boxes, scores, labels = boxes[keep], ref["scores"].numpy()[keep], ref["labels"].numpy()[keep]
    n = len(scores)
    assert n > 0 and len(got.scores) >= n
    np.testing.assert_allclose(got.scores[:n], scores, atol=1e-4)
    np.testing.assert_array_equal(got.labels[:n], labels)
    np.testing.assert_allclose(got.boxes[:n], boxes, atol=0.05)
    # A threshold below the model's own pre-filter reaches the model (eval needs the whole
    # precision-recall curve): boxes under the checkpoint's threshold come out.
    # (A quarter of the frame: on the whole one the model's 100-peak cap can already be full at
    # its own threshold.)
    corner = np.ascontiguousarray(frame[:240, :320])
    det.score_threshold = cfg.score_threshold
    usual = det.predict(corner)
    det.score_threshold = 0.01
    low = det.predict(corner)
    assert len(usual.scores) < 100, len(usual.scores)
    assert len(low.scores) > len(usual.scores) and low.scores.min() < cfg.score_threshold


def test_eval_on_a_cruise_video_counts_each_organism_once(tmp_path, capsys):
    """eq. 24 as the paper's online contest: on a `--sequence` video, organisms are counted
    once each (tracked), not once per frame."""
    import json

    from shared.cli import main as trepang

    root = tmp_path / "cruise"
    assert trepang(["detector", "dataset", "--out", str(root), "--images", "60", "--seed", "7", "--sequence"]) == 0
    capsys.readouterr()
    assert trepang(["detector", "eval", "--model", str(DEFAULT_MODEL), "--data", str(root), "--report",
                    str(tmp_path / "report"), "--json", str(tmp_path / "m.json"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "online counting error" in printed
    metrics = json.loads((tmp_path / "m.json").read_text())
    seen = json.loads((root / "dataset.json").read_text())["sequence"]["organisms_seen"]
    online = metrics["counting_online"]
    assert online["labelled"] == [seen[c] for c in metrics["classes"]]
    assert sum(online["labelled"]) >= 5
    # organisms are in view for tens of frames: counted once each, the totals are far below the
    # per-frame box counts, and a working detector finds some of them
    assert 0 < sum(online["detected"]) < sum(metrics["counting"]["detected"]) / 5
    assert online["error"] >= 0
    assert "counted online" in (tmp_path / "report" / "report.md").read_text()
    # the running counts behind the report's plot: one row per frame, never falling, ending at the totals
    by_frame = np.asarray(online["detected_by_frame"])
    assert by_frame.shape == (60, 3) and np.all(np.diff(by_frame, axis=0) >= 0)
    assert by_frame[-1].tolist() == online["detected"] and online["labelled_by_frame"][-1] == online["labelled"]
    assert (tmp_path / "report" / "counting.png").stat().st_size > 5000
