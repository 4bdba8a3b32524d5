"""``trepang encoder train|eval|ship|features``. Heavy imports (torch) only inside the handlers.

A top-level group of its own: the ``gaze`` group belongs to the gaze tracker's package, and
one service never imports another's modules.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _train(args: argparse.Namespace) -> int:
    from services.gaze_encoder import train
    from services.gaze_encoder.checkpoint import CheckpointError
    from services.gaze_encoder.data import DatasetError

    try:
        model_table, cfg = train.load_config(args.config)
        for name in ("data", "out", "device", "epochs", "split", "batch_size"):
            value = getattr(args, name)
            if value is not None:
                setattr(cfg, name, str(value) if isinstance(value, Path) else value)
        if args.out is None and args.resume is not None:
            cfg.out = str(args.resume.parent)          # a resumed run goes on in its own folder
        elif args.out is None and cfg.out == train.TrainConfig.out:
            cfg.out = f"{cfg.out}-{args.model}"
        summary = train.train(args.model, model_table, cfg, args.resume, not args.no_progress)
    except (ValueError, FileNotFoundError, DatasetError, CheckpointError) as exc:
        print(f"encoder train: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.gaze_encoder.checkpoint import CheckpointError
    from services.gaze_encoder.data import DatasetError
    from services.gaze_encoder.evaluate import markdown_table, run_eval

    report = args.report if args.report else Path("runs") / time.strftime("gaze-encoder-eval-%Y%m%d-%H%M%S")
    try:
        summary = run_eval(args.model, args.data, args.json, report, args.device, args.split, args.batch_size)
    except (CheckpointError, DatasetError, ValueError) as exc:
        print(f"encoder eval: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(summary["rows"]))
    print(f"report in {report}/report.md")
    return 0


def _ship(args: argparse.Namespace) -> int:
    from services.gaze_encoder.checkpoint import CheckpointError, ship_checkpoint

    try:
        size, drift = ship_checkpoint(args.model, args.out)
    except CheckpointError as exc:
        print(f"encoder ship: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {size / 1e6:.1f} MB; predicted gaze point moves at most {drift:.4f} "
          "(normalised image coordinates) as shipped")
    return 0


def _features(args: argparse.Namespace) -> int:
    from services.gaze_encoder.checkpoint import CheckpointError
    from services.gaze_encoder.features import write_features
    from shared.dataset import DatasetError

    try:
        meta = write_features(args.data, args.model, args.device, args.batch_size, not args.no_progress)
    except (CheckpointError, DatasetError, ValueError) as exc:
        print(f"encoder features: {exc}", file=sys.stderr)
        return 2
    print(f"{args.data}/features/{meta['key']}: {meta['episodes']} episodes, {meta['size']} features a frame, "
          f"model {meta['model']}")
    return 0


def register(sub) -> None:
    parser = sub.add_parser(
        "encoder", help="train and evaluate paper 000's gaze models (the gaze encoder)",
        description="Paper 000's gaze models on an exported dataset with gaze maps: (a) ResNet18 conv-deconv "
                    "to the 64x64 gaze map (KL), (b) gaze-point regression (MSE), (c) 4-component mixture "
                    "density (NLL). See docs/gaze_encoder.md.")
    inner = parser.add_subparsers(dest="encoder_command", metavar="{train,eval,ship,features}", required=True)

    tr = inner.add_parser("train", help="train model a, b or c (progress bar, checkpoints, resume)",
                          description="Train a gaze model with the paper's SGD (lr 0.001, momentum 0.9, weight "
                                      "decay 0.001). The run folder gets last.pt, best.pt (lowest test loss) and "
                                      "log.jsonl; checkpoints carry the config and the image normalisation.")
    tr.add_argument("--model", required=True, choices=("a", "b", "c"),
                    help="a: gaze map (KL), b: gaze point (MSE), c: mixture density (NLL)")
    tr.add_argument("--data", type=Path, help="a `trepang export` folder with gaze maps")
    tr.add_argument("--config", type=Path, help="TOML/JSON with [model] and [train] tables "
                                                "(services/gaze_encoder/configs/cpu.toml, gpu.toml)")
    tr.add_argument("--device", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    tr.add_argument("--resume", type=Path, help="a run's last.pt: go on from its epoch, in its folder, with its "
                                                "data sets and optimiser")
    tr.add_argument("--out", type=Path, help="run folder (default runs/gaze-encoder-<model>)")
    tr.add_argument("--epochs", type=int, help="override the config's epochs")
    tr.add_argument("--batch-size", dest="batch_size", type=int, help="override the config's batch size")
    tr.add_argument("--split", choices=("episode", "random"),
                    help="episode: the export's split by demonstration (default); random: paper 000's 3:1 by frame")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    ev = inner.add_parser("eval", help="Table I (train loss, test loss, prediction MSE) and a picture sheet",
                          description="Evaluate one or more checkpoints (repeat --model for the three-row "
                                      "table): losses, prediction MSE on normalised coordinates, the share of "
                                      "approach frames predicted within 5 % of the image width; writes "
                                      "report.md and sheet.jpg.")
    ev.add_argument("--model", required=True, action="append", type=Path, help="checkpoint (.pt), repeatable")
    ev.add_argument("--data", required=True, type=Path, help="the exported dataset")
    ev.add_argument("--json", type=Path, help="write the table to this JSON file")
    ev.add_argument("--report", type=Path, help="report folder (default runs/gaze-encoder-eval-<time>/)")
    ev.add_argument("--split", choices=("episode", "random"), help="default: the split each model trained on")
    ev.add_argument("--device", default="auto")
    ev.add_argument("--batch-size", type=int, default=32)
    ev.set_defaults(func=_eval)

    sh = inner.add_parser("ship", help="write a checkpoint as the one to ship (int8 + half precision, no optimiser)",
                          description="Copy a trained checkpoint (best.pt) as the model the service runs by "
                                      "default: its big weights in int8 with per-channel scales, the rest in half "
                                      "precision (22 MB instead of 73), "
                                      "no optimiser state; prints its size and how far the predicted gaze "
                                      "point moves against the full-precision one.")
    sh.add_argument("--model", required=True, type=Path, help="the trained checkpoint (best.pt)")
    sh.add_argument("--out", type=Path, default=Path("services/gaze_encoder/models/default.pt"),
                    help="where to write it (default services/gaze_encoder/models/default.pt)")
    sh.set_defaults(func=_ship)

    ft = inner.add_parser("features", help="the bottleneck features of every frame of a dataset (the policy's input)",
                          description="Run the gaze encoder over every frame of an exported dataset and store "
                                      "its 512-d bottleneck beside it (features/observation.gaze_features/), "
                                      "what `trepang policy train` reads. Frames holding the same camera frame "
                                      "share its features.")
    ft.add_argument("--data", required=True, type=Path, help="the exported dataset")
    ft.add_argument("--model", type=Path, default=Path(__file__).resolve().parent / "models" / "default.pt",
                    help="the gaze model (default: the shipped one)")
    ft.add_argument("--device", default="auto")
    ft.add_argument("--batch-size", type=int, default=32)
    ft.add_argument("--no-progress", action="store_true", help="no progress bar")
    ft.set_defaults(func=_features)
