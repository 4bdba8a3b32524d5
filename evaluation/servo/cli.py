"""``trepang servo`` subcommands: ``tune`` (PSO + Q-learning over simulator episodes
-> a rule set file) and ``eval`` (seeded capture episodes: fixed vs learned rules
vs a proportional IBVS baseline). Heavy imports happen inside the handlers."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EVAL_HELP = """Seeded capture episodes in the in-process simulator (currents and pushes on unless
turned off), each ending at the first capture or after --max-time simulated seconds.
Compares the fixed hand-written rules, the learned rules (--rules, default the shipped
rules/default.json) and a plain proportional image-based visual servo. Reports success
rate, time to capture, RMS pixel error while approaching and roll fluctuation, and says
whether ground-truth boxes (--truth-detections) or the shipped detector's boxes were used."""

TUNE_HELP = """Tune a rule set on seeded simulator episodes: the improved PSO of eq. 15-16 searches
the four per-DOF gains of the rule template (surge, sway, heave, yaw; population 15 as in
the paper) with the episode fitness (capture, time, eq. 18 shaping), then Q-learning
(eq. 20-23) refines every rule's consequents online over --q-episodes more episodes.
Training seeds start at --seed (default 1000) so they never overlap the eval seeds."""


def register(sub: argparse._SubParsersAction) -> None:
    servo = sub.add_parser("servo", help="fuzzy visual servo: tune and evaluate rule sets on the simulator",
                           description="Fuzzy visual servo (paper 002 section IV) tools.")
    ssub = servo.add_subparsers(dest="servo_command", metavar="command", required=True)

    ev = ssub.add_parser("eval", help="capture episodes: fixed vs learned rules vs proportional IBVS",
                         description=EVAL_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ev.add_argument("--episodes", type=int, default=20, help="episodes per controller (default 20)")
    ev.add_argument("--rules", type=Path, default=None, help="learned rule set to evaluate (default: shipped)")
    ev.add_argument("--seed", type=int, default=0, help="first seed; episodes use seed..seed+N-1")
    ev.add_argument("--json", type=Path, default=None, help="write per-episode results and summaries here")
    ev.add_argument("--truth-detections", action="store_true",
                    help="use the simulator's ground-truth boxes instead of rendering + the shipped detector")
    ev.add_argument("--detector-model", type=Path, default=None, help="detector checkpoint (default: shipped)")
    ev.add_argument("--max-time", type=float, default=60.0, help="simulated seconds per episode (default 60)")
    ev.add_argument("--min-score", type=float, default=None,
                    help="score a box needs to become the target (default the controller's)")
    ev.add_argument("--track-score", type=float, default=None,
                    help="score that keeps an acquired target tracked (hysteresis; default the controller's)")
    ev.add_argument("--captures", type=int, default=1,
                    help="captures that end an episode (default 1; more measure the search between captures, "
                         "like the stack demo's 3 in a net cage; success and time refer to the last)")
    ev.add_argument("--start-altitude", type=float, default=1.5,
                    help="start height above the seabed, m (default 1.5; the demo cruises ~3.5 m up)")
    ev.add_argument("--control-hz", type=float, default=10.0, help="control (and detection) rate, simulated Hz")
    ev.add_argument("--no-currents", action="store_true", help="turn the water current off")
    ev.add_argument("--no-pushes", action="store_true", help="turn the random pushes off")
    ev.add_argument("--no-dvl", action="store_true",
                    help="no DVL (paper 002's vehicle): no position estimate, no altitude; the search dead-reckons")
    ev.add_argument("--search-altitude", type=float, default=None,
                    help="height above the seabed the search holds, m (default the controller's)")
    ev.add_argument("--plot", type=Path, default=None, metavar="DIR",
                    help="draw each episode's search from above (area, tracks, sightings, captures) as DIR/*.png")
    ev.add_argument("--controllers", default="fixed,learned,proportional",
                    help="comma list of fixed, learned, learned+q (learning online), proportional")
    ev.set_defaults(func=_eval)

    tu = ssub.add_parser("tune", help="PSO + Q-learning over simulator episodes -> rule set file",
                         description=TUNE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    tu.add_argument("--out", type=Path, default=Path("servo_rules.json"), help="rule set file to write")
    tu.add_argument("--population", type=int, default=15, help="PSO particles (paper: 15)")
    tu.add_argument("--iterations", type=int, default=6, help="PSO iterations")
    tu.add_argument("--episodes-per-particle", type=int, default=2, help="episodes per fitness evaluation")
    tu.add_argument("--q-episodes", type=int, default=12, help="Q-learning refinement episodes after PSO")
    tu.add_argument("--seed", type=int, default=1000, help="first training seed")
    tu.add_argument("--max-time", type=float, default=60.0, help="simulated seconds per episode")
    tu.add_argument("--truth-detections", action="store_true", default=True,
                    help="tune on ground-truth boxes (the default: rendering + detection is far slower)")
    tu.set_defaults(func=_tune)


def _detect_fn(model: Path | None):
    import cv2

    from services.detector.inference import DEFAULT_MODEL, CheckpointError, Detector
    from shared.schemas import BoundingBox

    import torch

    torch.set_num_threads(1)  # one core: the simulator renders on the other
    path = model or DEFAULT_MODEL
    try:
        detector = Detector(path, device="cpu")
    except CheckpointError as exc:
        raise SystemExit(f"servo eval: the detector is not available ({exc}); "
                         "run with --truth-detections to use ground-truth boxes") from exc

    def detect(image_bgr):
        pred = detector.predict(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB))
        return [BoundingBox(x_min=float(b[0]), y_min=float(b[1]), x_max=float(b[2]), y_max=float(b[3]),
                            label=detector.classes[int(l)], score=float(min(1.0, max(0.0, s))))
                for b, s, l in zip(pred.boxes, pred.scores, pred.labels)]

    return detect, detector.name


def _policies(names: list[str], rules_path: Path | None):
    from services.fuzzy_servo.controller import FuzzyPolicy, ProportionalPolicy
    from services.fuzzy_servo.rules import RuleSet, fixed_rules

    makers = {}
    for name in names:
        if name == "fixed":
            makers[name] = lambda: FuzzyPolicy(fixed_rules())
        elif name == "learned":
            learned = RuleSet.load_or_default(rules_path)
            makers[name] = lambda learned=learned: FuzzyPolicy(learned)
        elif name == "learned+q":
            learned = RuleSet.load_or_default(rules_path)
            makers[name] = lambda learned=learned: FuzzyPolicy(learned, learning=True, seed=0)
        elif name == "proportional":
            makers[name] = ProportionalPolicy
        else:
            raise SystemExit(f"unknown controller {name!r}: use fixed, learned, learned+q, proportional")
    return makers


def format_table(summaries: dict[str, dict], detections: str, max_time_s: float, captures: int) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = [f"detections: {detections}",
             f"| controller | episodes | success ({captures} capture{'s' if captures > 1 else ''} <= {max_time_s:g} s) "
             f"| mean time to {'capture' if captures == 1 else f'capture {captures}'} (s) "
             "| RMS pixel error approaching | roll std (deg) |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, s in summaries.items():
        lines.append(f"| {name} | {s['episodes']} | {100 * s['success_rate']:.0f} % | "
                     f"{f(s['mean_time_to_capture_s'], '.1f')} | {f(s['rms_px_approach'], '.0f')} | "
                     f"{f(s['roll_std_deg'], '.2f')} |")
    return "\n".join(lines)


def _eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from evaluation.servo.episodes import EpisodeSettings, run_episode, summarise

    if args.episodes < 1:
        print("servo eval: --episodes must be at least 1", file=sys.stderr)
        return 2
    if args.captures < 1:
        print("servo eval: --captures must be at least 1", file=sys.stderr)
        return 2
    if not 0.3 <= args.start_altitude <= 10.0:
        print("servo eval: --start-altitude must be between 0.3 and 10 m", file=sys.stderr)
        return 2
    try:
        makers = _policies([n.strip() for n in args.controllers.split(",") if n.strip()], args.rules)
    except (FileNotFoundError, ValueError) as exc:
        print(f"servo eval: {exc}", file=sys.stderr)
        return 2
    detect, detector_name = (None, "truth") if args.truth_detections else _detect_fn(args.detector_model)
    settings = EpisodeSettings(max_time_s=args.max_time, currents=not args.no_currents, pushes=not args.no_pushes,
                               truth=args.truth_detections, control_hz=args.control_hz,
                               captures=args.captures, start_altitude_m=args.start_altitude, dvl=not args.no_dvl)
    from services.fuzzy_servo.controller import ServoConfig

    from services.fuzzy_servo.search import SearchConfig

    search = SearchConfig() if args.search_altitude is None else SearchConfig(search_altitude_m=args.search_altitude)
    servo_config = ServoConfig(search=search, **{name: value for name, value in
                                                 (("min_score", args.min_score), ("track_score", args.track_score))
                                                 if value is not None})
    seeds = list(range(args.seed, args.seed + args.episodes))
    results, summaries = {}, {}
    for name, make in makers.items():
        rows = []
        for seed in tqdm(seeds, desc=f"eval {name}", unit="episode", file=sys.stderr):
            result = run_episode(seed, make(), settings, servo_config=servo_config, detect=detect,
                                 detector_name=detector_name, trace=args.plot is not None)
            if args.plot is not None:
                _plot(args.plot, name, result, settings)
            rows.append(result)
        results[name] = rows
        summaries[name] = summarise(rows)
    detections = "ground-truth boxes (--truth-detections)" if args.truth_detections else \
        f"the {'chosen' if args.detector_model else 'shipped'} detector ({detector_name}) on rendered frames"
    print(format_table(summaries, detections, args.max_time, args.captures))
    if args.json:
        payload = {"detections": "truth" if args.truth_detections else detector_name, "seeds": seeds,
                   "max_time_s": args.max_time, "captures": args.captures,
                   "start_altitude_m": args.start_altitude, "currents": not args.no_currents, "pushes": not args.no_pushes,
                   "dvl": not args.no_dvl,
                   "summary": summaries, "episodes": {k: [r.as_dict() for r in v] for k, v in results.items()}}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2))
        print(f"results written to {args.json}")
    return 0


def _plot(directory: Path, name: str, result, settings) -> None:
    from evaluation.servo.plot import plot_search

    trace, result.trace = result.trace, None   # the JSON keeps the metrics, the PNG the trace
    times = ", ".join(f"{t:.0f}" for t in result.capture_times_s) or "none"
    title = (f"seed {result.seed}, {name}, {'DVL' if settings.dvl else 'no DVL'}, {result.detections} boxes: "
             f"{result.captures} capture(s) at {times} s")
    plot_search(trace, directory / f"search_{name.replace('+', '_')}_seed{result.seed}.png", title)


def _tune(args: argparse.Namespace) -> int:
    from evaluation.servo.tuning import tune

    rules, report = tune(population=args.population, iterations=args.iterations,
                         episodes_per_particle=args.episodes_per_particle, q_episodes=args.q_episodes,
                         first_seed=args.seed, max_time_s=args.max_time, progress=True)
    rules.save(args.out)
    print(json.dumps(report, indent=2))
    print(f"rule set {rules.name!r} written to {args.out}")
    return 0
