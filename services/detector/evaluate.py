"""``trepang detector eval``: run a checkpoint over a VOC split and report like paper 002.

The report (a folder) holds:

* ``report.md`` — Table 1 (mAP and AP per class at IoU 0.5 / 0.7), Table 2
  (mAP by object size), the URPC counting error (eq. 24) and the speed measured
  while evaluating;
* ``pr_curve.png`` — precision-recall curves per class at IoU 0.5 and 0.7;
* ``examples.png`` — a page of example frames, ground truth green, detections
  coloured by class;
* ``metrics.json`` — the same numbers for programs (also ``--json FILE``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from services.detector.data import VOCDataset
from services.detector.metrics import (ImageDet, ImageGT, count_tracks_history, counting_error,
                                       distinct_organisms_history, evaluate, score_difficult, sequence_counts)

COUNT_SCORE_THRESHOLD = 0.5


def sequence_fps(data: Path) -> float | None:
    """A video's frame rate, or None if the VOC folder is not a video. ``trepang detector dataset
    --sequence`` marks a video in dataset.json: its frames are in time order and its boxes carry
    organism identities, so eq. 24 counts organisms, not boxes."""
    try:
        return float(json.loads((Path(data) / "dataset.json").read_text())["sequence"]["fps"])
    except (OSError, ValueError, TypeError, KeyError):
        return None


def detect_dataset(predict_batch, dataset: VOCDataset, batch_size: int = 1, progress: bool = True
                   ) -> tuple[list[ImageGT], list[ImageDet], list[float]]:
    """Run ``predict_batch(list of RGB frames) -> list[Prediction]`` over a dataset."""
    from tqdm import tqdm

    gts, dets, latencies = [], [], []
    indices = list(range(len(dataset)))
    bar = tqdm(total=len(indices), desc="evaluating", unit="img", disable=not progress, leave=False)
    for start in range(0, len(indices), batch_size):
        chunk = indices[start:start + batch_size]
        samples = [dataset[i] for i in chunk]
        preds = predict_batch([s.image for s in samples])
        for i, s, p in zip(chunk, samples, preds):
            gts.append(ImageGT(s.boxes, s.labels, s.difficult, dataset.annotations[i].object_ids))
            dets.append(ImageDet(p.boxes, p.scores, p.labels))
            latencies.append(p.latency_ms / len(chunk))
        bar.update(len(chunk))
    bar.close()
    return gts, dets, latencies


def summarize(gts: Sequence[ImageGT], dets: Sequence[ImageDet], classes: Sequence[str],
              latencies: Sequence[float] = (), count_threshold: float = COUNT_SCORE_THRESHOLD,
              sequence_fps: float | None = None) -> dict:
    """The metrics. mAP twice: ``iou`` (and ``map50``, the headline) with ``difficult`` boxes ignored
    as VOC does, ``iou_all`` (and ``map50_all``) with them scored like any other box; same
    detections, per class and per size bin in both. Eq. 24 two ways: ``counting`` sums boxes per frame (any split; on
    independent stills it is the only reading there is), and for a video (``sequence_fps``)
    ``counting_online`` counts distinct organisms: g_i from the labels' identities
    (:func:`distinct_organisms`), t_i by tracking the detections (:func:`count_tracks`), which
    is what the paper's online contest (Table 3: 9 urchins found of 14) counted."""
    result = evaluate(gts, dets, classes)
    scored = evaluate(score_difficult(gts), dets, classes)
    result["iou_all"] = scored["iou"]
    result["map50"] = result["iou"]["0.5"]["mAP"]
    result["map50_all"] = scored["iou"]["0.5"]["mAP"]
    hard = [np.asarray(gt.difficult, bool) for gt in gts if gt.difficult is not None]
    result["boxes"] = {"total": int(sum(len(gt.labels) for gt in gts)), "difficult": int(sum(h.sum() for h in hard))}
    n = len(classes)
    if sequence_fps is not None and len(gts):
        g_run = distinct_organisms_history(gts, n)
        t_run = count_tracks_history([(d.boxes[d.scores >= count_threshold], d.labels[d.scores >= count_threshold])
                                      for d in dets], n)
        g_online, t_online = g_run[-1], t_run[-1]
        result["counting_online"] = {"detected": t_online.tolist(), "labelled": g_online.tolist(),
                                     "score_threshold": count_threshold, "fps": sequence_fps,
                                     "error": counting_error(t_online, g_online) if g_online.sum() > 0 else float("nan"),
                                     # running counts after each frame, for the report's plot
                                     "detected_by_frame": t_run.astype(int).tolist(),
                                     "labelled_by_frame": g_run.astype(int).tolist()}
    t = sequence_counts([d.labels[d.scores >= count_threshold] for d in dets], n)
    g = sequence_counts([np.asarray(gt.labels)[~np.asarray(gt.difficult, bool)] if gt.difficult is not None
                         else gt.labels for gt in gts], n)
    result["counting"] = {"detected": t.tolist(), "labelled": g.tolist(), "score_threshold": count_threshold,
                          "error": counting_error(t, g) if g.sum() > 0 else float("nan")}
    if latencies:
        lat = np.asarray(latencies)
        result["latency_ms"] = {"mean": float(lat.mean()), "p50": float(np.percentile(lat, 50)),
                                "p99": float(np.percentile(lat, 99))}
    result["images"] = len(gts)
    return result


def _fmt(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"


def _table_rows(iou: dict, classes: Sequence[str], name: str) -> tuple[str, str]:
    i5, i7 = iou["0.5"], iou["0.7"]
    per_class = (f"| {name} | {_fmt(i5['mAP'])} / {_fmt(i7['mAP'])} | "
                 + " | ".join(f"{_fmt(i5['AP'][c])} / {_fmt(i7['AP'][c])}" for c in classes) + " |")
    per_size = (f"| {name} | " + " | ".join(f"{_fmt(i5['size'][b])} / {_fmt(i7['size'][b])}"
                                            for b in ("small", "medium", "large")) + " |")
    return per_class, per_size


def markdown_tables(result: dict, name: str) -> str:
    """Table 1 (per class) and Table 2 (per size); with ``iou_all`` a second row in each, the
    difficult boxes scored."""
    classes = result["classes"]
    rows = [_table_rows(result["iou"], classes, name)]
    if "iou_all" in result:
        rows.append(_table_rows(result["iou_all"], classes, f"{name}, difficult scored"))
    lines = [f"| model | mAP@0.5 / 0.7 | " + " | ".join(f"{c} AP@0.5 / 0.7" for c in classes) + " |",
             "|---|---|" + "---|" * len(classes), *(r[0] for r in rows), "",
             "| model | small mAP@0.5 / 0.7 | medium | large |",
             "|---|---|---|---|", *(r[1] for r in rows)]
    return "\n".join(lines)


def _headline(result: dict) -> list[str]:
    if "map50_all" not in result:
        return []
    boxes = result.get("boxes", {})
    return [f"**map50 {_fmt(result['map50'])}** (difficult boxes ignored, as VOC), **map50_all "
            f"{_fmt(result['map50_all'])}** (difficult boxes scored too); {boxes.get('difficult', 0)} of "
            f"{boxes.get('total', 0)} boxes are difficult (in the simulator's export: under 10 px on the shorter "
            "side, or rendered with too little contrast; `trepang detector difficult-sheet` shows the line).", ""]


def write_report(out_dir: Path, result: dict, name: str, dataset: VOCDataset | None = None,
                 dets: Sequence[ImageDet] | None = None, n_examples: int = 6) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pr = result.get("pr", {})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, key in zip(axes, ("0.5", "0.7")):
        for cls, curve in pr.get(key, {}).items():
            ap = result["iou"][key]["AP"][cls]
            ax.plot(curve["recall"], curve["precision"], label=f"{cls} (AP {_fmt(ap)})")
        ax.set_title(f"precision-recall, IoU {key}")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1.0)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "pr_curve.png", dpi=90)
    plt.close(fig)
    if dataset is not None and dets is not None and len(dataset):
        colors = {0: "tab:orange", 1: "tab:purple", 2: "tab:cyan"}
        n = min(n_examples, len(dataset))
        picks = np.linspace(0, len(dataset) - 1, n).astype(int)
        cols = 3
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows))
        for ax in np.atleast_1d(axes).ravel():
            ax.axis("off")
        for ax, idx in zip(np.atleast_1d(axes).ravel(), picks):
            sample = dataset[int(idx)]
            ax.imshow(sample.image)
            hard = sample.difficult if sample.difficult is not None else np.zeros(len(sample.boxes), bool)
            for b, is_hard in zip(sample.boxes, hard):
                ax.add_patch(plt.Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False,
                                           ec="0.6" if is_hard else "lime", lw=0.8 if is_hard else 1,
                                           ls=":" if is_hard else "-"))
            d = dets[int(idx)]
            for b, s, label in zip(d.boxes, d.scores, d.labels):
                if s < COUNT_SCORE_THRESHOLD:
                    continue
                c = colors.get(int(label), "red")
                ax.add_patch(plt.Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False, ec=c, lw=1.2))
                ax.text(b[0], b[1] - 2, f"{dataset.classes[int(label)]} {s:.2f}", color=c, fontsize=6)
            ax.set_title(sample.image_id, fontsize=8)
        fig.suptitle(f"{name}: ground truth green (difficult, ignored by the metric: grey dotted), "
                     f"detections >= {COUNT_SCORE_THRESHOLD} by class", fontsize=9)
        fig.tight_layout()
        fig.savefig(out_dir / "examples.png", dpi=80)
        plt.close(fig)
    online = result.get("counting_online")
    if online and online.get("detected_by_frame"):
        fps = online["fps"]
        t_run, g_run = np.asarray(online["detected_by_frame"]), np.asarray(online["labelled_by_frame"])
        time_axis = np.arange(len(t_run)) / fps
        fig, ax = plt.subplots(figsize=(8, 4))
        for c, cls in enumerate(result["classes"]):
            line, = ax.plot(time_axis, g_run[:, c], ls="--", lw=1.2, label=f"{cls}: labelled")
            ax.plot(time_axis, t_run[:, c], color=line.get_color(), lw=1.8, label=f"{cls}: counted online")
        ax.set_xlabel("time in the video (s)")
        ax.set_ylabel("organisms so far")
        ax.set_title(f"online count (eq. 24 error {online['error']:.3f}): distinct organisms, tracked")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(out_dir / "counting.png", dpi=90)
        plt.close(fig)
    count = result["counting"]
    lat = result.get("latency_ms", {})
    text = [f"# Detector evaluation: {name}", "",
            f"{result['images']} images. VOC AP (all-point), IoU 0.5 / 0.7, in percent as the paper's tables.", "",
            *_headline(result),
            markdown_tables(result, name), "",
            "Object sizes: small area < 28^2 px, medium 28^2-49^2, large >= 49^2 (original frame pixels); "
            f"ground-truth objects per bin at IoU 0.5: {result['iou']['0.5']['size_n_gt']}.", "",
            f"URPC counting error (eq. 24, equal weights, detections with score >= {count['score_threshold']}, "
            f"boxes counted per frame over the split): **{count['error']:.4f}** "
            f"(detected {count['detected']}, labelled {count['labelled']}).", ""]
    if online:
        text += [f"On this video sequence, organisms counted online (eq. 24 as the paper's contest, Table 3: each "
                 f"organism once, detections tracked from frame to frame, a track counted at its third detection): "
                 f"**{online['error']:.4f}** (counted {online['detected']}, distinct organisms labelled "
                 f"{online['labelled']}; classes {', '.join(result['classes'])}).", "",
                 "![online count over the video](counting.png)", ""]
    if lat:
        text.append(f"Inference latency while evaluating: mean {lat['mean']:.1f} ms, p50 {lat['p50']:.1f} ms, "
                    f"p99 {lat['p99']:.1f} ms per image.")
    text += ["", "![precision-recall](pr_curve.png)", "", "![examples](examples.png)", ""]
    (out_dir / "report.md").write_text("\n".join(text))
    slim = {k: v for k, v in result.items() if k != "pr"}
    (out_dir / "metrics.json").write_text(json.dumps(slim, indent=2, default=float))
    return out_dir / "report.md"


def run_eval(model_path: Path, data: Path, split: str = "test", device: str = "auto", out_dir: Path | None = None,
             json_path: Path | None = None, batch_size: int = 1, progress: bool = True,
             limit: int | None = None) -> dict:
    from services.detector.inference import Detector

    detector = Detector(model_path, device=device)
    # Evaluate at a low threshold: AP needs the whole precision-recall curve.
    detector.score_threshold = min(detector.score_threshold, 0.01)
    dataset = VOCDataset(data, split, tuple(detector.classes))
    if limit:
        dataset.ids, dataset.annotations = dataset.ids[:limit], dataset.annotations[:limit]
    start = time.perf_counter()
    gts, dets, latencies = detect_dataset(detector.predict_batch, dataset, batch_size, progress)
    result = summarize(gts, dets, detector.classes, latencies, sequence_fps=sequence_fps(data))
    result["model"] = str(model_path)
    result["arch"] = detector.cfg.arch
    result["data"] = str(data)
    result["split"] = split
    result["seconds"] = time.perf_counter() - start
    if dataset.skipped:
        result["skipped_objects"] = dict(dataset.skipped)
    if out_dir is not None:
        write_report(out_dir, result, detector.cfg.arch, dataset, dets)
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps({k: v for k, v in result.items() if k != "pr"}, indent=2,
                                              default=float))
    return result
