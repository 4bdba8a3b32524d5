"""``trepang policy eval --episodes N``: the learned policy against the fuzzy servo, closed loop.

``shared/cli.py`` hands this module the command line after ``policy eval`` when it names
``--episodes`` (the policy service's own parser keeps the offline ``--data`` evaluation). Heavy
imports (torch, the simulator) happen inside :func:`main`, after the options are checked.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import services.gaze_encoder
from services.policy.cli import DEFAULT_MODEL

# The gaze encoder service's default (services/gaze_encoder/service.py, which imports the bus).
DEFAULT_ENCODER = Path(services.gaze_encoder.__file__).resolve().parent / "models" / "default.pt"

DESCRIPTION = """Paper 000's learned policy flown closed loop in the in-process simulator, against the
fuzzy servo on the same seeds (seed .. seed+N-1). Every episode starts looking at an organism
(the one nearest the cage centre) --start-altitude m above the seabed, in ALT_HOLD, currents and
the simulator's random pushes on, and ends at the first capture or after --max-time simulated
seconds. The policy sees the rendered camera through the gaze encoder (--encoder-model) at
--camera-hz and steps its LSTM on the features and the depth; the fuzzy servo sees ground-truth
boxes (the default, cheap) or the shipped detector's (--no-truth-detections).

Each episode also gets one scripted push at --push-at s: a sideways shove on the bow (--push-force N
with a --push-moment N m yaw moment, 1 s) that swings the target out of the picture. A push
(scripted or random) counts as out of view when the target (the organism in view nearest the
image centre at the start) leaves the picture within 2.5 s of it; it is recovered when the
target is back in view, or captured, within --recover-s of leaving.

Reports per controller: capture rate, median time to capture, out-of-view pushes, recovery rate,
median time out of view, capture after an out-of-view push; the policy's median time over the
fuzzy servo's; and the verdict against the targets (policy captures >= 80 % within 60 s, median
time within 1.5x the fuzzy servo's, recovery better than the fuzzy servo's). Exit status 0 when
the episodes ran (whatever the verdict), 2 for bad options or a missing or unusable model."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trepang policy eval", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, required=True, help="episodes per controller")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL,
                   help=f"policy checkpoint (default {_short(DEFAULT_MODEL)})")
    p.add_argument("--encoder-model", type=Path, default=DEFAULT_ENCODER,
                   help=f"gaze encoder checkpoint (default the shipped {_short(DEFAULT_ENCODER)})")
    p.add_argument("--controllers", default="policy,fuzzy", help="comma list of policy, fuzzy (default both)")
    p.add_argument("--max-time", type=float, default=60.0, help="simulated seconds per episode (default 60)")
    p.add_argument("--camera-hz", type=float, default=15.0,
                   help="camera frames (and policy steps) per simulated second (default 15: the encoder's rate)")
    p.add_argument("--start-altitude", type=float, default=1.5,
                   help="start height above the seabed, m (default 1.5: the demonstrations' start)")
    p.add_argument("--push-at", type=float, default=2.0,
                   help="simulated time of the scripted push, s (default 2: mid-approach; past --max-time: none)")
    p.add_argument("--push-force", type=float, default=80.0, help="its sideways force, N (default 80)")
    p.add_argument("--push-moment", type=float, default=45.0, help="its yaw moment, N m (default 45)")
    p.add_argument("--recover-s", type=float, default=10.0,
                   help="the target back in view within this many s of leaving it counts as recovered (default 10)")
    p.add_argument("--truth-detections", action=argparse.BooleanOptionalAction, default=True,
                   help="the fuzzy servo's boxes: ground truth (default) or, with --no-truth-detections, "
                        "the shipped detector on rendered frames")
    p.add_argument("--detector-model", type=Path, default=None, help="detector checkpoint (with --no-truth-detections)")
    p.add_argument("--rules", type=Path, default=None, help="fuzzy rule set (default the shipped rules)")
    p.add_argument("--json", type=Path, default=None, help="write the settings, episodes, summaries and verdict here")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE", help="draw each episode's time to capture (PNG)")
    return p


def _short(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def check_options(args: argparse.Namespace) -> str | None:
    """What is wrong with the options, or None."""
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if args.episodes < 1:
        return "--episodes must be at least 1"
    if not controllers or set(controllers) - {"policy", "fuzzy"}:
        return f"--controllers {args.controllers!r}: use policy, fuzzy or both"
    if not args.max_time > 0 or not 0 < args.camera_hz <= 60 or not args.recover_s > 0:
        return "--max-time and --recover-s must be > 0, --camera-hz in (0, 60]"
    if not 0.3 <= args.start_altitude <= 10.0:
        return "--start-altitude must be between 0.3 and 10 m"
    if "policy" in controllers and not args.model.exists():
        return (f"no policy model at {args.model}: train one with `trepang policy train --data DATASET` "
                f"(see docs/policy.md) and give its best.pt with --model, or copy it to {_short(DEFAULT_MODEL)}")
    return None


def load_policy(args: argparse.Namespace):
    """(runner, encoder, notes) or SystemExit(message) for a model that cannot be used."""
    import numpy as np

    from services.gaze_encoder.features import file_sha256
    from services.gaze_encoder.inference import GazeEncoder
    from services.policy.runner import PolicyRunner
    from shared.checkpoints import CheckpointError

    try:
        runner = PolicyRunner(args.model)
        encoder = GazeEncoder(args.encoder_model)
    except (CheckpointError, FileNotFoundError) as exc:
        raise SystemExit(f"policy eval: {exc}") from exc
    size = encoder.encode(np.zeros((64, 64, 3), np.uint8)).features.shape[0]
    if size != runner.model.cfg.feature_dim:
        raise SystemExit(f"policy eval: {args.model} reads {runner.model.cfg.feature_dim} features, "
                         f"{args.encoder_model} gives {size}")
    notes = []
    trained_on = runner.encoder.get("checkpoint_sha256")
    if trained_on and trained_on != file_sha256(args.encoder_model):
        notes.append(f"the policy was trained on features of another encoder ({runner.encoder.get('model')})")
    return runner, encoder, notes


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = check_options(args)
    if problem:
        print(f"policy eval: {problem}", file=sys.stderr)
        return 2
    import torch

    # One intra-op thread: the encoder's frame takes 36 ms on one core and 500 ms with two threads
    # on a 2-core machine shared with other jobs. Restored after: tests call this in-process.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run(args)
    except SystemExit as exc:       # a model or rule set that cannot be used
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 2
        raise
    finally:
        torch.set_num_threads(threads)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from evaluation.policy import episodes as ep

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    settings = ep.EvalSettings(max_time_s=args.max_time, camera_hz=args.camera_hz, start_altitude_m=args.start_altitude,
                               push=ep.ScriptedPush(at_s=args.push_at, force_n=args.push_force,
                                                    moment_nm=args.push_moment),
                               recover_s=args.recover_s, truth=args.truth_detections)
    flyers, names, notes = {}, {}, []
    if "policy" in controllers:
        runner, encoder, notes = load_policy(args)
        flyers["policy"] = lambda seed: ep.run_policy_episode(seed, runner, encoder, settings)
        names["policy"] = f"{runner.name} on the features of {encoder.name}"
    if "fuzzy" in controllers:
        flyers["fuzzy"], names["fuzzy"] = fuzzy_flyer(args, settings)
    for note in notes:
        print(f"policy eval: note: {note}", file=sys.stderr)
    seeds = list(range(args.seed, args.seed + args.episodes))
    records = {name: [fly(seed) for seed in tqdm(seeds, desc=f"policy eval {name}", unit="episode", file=sys.stderr)]
               for name, fly in flyers.items()}
    summaries = {name: ep.summarise(rows) for name, rows in records.items()}
    verdict = ep.verdict(summaries, args.max_time)
    print(format_report(summaries, verdict, names, settings, seeds))
    if args.json:
        write_json(args.json, args, settings, seeds, names, notes, records, summaries, verdict)
        print(f"results written to {args.json}")
    if args.plot:
        from evaluation.policy.plot import plot_times

        print(f"plot written to {plot_times(records, args.max_time, args.plot)}")
    return 0


def fuzzy_flyer(args: argparse.Namespace, settings):
    from evaluation.policy import episodes as ep
    from services.fuzzy_servo.rules import RuleSet

    try:
        rules = RuleSet.load_or_default(args.rules)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"policy eval: {exc}") from exc
    detect, detector = (None, "truth") if args.truth_detections else _detector(args.detector_model)
    boxes = "ground-truth boxes" if args.truth_detections else f"the detector's boxes ({detector}) on rendered frames"
    name = f"{'the shipped' if args.rules is None else args.rules} rules on {boxes}"
    return (lambda seed: ep.run_fuzzy_episode(seed, settings, rules, detect, detector)), name


def _detector(model: Path | None):
    from evaluation.servo.cli import _detect_fn   # the servo eval's detector on rendered frames

    return _detect_fn(model)


def format_report(summaries: dict, verdict: dict, names: dict, settings, seeds: list[int]) -> str:
    from evaluation.policy.episodes import time_ratio

    push = settings.push
    lines = [f"{name}: {what}" for name, what in names.items()]
    lines.append(f"seeds {seeds[0]}-{seeds[-1]}: start facing an organism {settings.start_altitude_m:g} m above the "
                 f"seabed, currents and random pushes on, scripted push at {push.at_s:g} s ({push.force_n:g} N, "
                 f"{push.moment_nm:g} N m, {push.duration_s:g} s), limit {settings.max_time_s:g} s")
    lines += ["", f"| controller | episodes | captured (<= {settings.max_time_s:g} s) | median time to capture (s) "
              f"| pushes | out of view | recovered (<= {settings.recover_s:g} s) | median time out of view (s) "
              "| captured after the push |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, s in summaries.items():
        lines.append(f"| {name} | {s['episodes']} | {_pct(s['capture_rate'])} | {_num(s['median_time_to_capture_s'])} "
                     f"| {s['pushes']} | {s['out_of_view_pushes']} | {_pct(s['recovery_rate'])} "
                     f"| {_num(s['median_time_out_of_view_s'])} | {_pct(s['capture_after_push_rate'])} |")
    ratio = time_ratio(summaries)
    lines += ["", f"policy / fuzzy median time to capture: {'-' if ratio is None else f'{ratio:.2f}x'}",
              "verdict: " + "; ".join(f"{c['target']}: {_met(c['met'])}" for k, c in verdict.items() if k != "met")
              + f" -> {OVERALL[verdict['met']]}"]
    return "\n".join(lines)


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def _num(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _met(v) -> str:
    return {True: "met", False: "not met", None: "not judged"}[v]


OVERALL = {True: "all targets met", False: "not all targets met", None: "not judged"}


def write_json(path: Path, args, settings, seeds, names, notes, records, summaries, verdict) -> None:
    from dataclasses import asdict

    from evaluation.policy.episodes import time_ratio

    payload = {"seeds": seeds, "settings": asdict(settings), "controllers": names,
               "fuzzy_boxes": "truth" if args.truth_detections else "detector",
               "model": str(args.model), "encoder_model": str(args.encoder_model), "notes": notes,
               "summary": summaries, "time_ratio_policy_over_fuzzy": time_ratio(summaries), "verdict": verdict,
               "episodes": {name: [r.as_dict() for r in rows] for name, rows in records.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2))
