"""``trepang detector train|eval|dataset``. Heavy imports (torch) only inside the handlers."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _train(args: argparse.Namespace) -> int:
    from services.detector import train

    model_cfg, cfg = train.from_args(args)
    argv = [a for a in sys.argv[1:]]
    recipe = " ".join(["trepang", *argv]) if argv[:2] == ["detector", "train"] else "trepang detector train"
    try:
        summary = train.train(model_cfg, cfg, args.resume, not args.no_progress, recipe, args.init)
    except (ValueError, FileNotFoundError) as exc:
        print(f"detector train: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2))
    return 0


def default_eval_dir(root: Path = Path("runs")) -> Path:
    """A fresh ``runs/detector-eval-<time>/``: reports are artifacts, never files inside the package."""
    return root / time.strftime("detector-eval-%Y%m%d-%H%M%S")


def _eval(args: argparse.Namespace) -> int:
    from services.detector.data import DatasetError
    from services.detector.evaluate import markdown_tables, run_eval
    from services.detector.inference import CheckpointError

    out = Path(args.report) if args.report else default_eval_dir()
    try:
        result = run_eval(Path(args.model), Path(args.data), args.split, args.device, out, args.json,
                          args.batch_size, not args.no_progress, args.limit)
    except (CheckpointError, DatasetError) as exc:
        print(f"detector eval: {exc}", file=sys.stderr)
        return 2
    print(markdown_tables(result, result["arch"]))
    print(f"map50 {result['map50']:.4f} (difficult ignored), map50_all {result['map50_all']:.4f} (difficult scored; "
          f"{result['boxes']['difficult']} of {result['boxes']['total']} boxes difficult)")
    print(f"counting error (eq. 24, boxes per frame): {result['counting']['error']:.4f}")
    online = result.get("counting_online")
    if online:
        print(f"online counting error (eq. 24, distinct organisms tracked over the video): {online['error']:.4f} "
              f"(counted {[int(x) for x in online['detected']]}, labelled {[int(x) for x in online['labelled']]})")
    print(f"report in {out}/report.md")
    return 0


def _export(args: argparse.Namespace) -> int:
    """Strip the optimiser state and store the weights as float16 (the shipped model)."""
    from services.detector.inference import CheckpointError, load_checkpoint, model_from_checkpoint, save_checkpoint

    try:
        ckpt = load_checkpoint(Path(args.model))
        model, cfg = model_from_checkpoint(ckpt)
    except CheckpointError as exc:
        print(f"detector export: {exc}", file=sys.stderr)
        return 2
    keep = {k: ckpt[k] for k in ("epoch", "step", "metrics", "recipe", "train") if k in ckpt}
    keep["exported_from"] = str(args.model)
    save_checkpoint(Path(args.out), model, cfg, keep, half=not args.float32)
    size = Path(args.out).stat().st_size / 2**20
    print(f"wrote {args.out} ({size:.1f} MiB, {cfg.arch}, classes {cfg.classes})")
    return 0


def _difficult_sheet(args: argparse.Namespace) -> int:
    from services.detector.data import DatasetError
    from services.detector.difficult_sheet import write_sheet

    try:
        out, rows = write_sheet(Path(args.data), Path(args.out), args.per_row)
    except (DatasetError, OSError) as exc:
        print(f"detector difficult-sheet: {exc}", file=sys.stderr)
        return 2
    for row in rows:
        print(f"{row.title}: {len(row.examples)} examples")
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB)")
    return 0


def _curve(args: argparse.Namespace) -> int:
    from services.detector.curves import plot_learning_curve, read_log

    try:
        labels = list(args.label or [])
        if len(labels) > len(args.log):
            raise ValueError(f"{len(labels)} --label for {len(args.log)} --log")
        labels += [Path(log).parent.name for log in args.log[len(labels):]]
        runs = [(label, read_log(Path(log)), args.step_offset) for label, log in zip(labels, args.log)]
        points = json.loads(Path(args.points).read_text()) if args.points else []
        out = plot_learning_curve(runs, Path(args.out), points, targets=args.target or ())
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"detector curve: {exc}", file=sys.stderr)
        return 2
    for name, records, offset in runs:
        for r in records:
            print(f"{name} step {r['step'] + offset}: val map50 {r['val_mAP50']:.4f}"
                  + (f", map50_all {r['val_mAP50_all']:.4f}" if r.get("val_mAP50_all") is not None else ""))
    print(f"wrote {out}")
    return 0


def _dataset(args: argparse.Namespace) -> int:
    """The synthetic set comes from the simulator's own export (`trepang sim dataset`)."""
    from shared.cli import main as trepang

    argv = ["sim", "dataset", "--out", str(args.out), "--images", str(args.images), "--seed", str(args.seed)]
    if args.split:
        argv += ["--split", args.split]
    if args.min_contrast is not None:
        argv += ["--min-contrast", str(args.min_contrast)]
    if args.close_fraction:
        argv += ["--close-fraction", str(args.close_fraction)]
    if args.sequence:
        argv += ["--sequence", "--fps", str(args.fps), "--speed", str(args.speed)]
    if args.overwrite:
        argv.append("--overwrite")
    return trepang(argv)


def register(sub) -> None:
    from services.detector.train_args import add_arguments

    parser = sub.add_parser(
        "detector", help="train, evaluate and make data for the organism detector",
        description="The organism detector of paper 002: R-FCN, improved R-FCN (deformable conv, deformable "
                    "PS-RoI pooling, 64^2..512^2 anchors) and the real-time CenterNet default. "
                    "See docs/detector.md.")
    inner = parser.add_subparsers(dest="detector_command", metavar="{train,eval,export,dataset,difficult-sheet,curve}", required=True)

    tr = inner.add_parser("train", help="train a detector from a config (progress bar, periodic eval, resume)",
                          description="Train on a PASCAL VOC folder. Checkpoints (last.pt, best.pt) carry their "
                                      "config, classes and normalisation. On several GPUs run "
                                      "`torchrun --nproc_per_node N -m services.detector.train ...` (DDP).")
    add_arguments(tr)
    tr.set_defaults(func=_train)

    ev = inner.add_parser("eval", help="VOC mAP@0.5/0.7 by class and size, counting error, report",
                          description="Evaluate a checkpoint like paper 002's Tables 1-2 and eq. 24; writes "
                                      "report.md, pr_curve.png, examples.png and metrics.json.")
    ev.add_argument("--model", required=True, help="checkpoint (.pt)")
    ev.add_argument("--data", required=True, help="PASCAL VOC folder")
    ev.add_argument("--split", default="test", help="split name in ImageSets/Main (default test; 'all')")
    ev.add_argument("--json", type=Path, help="also write the metrics to this JSON file")
    ev.add_argument("--report", type=Path, help="report folder (default: runs/detector-eval-<time>/)")
    ev.add_argument("--device", default="auto")
    ev.add_argument("--batch-size", type=int, default=1)
    ev.add_argument("--limit", type=int, help="evaluate only the first N images")
    ev.add_argument("--no-progress", action="store_true")
    ev.set_defaults(func=_eval)

    ex = inner.add_parser("export", help="make a shippable checkpoint (no optimiser state, float16 weights)",
                          description="Write a checkpoint without optimiser state, weights as float16 (loaded "
                                      "back as float32): how services/detector/models/default.pt is made.")
    ex.add_argument("--model", required=True, help="trained checkpoint (best.pt)")
    ex.add_argument("--out", required=True, help="output .pt")
    ex.add_argument("--float32", action="store_true", help="keep float32 weights")
    ex.set_defaults(func=_export)

    sh = inner.add_parser("difficult-sheet", help="contact sheet of boxes just either side of the difficult line",
                          description="Crops of organisms just under and just over the `difficult` line (size "
                                      "and rendered contrast), each labelled with its size and contrast, from a "
                                      "`trepang sim dataset` folder: for judging the criterion by eye.")
    sh.add_argument("--data", required=True, type=Path, help="VOC folder written by `trepang sim dataset`")
    sh.add_argument("--out", required=True, type=Path, help="the sheet (.jpg)")
    sh.add_argument("--per-row", type=int, default=8, help="examples per row (default 8)")
    sh.set_defaults(func=_difficult_sheet)

    cu = inner.add_parser("curve", help="learning curve (validation map50 / map50_all) of training logs",
                          description="Plot validation map50 (and map50_all) against steps from log.jsonl files "
                                      "(`train` also writes learning_curve.png itself).")
    cu.add_argument("--log", action="append", required=True, help="a run's log.jsonl (repeatable)")
    cu.add_argument("--label", action="append", help="a name for each --log, in order (default: its folder)")
    cu.add_argument("--out", required=True, type=Path, help="the plot (.png)")
    cu.add_argument("--target", type=float, action="append", help="draw a target level (repeatable)")
    cu.add_argument("--step-offset", type=int, default=0,
                    help="add to the logs' steps (the step of the checkpoint a run started from)")
    cu.add_argument("--points", type=Path, help='JSON list of measured points: [{"label", "step", "map50", '
                                                '"map50_all"?}] (earlier runs without logs)')
    cu.set_defaults(func=_curve)

    ds = inner.add_parser("dataset", help="make the synthetic VOC set with the simulator (`trepang sim dataset`)",
                          description="Render the synthetic training set with the simulator's export.")
    ds.add_argument("--out", required=True, type=Path)
    ds.add_argument("--images", type=int, default=2000)
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--split", help="train,val,test fractions (simulator default 0.8,0.1,0.1)")
    ds.add_argument("--min-contrast", type=float, metavar="LEVELS",
                    help="objects rendered with less contrast (8-bit grey levels) are difficult (simulator default 10)")
    ds.add_argument("--close-fraction", type=float, default=0.0, metavar="F",
                    help="fraction of forward views close up, as the servo sees its target (default 0)")
    ds.add_argument("--sequence", action="store_true",
                    help="a video instead: consecutive frames of a survey cruise, all in the test split; `detector "
                         "eval` on it adds the online counting error of distinct organisms (paper 002 eq. 24)")
    ds.add_argument("--fps", type=float, default=10.0, help="with --sequence: frames per second (default 10)")
    ds.add_argument("--speed", type=float, default=0.3, metavar="M_S", help="with --sequence: cruise speed (m/s)")
    ds.add_argument("--overwrite", action="store_true")
    ds.set_defaults(func=_dataset)
