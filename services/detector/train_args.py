"""The options of ``trepang detector train``, apart from the trainer so that building
the ``trepang`` command line never imports torch."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="TOML/JSON with [model] and [train] tables "
                        "(the shipped recipes in services/detector/configs/, experiments in experiments/detector/)")
    parser.add_argument("--data", help="VOC folder to train on (overrides [train].data)")
    parser.add_argument("--out", help="run folder for checkpoints and log.jsonl (overrides [train].out)")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--max-minutes", type=float, help="stop after this much wall time (0: no limit)")
    parser.add_argument("--device", help="auto, cpu, cuda, cuda:1 ...")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--arch", help="override [model].arch (centernet, rfcn, rfcn_improved, frcnn_mnv3)")
    parser.add_argument("--resume", type=Path, help="continue from this checkpoint (its last.pt)")
    parser.add_argument("--init", type=Path, help="start from this checkpoint's weights with a fresh schedule and "
                        "optimiser; the config may add parts that start as no-ops (more blocks, box_head_channels)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
