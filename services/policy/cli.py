"""``trepang policy train|eval``. Heavy imports (torch) only inside the handlers.

``trepang policy eval --data DIR`` scores checkpoints on demonstrations (offline);
``trepang policy eval --episodes N`` flies them in the simulator against the fuzzy servo
(closed loop): that harness imports several services, so it lives in
``evaluation/policy/``, and ``shared/cli.py`` hands it the command line before this parser
(a service never imports it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"


def _train(args: argparse.Namespace) -> int:
    from services.policy import train
    from services.policy.checkpoint import CheckpointError
    from shared.dataset import DatasetError

    try:
        model_table, cfg = train.load_config(args.config)
        if args.encoder:
            model_table["encoder"] = args.encoder
        if args.data:
            cfg.data = [str(d) for d in args.data] if len(args.data) > 1 else str(args.data[0])
        for name in ("out", "epochs", "batch_size", "device"):
            value = getattr(args, name)
            if value is not None:
                setattr(cfg, name, str(value) if isinstance(value, Path) else value)
        if args.out is None and args.resume is not None:
            cfg.out = str(args.resume.parent)
        elif args.out is None and cfg.out == train.TrainConfig.out:
            cfg.out = f"{cfg.out}-{model_table.get('encoder', 'gaze')}"
        summary = train.train(model_table, cfg, args.resume, not args.no_progress)
    except (ValueError, FileNotFoundError, DatasetError, CheckpointError) as exc:
        print(f"policy train: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.policy.checkpoint import CheckpointError
    from services.policy.evaluate import evaluate_checkpoint, markdown, write_report
    from shared.dataset import DatasetError

    if args.data is None:
        print("policy eval: give --data DIR (offline, on demonstrations) or --episodes N (closed loop)", file=sys.stderr)
        return 2
    report = args.report or Path("runs") / time.strftime("policy-eval-%Y%m%d-%H%M%S")
    try:
        rows = [evaluate_checkpoint(m, args.data, args.split) for m in (args.model or [DEFAULT_MODEL])]
        write_report(rows, report, args.json)
    except (CheckpointError, DatasetError, ValueError) as exc:
        print(f"policy eval: {exc}", file=sys.stderr)
        return 2
    print(markdown(rows))
    print(f"report in {report}/report.md")
    return 0


def register(sub) -> None:
    parser = sub.add_parser(
        "policy", help="learn the capture task from demonstrations (paper 000's LSTM policy): train, evaluate",
        description="Paper 000's policy: the gaze encoder's features + depth -> 2-layer LSTM -> 625 command "
                    "classes and a servo/land decision; the spatial-softmax baseline. See docs/policy.md.")
    inner = parser.add_subparsers(dest="policy_command", metavar="{train,eval}", required=True)

    tr = inner.add_parser("train", help="train the gaze policy or the spatial-softmax baseline (progress, resume)",
                          description="Train on an exported dataset (phases approaching and landing; the gaze "
                                      "policy also needs `trepang encoder features`). The run folder gets "
                                      "last.pt, best.pt, log.jsonl and clusters.png (the GMM discretisation).")
    tr.add_argument("--data", type=Path, action="append",
                    help="a `trepang export` folder; repeat to train on several (each keeps its split)")
    tr.add_argument("--config", type=Path, help="TOML/JSON with [model] and [train] tables (services/policy/configs/)")
    tr.add_argument("--encoder", choices=("gaze", "spatial_softmax"), help="override the config's encoder")
    tr.add_argument("--out", type=Path, help="run folder (default runs/policy-<encoder>)")
    tr.add_argument("--epochs", type=int)
    tr.add_argument("--batch-size", dest="batch_size", type=int)
    tr.add_argument("--device", help="cpu, cuda ...")
    tr.add_argument("--resume", type=Path, help="a run's last.pt: go on from its epoch")
    tr.add_argument("--no-progress", action="store_true")
    tr.set_defaults(func=_train)

    ev = inner.add_parser("eval", help="offline on demonstrations (--data) or closed loop in the simulator (--episodes)",
                          description="Offline (--data): manoeuvre top-1/top-5 and per-axis accuracy, decision "
                                      "confusion matrices side by side (Fig. 6), per phase. Closed loop "
                                      "(--episodes N): seeded simulator episodes with pushes, the policy against "
                                      "the fuzzy servo; `trepang policy eval --episodes 1 --help` lists its options.")
    ev.add_argument("--model", action="append", type=Path, help="checkpoint, repeatable (default: the shipped one)")
    ev.add_argument("--data", type=Path, action="append", help="an exported dataset (offline evaluation); repeatable")
    ev.add_argument("--split", choices=("test", "train"), default="test")
    ev.add_argument("--json", type=Path, help="write the results here")
    ev.add_argument("--report", type=Path, help="report folder (default runs/policy-eval-<time>/)")
    ev.add_argument("--episodes", type=int, help="closed loop: simulator episodes per controller (its own options: "
                                                "`trepang policy eval --episodes 1 --help`)")
    ev.set_defaults(func=_eval)
