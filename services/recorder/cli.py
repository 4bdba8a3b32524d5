"""``trepang record``, ``trepang replay``, ``trepang export``.

Heavy imports (zenoh, mcap, numpy) happen inside the handlers, so
``trepang --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from shared.cli_options import add_vehicle_id_options

RECORD_HELP = """\
Record bus traffic to an MCAP file that Foxglove opens as it is: one channel per key
expression, JSON messages with their pydantic JSON Schema, camera frames as
foxglove.CompressedImage, logs as foxglove.Log, zstd chunks flushed twice a second.

  trepang record --out run.mcap --duration 60            record everything of the vehicle for 60 s
  trepang record --out cam.mcap --topics camera/** gaze/*  only these (key expressions; * one chunk, ** any)
  trepang record info run.mcap [--json]                    topics, counts, rates, duration
  trepang record repair killed.mcap [--out fixed.mcap]     a file whose recorder was killed, made complete
  trepang record label run.mcap                            its timeline, to find where the phases begin
  trepang record label run.mcap --approach 12 --landing 35 [--labels labels.json]
                                                           write its phases into the export's labels file
  trepang record start [--name N] | stop | status          control the running recorder service
"""


def _bus_settings(args):
    from services.recorder.service import RecorderSettings

    settings = RecorderSettings()
    bus = settings.bus
    if getattr(args, "router", None):
        bus = bus.model_copy(update={"connect": args.router})
    return settings, bus


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _record(args: argparse.Namespace) -> int:
    from services.recorder import keyexpr
    from services.recorder.service import BusRecording, recording_metadata
    from services.recorder.writer import MiB, RecorderConfig, RecorderError
    from shared.bus import BusError, open_bus

    if not args.out:
        print("trepang record: give --out FILE.mcap, or one of: info, start, stop, status "
              "(trepang record --help)", file=sys.stderr)
        return 2
    settings, bus_settings = _bus_settings(args)
    vehicle = args.vehicle or settings.vehicle
    try:
        patterns = [keyexpr.full_pattern(p, vehicle) for p in args.topics or []]
    except ValueError as exc:
        print(f"trepang record: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_bus(bus_settings, vehicle, "recorder_cli")
    except BusError as exc:
        print(f"trepang record: {exc}", file=sys.stderr)
        return 3
    failed = threading.Event()
    config = RecorderConfig(
        path=Path(args.out), overwrite=args.force,
        max_part_bytes=int(args.split_mb * MiB) if args.split_mb else None,
        max_part_duration_s=args.split_s,
        metadata=recording_metadata(vehicle, patterns or [f"trepang/{vehicle}/**"], "trepang record",
                                    {"topics": patterns, "split_mb": args.split_mb, "split_s": args.split_s}))
    recording = BusRecording(bus, config, patterns, on_error=lambda msg: (print(msg, file=sys.stderr),
                                                                          failed.set()))
    stop = _stop_event()
    try:
        recording.start()
    except RecorderError as exc:
        print(f"trepang record: {exc}", file=sys.stderr)
        bus.close()
        return 1
    print(f"recording {', '.join(recording.patterns)} to {args.out} (Ctrl-C stops)", file=sys.stderr)
    started = time.monotonic()
    try:
        while not stop.wait(min(1.0, args.duration) if args.duration else 1.0):
            st = recording.status()
            if not args.quiet:
                print(f"  {time.monotonic() - started:6.1f} s  {st['messages']:8d} messages  "
                      f"{st['bytes_written'] / 1e6:8.2f} MB", file=sys.stderr)
            if failed.is_set() or (args.duration and time.monotonic() - started >= args.duration):
                break
    finally:
        summary = recording.stop()
        bus.close()
    print(json.dumps({k: summary[k] for k in ("files", "messages", "raw", "overflow", "bytes_written",
                                              "duration_s", "error")}))
    return 1 if summary["error"] else 0


def _info(args: argparse.Namespace) -> int:
    from services.recorder.reader import RecordingReadError, dumps_info, format_info, info

    code = 0
    summaries = []
    for path in args.files:
        try:
            summary = info(path)
        except RecordingReadError as exc:
            print(f"trepang record info: {exc}", file=sys.stderr)
            code = 1
            continue
        summaries.append(summary)
        if not args.json:
            print(format_info(summary) + ("\n" if len(args.files) > 1 else ""))
    if args.json:  # one JSON document: an object for one file, a list for several
        print(dumps_info(summaries[0]) if len(args.files) == 1 and summaries else json.dumps(summaries, indent=2))
    return code


def _repair(args: argparse.Namespace) -> int:
    from services.recorder.reader import RecordingReadError, repair

    out = args.out or str(Path(args.file).with_name(Path(args.file).stem + "_repaired.mcap"))
    try:
        result = repair(args.file, out)
    except RecordingReadError as exc:
        print(f"trepang record repair: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0


def _label(args: argparse.Namespace) -> int:
    """``trepang record label``: print the recording's timeline, or write its phase onsets into
    the labels file (exit 2 with the reason on any bad input)."""
    from services.recorder import labels as lab
    from services.recorder.export import ExportError
    from services.recorder.reader import RecordingReadError
    from services.recorder.timeline import format_timeline, read_timeline

    say = lambda text: print(f"trepang record label: {text}", file=sys.stderr)  # noqa: E731
    if (args.approach is None) != (args.landing is None):
        say("give both --approach and --landing (or neither, to print the timeline)")
        return 2
    try:
        timeline = read_timeline(args.files)
    except (RecordingReadError, OSError) as exc:
        say(str(exc))
        return 2
    path = Path(args.labels) if args.labels else lab.default_path(timeline.paths[0])
    try:
        if args.approach is None:
            print(format_timeline(timeline))
            print(_labelled(path, lab.entries_for(path, timeline.name)))
            return 0
        label = lab.make_label(timeline, args.approach, args.landing, args.start, args.end)
        replaced = lab.write_label(path, timeline.name, label)
    except (lab.LabelError, ExportError) as exc:
        say(str(exc))
        return 2
    except OSError as exc:
        say(f"cannot write {path}: {exc.strerror or exc}")
        return 1
    print(f"{path}: {timeline.name} " + _label_text(label.entry(timeline.name))
          + (f" (replaced {replaced} entr{'y' if replaced == 1 else 'ies'})" if replaced else ""))
    return 0


def _label_text(entry: dict) -> str:
    """One labels-file entry in words (its times as the export reads them)."""
    onset = lambda name: "-" if entry.get(name) is None else f"{float(entry[name]):g}"  # noqa: E731
    return (f"episode {float(entry['start_s']):g}-{float(entry['end_s']):g} s, approaching from "
            f"{onset('approaching_s')} s, landing from {onset('landing_s')} s, "
            + ("success" if entry.get("success", True) else "no capture"))


def _labelled(path: Path, entries: list[dict]) -> str:
    """What the labels file already says of the recording, under its timeline."""
    if not entries:
        return f"\nlabels: none in {path}"
    return f"\nlabels in {path}:\n" + "\n".join(f"  {_label_text(e)}" for e in entries)


def _control(args: argparse.Namespace) -> int:
    from shared import topics
    from shared.bus import BusError, open_bus
    from shared.schemas import RecorderRequest

    settings, bus_settings = _bus_settings(args)
    vehicle = args.vehicle or settings.vehicle
    request = RecorderRequest(action=args.record_command, name=getattr(args, "name", None),
                              topics=getattr(args, "topics", None) or [], duration_s=getattr(args, "duration", None))
    try:
        with open_bus(bus_settings, vehicle, "recorder_cli") as bus:
            reply = bus.request(topics.RECORDER_CONTROL, request, timeout_s=5.0)
    except BusError as exc:
        print(f"trepang record {args.record_command}: {exc}", file=sys.stderr)
        return 3
    print(reply.model_dump_json(indent=2))
    return 0 if reply.ok else 1


def _replay(args: argparse.Namespace) -> int:
    from services.recorder.reader import RecordingReadError
    from services.recorder.replay import ReplayOptions, replay
    from shared.bus import BusError, open_bus

    try:
        options = ReplayOptions(speed=args.speed, loop=args.loop, start_s=args.start, topics=(),
                                vehicle=args.vehicle)
    except ValueError as exc:
        print(f"trepang replay: {exc}", file=sys.stderr)
        return 2
    settings, bus_settings = _bus_settings(args)
    if args.topics:
        from services.recorder import keyexpr
        from services.recorder.reader import recording_metadata

        try:
            source_vehicle = recording_metadata(args.files[0]).get("vehicle") or settings.vehicle
            options.topics = tuple(keyexpr.full_pattern(p, source_vehicle) for p in args.topics)
        except (ValueError, RecordingReadError) as exc:
            print(f"trepang replay: {exc}", file=sys.stderr)
            return 2
    try:
        bus = open_bus(bus_settings, args.vehicle or settings.vehicle, "replay")
    except BusError as exc:
        print(f"trepang replay: {exc}", file=sys.stderr)
        return 3
    stop = _stop_event()
    # Let the session learn the routes to the subscribers before the first message goes out.
    stop.wait(args.warmup)
    print(f"replaying {', '.join(args.files)} at x{args.speed:g}" + (" (looped)" if args.loop else "")
          + (f" onto vehicle {args.vehicle}" if args.vehicle else ""), file=sys.stderr)
    try:
        def put(key: str, payload: bytes, attachment: bytes | None) -> None:
            bus.put_raw(key, payload, attachment, block=True)  # replay wants every message, never a drop

        stats = replay(args.files, put, options, stop)
    except RecordingReadError as exc:
        print(f"trepang replay: {exc}", file=sys.stderr)
        return 1
    finally:
        time.sleep(0.2)  # let the last samples leave before the session closes
        bus.close()
    summary = stats.summary()
    if args.report:
        Path(args.report).write_text(json.dumps({**summary, "lateness_ns": list(stats.lateness_ns)}))
    print(json.dumps(summary))
    return 0


def _export(args: argparse.Namespace) -> int:
    from services.recorder.export import ExportError, ExportOptions, export

    try:
        options = ExportOptions(fps=args.fps, test_fraction=args.test_fraction, seed=args.seed, camera=args.camera,
                                labels=Path(args.labels) if args.labels else None,
                                phases=tuple(args.phases), keep_incomplete=args.keep_incomplete,
                                min_episode_s=args.min_episode_s, task=args.task, vehicle=args.vehicle,
                                overwrite=args.overwrite, progress=not args.quiet)
        info = export(args.files, args.out, options)
    except (ExportError, ValueError) as exc:
        print(f"trepang export: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: info[k] for k in ("total_episodes", "total_frames", "fps", "splits")}))
    return 0


def _add_label_parser(rsub) -> None:
    lab = rsub.add_parser(
        "label", help="a recording's timeline, and its phases labelled by hand for the export",
        description="Without --approach and --landing: print the recording's timeline (capture events, pilot "
                    "heave down, gaze/target and detection runs, servo phases; seconds from its first message). "
                    "With them: write the recording's entry in the labels file `trepang export --labels` reads "
                    "(replacing its entries that overlap the episode), for a demonstration no scripted pilot "
                    "labelled. Exit 2 with the reason on bad input.")
    lab.add_argument("files", nargs="+", metavar="RECORDING", help="the recording (its parts, in any order)")
    lab.add_argument("--approach", type=float, metavar="S", help="seconds from the start where the approach begins")
    lab.add_argument("--landing", type=float, metavar="S", help="seconds from the start where the landing begins")
    lab.add_argument("--start", type=float, metavar="S", help="the episode's start (default 0: the recording's)")
    lab.add_argument("--end", type=float, metavar="S",
                     help="the episode's end (default: the first capture after the landing, else the recording's end)")
    lab.add_argument("--labels", metavar="FILE.json",
                     help="the labels file (default: labels.json beside the recording)")
    lab.set_defaults(func=_label)


def register(sub) -> None:
    rec = sub.add_parser("record", help="record bus topics to MCAP (Foxglove-ready); info, start/stop the service",
                         description=RECORD_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    rec.add_argument("--out", metavar="FILE.mcap", help="record in this process to this file")
    rec.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    rec.add_argument("--topics", nargs="+", metavar="PATTERN",
                     help="key expressions to record (camera/**, gaze/*, trepang/*/vehicle/telemetry); default all")
    rec.add_argument("--split-mb", type=float, metavar="MB", help="start a new file part above this size")
    rec.add_argument("--split-s", type=float, metavar="S", help="start a new file part after this long")
    rec.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    add_vehicle_id_options(rec, dest="vehicle")
    rec.add_argument("--router", action="append", metavar="ENDPOINT", help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    rec.add_argument("--quiet", action="store_true", help="no progress lines")
    rec.set_defaults(func=_record, record_command=None)
    rsub = rec.add_subparsers(dest="record_command", metavar="{info,repair,label,start,stop,status}")
    rsub.required = False
    info = rsub.add_parser("info", help="topics, counts, rates, duration of recordings")
    info.add_argument("files", nargs="+", metavar="FILE")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=_info)
    rep = rsub.add_parser("repair", help="rewrite a recording that was not closed (killed) as a complete indexed file")
    rep.add_argument("file", metavar="FILE")
    rep.add_argument("--out", metavar="OUT.mcap", help="default: FILE_repaired.mcap beside it")
    rep.set_defaults(func=_repair)
    _add_label_parser(rsub)
    for action, text in (("start", "start recording in the recorder service"),
                         ("stop", "stop the recorder service's recording"),
                         ("status", "the recorder service's state")):
        p = rsub.add_parser(action, help=text)
        if action == "start":
            p.add_argument("--name", help="file name inside the recorder's directory (default: vehicle and time)")
            p.add_argument("--topics", nargs="+", metavar="PATTERN", help="key expressions (default all)")
            p.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds")
        add_vehicle_id_options(p, dest="vehicle")
        p.add_argument("--router", action="append", metavar="ENDPOINT", help="Zenoh endpoint")
        p.set_defaults(func=_control)

    rep = sub.add_parser("replay", help="republish a recording onto the bus, byte for byte, with its timing",
                         description="Republish recorded messages (exact payload and attachment bytes) with their "
                                     "original relative timing, at a speed factor, once or looped, from an offset, "
                                     "filtered, optionally onto another vehicle id.")
    rep.add_argument("files", nargs="+", metavar="FILE", help="recording(s); parts of one recording in any order")
    rep.add_argument("--speed", type=float, default=1.0, help="time factor (2 = twice as fast)")
    rep.add_argument("--loop", action="store_true", help="start over at the end until Ctrl-C")
    rep.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    rep.add_argument("--topics", nargs="+", metavar="PATTERN", help="only these key expressions")
    add_vehicle_id_options(rep, "publish onto this vehicle id instead of the recorded one", dest="vehicle")
    rep.add_argument("--router", action="append", metavar="ENDPOINT", help="Zenoh endpoint")
    rep.add_argument("--report", metavar="FILE.json", help="write counts and per-message lateness here")
    rep.add_argument("--warmup", type=float, default=0.5, metavar="S",
                     help="wait this long after joining the bus before the first message")
    rep.set_defaults(func=_replay)

    exp = sub.add_parser("export", help="recordings to a training dataset (episodes, phases, train/test split)",
                         description="Export demonstrations to the Trepang dataset format (LeRobot-like layout; "
                                     "docs/recorder.md): frames at --fps with observation.image, observation.depth, "
                                     "observation.gaze, action, phase labels (searching/approaching/landing), "
                                     "episodes split by capture events or a labels file, train/test by episode.")
    exp.add_argument("files", nargs="+", metavar="FILE", help="recordings (parts of one recording are joined)")
    exp.add_argument("--out", required=True, metavar="DIR", help="dataset directory (created; must be empty)")
    exp.add_argument("--fps", type=float, default=33.0, help="frame rate of the aligned frames (paper 000: 33 Hz)")
    exp.add_argument("--test-fraction", type=float, default=0.25, help="episodes held out for test (paper: 3:1)")
    exp.add_argument("--seed", type=int, default=0, help="seed of the episode split")
    exp.add_argument("--camera", choices=["forward", "down"], default="forward")
    exp.add_argument("--labels", metavar="FILE.json", help="hand-made episode and phase boundaries")
    exp.add_argument("--phases", nargs="+", default=["searching", "approaching", "landing"],
                     choices=["searching", "approaching", "landing"], help="phases to keep (paper keeps the last two)")
    exp.add_argument("--keep-incomplete", action="store_true", help="keep the part after the last capture")
    exp.add_argument("--min-episode-s", type=float, default=1.0, help="drop episodes shorter than this")
    exp.add_argument("--task", default="capture the target organism", help="task text for tasks.jsonl")
    add_vehicle_id_options(exp, "vehicle whose streams to export (default: the recorded one)", dest="vehicle")
    exp.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    exp.add_argument("--quiet", action="store_true", help="no progress bars")
    exp.set_defaults(func=_export)
