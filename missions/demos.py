"""``trepang gaze demos``: record gaze demonstrations on seeded scenes, then export a dataset.

Paper 000 trains its gaze model from demonstrations: a pilot flies the ROV to a sea cucumber
(search, approach, landing) while a Tobii records the pilot's gaze. Here the pilot is
:mod:`missions.scripted_pilot` (its eyes are the simulator's truth boxes, its hands pilot
commands through the control plane's API) and the eyes the gaze tracker's simulated operator.

Per episode ``i`` (simulator scene seed ``seed + i``, the operator's seed too), the stack is
started afresh (simulator, vehicle gateway, control plane, recorder, gaze tracker: a new
scene needs a new simulator, and a fresh stack leaves nothing of the last episode behind),
and through the API: arm, hybrid mode at the start depth, start recording
(``POST /api/v1/recording/start``), the scripted pilot at 10 Hz of simulated time
(``PUT /api/v1/pilot``; the descent as ``PUT /api/v1/mode`` hybrid with a new depth), until a
``capture/event`` or ``--time-limit`` simulated seconds; stop recording, disarm. While it
approaches, the pilot publishes the box it approaches on ``gaze/target`` (SelectedTarget,
``reason`` = its phase): the simulated operator attends to it (the gaze tracker reads it
when no servo approaches), and the export labels the phases by it.

No servo or detector runs: the actions in the recording are the pilot's (``cmd/pilot``), the
phases the pilot's. After the episodes, ``trepang export`` (a process: missions import no
service) writes the dataset, with a labels file made from the recordings: an episode runs
from the recording's start to its capture event (or its end: ``success`` false), is
*approaching* from the first ``gaze/target`` and *landing* from the first one whose reason is
``landing``.

``trepang gaze demos``: a gaze command for the user, so it sits in the gaze group, which the
gaze tracker registers (``services/gaze_tracker/cli.py``); a service may not import missions
(they are clients of the stack, not parts of it), so that entry runs this module as a process,
and ``shared/cli.py`` hands ``trepang gaze demos ...`` straight to :func:`main` (as it hands
``trepang router ...`` to the router: argparse's REMAINDER drops a first word that is an option).

Pushes (``--pushes``, ``--push-rate`` per simulated minute, default the simulator's 2): paper 000
pushed its ROV with a rod during some demonstrations, so that they hold recoveries. The option
turns on the simulator's random pushes (``TREPANG_SIMULATOR_PUSHES``,
``TREPANG_SIMULATOR_PUSH_RATE_PER_MIN`` in the stack's environment, which the recording's metadata
keeps too); each episode's line and ``episodes.json`` say whether they were on and at what rate.
A push that takes the target out of the picture is the scripted pilot's lost target: it waits
``lost_s``, then searches again (from a landing it backs off and climbs first) and approaches
what it finds.

Time: limits count simulated seconds (the vehicle clock in the telemetry, as ``make demo``);
only the start-up is waited on the host clock. A scene where the pilot does not capture in
time is a failed episode, reported and exported with ``success: false``, not a crash.
"""

from __future__ import annotations

import argparse
import json
import secrets
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from missions.demo import STALL_LIMIT_S, Mission, PhaseFailed, hold_sticks, phase_arm, phase_stack, wait_for
from missions.scripted_pilot import Phase, PilotAction, ScriptedPilot, SeenBox
from shared.launcher import Launcher, _speedup, free_port
from shared.registry import discover

NEEDED = ["simulator", "vehicle_gateway", "control_plane", "recorder", "gaze_tracker"]
STACK_ENV = {
    "TREPANG_VEHICLE_GATEWAY_WATER": "sea",
    "TREPANG_GAZE_TRACKER_SOURCE": "sim",
}
PILOT_PERIOD_S = 0.1          # simulated seconds between pilot commands (10 Hz)
DEFAULT_TIME_LIMIT_S = 150.0  # simulated seconds per episode
SETTLE_S = 20.0               # simulated seconds for the hybrid hold to settle at the start depth
CAPTURED_HOLD_S = 1.0         # sticks centred after the capture, recorded, before the recording stops
ALTITUDE_SENSOR_BELOW_CENTER_M = 0.127   # the DVL under the frame (its altitude is from there)
VEHICLE = "demos"
LINK_WAIT_S = STALL_LIMIT_S   # host seconds the pilot waits for a link that dropped (the demo's clock-stall limit)
# The simulator's own default for push_rate_per_min (missions import no service; a test keeps the two equal).
SIMULATOR_PUSH_RATE_PER_MIN = 2.0


@dataclass
class EpisodeResult:
    index: int
    seed: int
    captured: bool = False
    label: str = ""
    target_captured: bool = False         # the organism captured is the one approached (not a neighbour)
    sim_s: float = 0.0
    wall_s: float = 0.0
    samples: int = 0
    maps: int = 0
    pilot_commands: int = 0
    phases: dict[str, float] = field(default_factory=dict)
    recording: str = ""
    error: str = ""
    resumes: int = 0                      # hybrid re-entered after the gateway left it
    pushes: bool = False                  # the simulator's random pushes were on (paper 000's rod pushes)
    push_rate_per_min: float = 0.0        # their mean rate per simulated minute (0 when off)
    stalled_since: float | None = None    # host time the telemetry went stale (none: fresh)

    def line(self) -> str:
        what = (f"captured {self.label}" + ("" if self.target_captured else " (a neighbour of the target)")
                if self.captured else f"not captured ({self.error or 'time limit'})")
        where = ", ".join(f"{k} {v:.0f} s" for k, v in self.phases.items())
        return (f"[demos] episode {self.index} (seed {self.seed}): {what}; {self.sim_s:.1f} s simulated, "
                f"{self.wall_s:.1f} s wall; {self.samples} gaze samples, {self.maps} maps, "
                f"{self.pilot_commands} pilot commands" + (f"; {where}" if where else "")
                + (f"; hybrid re-entered {self.resumes}x" if self.resumes else "")
                + (f"; pushes {self.push_rate_per_min:g}/min" if self.pushes else ""))


def seen_boxes(truth, width: int, height: int) -> list[SeenBox]:
    return [SeenBox(b.x_min / width, b.y_min / height, b.x_max / width, b.y_max / height, b.label, b.object_id)
            for b in truth.boxes]


def seabed_depth(m: Mission, wait_s: float = 10.0) -> float:
    """The seabed's depth from the DVL's altitude (waiting for one: the autopilot reports none
    until its origin is set), as a pilot reads it off the altitude display."""
    deadline = m.sim_now() + wait_s
    while m.sim_now() < deadline:
        t = m.tele()
        if t.altitude_m is not None and t.altitude_m > 0.3 and t.depth_m is not None:
            return t.depth_m + ALTITUDE_SENSOR_BELOW_CENTER_M + t.altitude_m
        m.pause(0.2)
    raise PhaseFailed(f"no altitude from the DVL in {wait_s:.0f} s: the pilot cannot tell the seabed's depth")


def wait_alive(m: Mission, names: list[str], timeout_s: float = 40.0) -> None:
    """Start-up (host time): the services the episode records with are up on the bus."""
    deadline, alive = time.monotonic() + timeout_s, set()
    while time.monotonic() < deadline:
        alive = {s["service"] for s in m.ok("GET", "status")["services"]}
        if set(names) <= alive:
            return
        time.sleep(0.3)
    raise PhaseFailed(f"{', '.join(sorted(set(names) - alive))} not up in {timeout_s:.0f} s")


def start_recording(m: Mission, name: str, timeout_s: float = 30.0) -> str:
    """``POST recording/start``, again while the control plane does not see the recorder yet
    (503: its liveliness check is short, and misses a recorder on a loaded machine; 504: no answer)."""
    deadline = time.monotonic() + timeout_s
    while True:
        status, reply = m.call("POST", "recording/start", {"name": name})
        if status == 200:
            return reply["status"]["path"]
        if status not in (503, 504) or time.monotonic() > deadline:
            raise PhaseFailed(f"POST /api/v1/recording/start -> {status}: {reply.get('detail', reply)}")
        time.sleep(0.5)


def enter_hybrid(m: Mission, depth_m: float) -> None:
    m.ok("PUT", "mode", {"mode": "hybrid", "depth_m": round(depth_m, 2)})


class PilotEyes:
    """What the pilot sees: the newest truth boxes, the picture's size, the captures."""

    def __init__(self, bus, topics) -> None:
        self.lock = threading.Lock()
        self.size: tuple[int, int] | None = None
        self.captures: list[tuple[str, int | None]] = []   # label, object id
        self.counts = {"samples": 0, "maps": 0}
        self.truth = bus.latest(topics.SIM_TRUTH)
        bus.subscribe(topics.CAMERA_FORWARD, self._on_frame)
        bus.subscribe(topics.CAPTURE, self._on_capture)
        bus.subscribe(topics.GAZE_SAMPLE, lambda _m: self._count("samples"))
        bus.subscribe(topics.GAZE_MAP, lambda _m: self._count("maps"))

    def _on_frame(self, header, _jpeg=None) -> None:
        self.size = (header.width, header.height)

    def _on_capture(self, event) -> None:
        with self.lock:
            self.captures.append((event.label, event.object_id))

    def _count(self, name: str) -> None:
        with self.lock:
            self.counts[name] += 1


def vehicle_state(m: Mission, result: EpisodeResult):
    """The telemetry, or None after a short wait while it is stale or the link is down (a
    simulator that stalls on a loaded machine); PhaseFailed once the stall outlasts
    LINK_WAIT_S of host time."""
    value, age = m.telemetry.get_with_age()
    if value is not None and age <= 2.0 and value.link.value == "up":
        result.stalled_since = None
        return value
    result.stalled_since = result.stalled_since or time.monotonic()
    if time.monotonic() - result.stalled_since > LINK_WAIT_S:
        raise PhaseFailed(f"no telemetry with the vehicle link up for {LINK_WAIT_S:.0f} s")
    time.sleep(0.2)
    return None


def fly_episode(m: Mission, eyes: PilotEyes, target_pub, time_limit_s: float, result: EpisodeResult,
                verbose: bool = False) -> None:
    """The scripted pilot until a capture or the time limit (simulated seconds)."""
    from shared.schemas import BoundingBox, SelectedTarget

    seabed = seabed_depth(m)
    pilot = ScriptedPilot()
    began = m.sim_now()
    last_tick, setpoint, pilot_phase = began, None, None
    captured_before = len(eyes.captures)
    last_said, last_resume = began - 10.0, 0.0
    while True:
        now = m.sim_now()
        result.phases[pilot.phase.value] = result.phases.get(pilot.phase.value, 0.0) + (now - last_tick)
        last_tick = now
        captured = len(eyes.captures) > captured_before
        if captured:
            result.captured = True
            result.label, object_id = eyes.captures[captured_before]
            result.target_captured = object_id is not None and object_id == pilot.target_id
            return
        if now - began > time_limit_s:
            result.error = f"no capture in {time_limit_s:.0f} s (last phase {pilot.phase.value})"
            return
        tele = vehicle_state(m, result)
        if tele is None:
            continue
        if tele.mode != "hybrid" and time.monotonic() - last_resume > 2.0:
            # the gateway left hybrid (a link lost on a loaded machine): back in once the link is up
            last_resume = time.monotonic()
            result.resumes += 1
            enter_hybrid(m, setpoint if setpoint is not None else tele.depth_m)
        truth, size = eyes.truth.get(), eyes.size
        boxes = seen_boxes(truth, *size) if truth is not None and size is not None else []
        act: PilotAction = pilot.step(now - began, boxes, tele.depth_m, seabed)
        if verbose and (now - last_said >= 5.0 or act.phase is not pilot_phase):
            last_said, pilot_phase = now, act.phase
            box = f", box at ({act.target.u:.2f}, {act.target.v:.2f})" if act.target is not None else ""
            m.say(f"  {act.phase.value}: depth {tele.depth_m:.2f} m (seabed {seabed:.2f} m, capture depth "
                  f"{pilot.capture_depth(seabed):.2f} m), {len(boxes)} boxes{box}, sticks surge {act.surge:+.2f} "
                  f"yaw {act.yaw:+.2f} heave {act.heave:+.2f}, pump {'on' if act.pump else 'off'}")
        if act.depth_setpoint_m is not None and act.depth_setpoint_m != setpoint:
            setpoint = act.depth_setpoint_m
            enter_hybrid(m, setpoint)
        m.ok("PUT", "pilot", {"surge": act.surge, "yaw": act.yaw, "heave": act.heave, "pump": act.pump})
        result.pilot_commands += 1
        if act.target is not None and truth is not None and size is not None:
            w, h = size
            t = act.target
            target_pub.put(SelectedTarget(
                image_seq=truth.image_seq or 0, reason="approach" if act.phase is Phase.approach else "landing",
                box=BoundingBox(x_min=t.u_min * w, y_min=t.v_min * h, x_max=t.u_max * w, y_max=t.v_max * h,
                                label=t.label, object_id=t.object_id)))
        m.pause(PILOT_PERIOD_S)


def push_rate(args) -> float:
    """The pushes' mean rate per simulated minute for these options (0 when pushes are off)."""
    if not args.pushes:
        return 0.0
    return SIMULATOR_PUSH_RATE_PER_MIN if args.push_rate is None else args.push_rate


def push_env(args) -> dict[str, str]:
    """The simulator's push settings for these options, as the stack's environment."""
    env = {"TREPANG_SIMULATOR_PUSHES": "true" if args.pushes else "false"}
    if args.pushes:
        env["TREPANG_SIMULATOR_PUSH_RATE_PER_MIN"] = f"{push_rate(args):g}"
    return env


def stack_env(args, seed: int, port: int, mavlink_port: int, token: str, state_dir: str) -> dict[str, str]:
    """The environment one episode's stack starts with: its scene seed, its own ports, token and
    state folder (nothing shared with another episode), and the simulator's pushes."""
    return {**STACK_ENV, **push_env(args),
            "TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": token,
            "TREPANG_STATE_DIR": state_dir,
            "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink_port}"]),
            "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink_port}",
            "TREPANG_SIMULATOR_SEED": str(seed), "TREPANG_GAZE_TRACKER_SEED": str(seed)}


def run_episode(index: int, seed: int, args, out_dir: Path) -> EpisodeResult:
    from shared import topics
    from shared.bus import open_bus
    from shared.settings import BusSettings

    result = EpisodeResult(index, seed, pushes=args.pushes, push_rate_per_min=push_rate(args))
    started = time.monotonic()
    port, mavlink_port = free_port(), free_port()
    router = f"tcp/127.0.0.1:{free_port()}"
    token = secrets.token_urlsafe(24)
    state_dir = tempfile.mkdtemp(prefix="trepang-demos-")
    env = stack_env(args, seed, port, mavlink_port, token, state_dir)
    specs = discover()
    launcher = Launcher([specs[n] for n in NEEDED], router, env=env, vehicle=VEHICLE, quiet=True,
                        speedup=args.speedup)
    bus = m = None
    recording = None
    try:
        launcher.start()
        bus = open_bus(BusSettings(connect=[router]), VEHICLE, "demos")
        m = Mission(launcher, f"http://127.0.0.1:{port}", token, bus, timeout_s=1e9, seed=seed, speedup=args.speedup)
        m.telemetry = bus.latest(topics.TELEMETRY)
        bus.subscribe(topics.TELEMETRY, m.on_telemetry)
        eyes = PilotEyes(bus, topics)
        target_pub = bus.publisher(topics.GAZE_TARGET)
        phase_stack(m)
        wait_alive(m, ["recorder", "gaze_tracker"])
        phase_arm(m)
        start_depth = m.tele().depth_m
        enter_hybrid(m, start_depth)
        wait_for(m, lambda: m.tele().mode == "hybrid", 3.0, "the gateway to follow the mode to hybrid")
        wait_for(m, lambda: eyes.size is not None and eyes.truth.get() is not None, SETTLE_S,
                 "the camera and the simulator's truth")
        recording = start_recording(m, f"episode-{index:03d}.mcap")
        counted = dict(eyes.counts)
        sim_started = m.sim_now()
        try:
            fly_episode(m, eyes, target_pub, args.time_limit, result, args.verbose)
            if result.captured:
                hold_sticks(m, CAPTURED_HOLD_S)
        finally:
            result.sim_s = (m.clock.now() or sim_started) - sim_started
            result.samples = eyes.counts["samples"] - counted["samples"]
            result.maps = eyes.counts["maps"] - counted["maps"]
    except PhaseFailed as exc:
        result.error = str(exc)
    except Exception as exc:  # a broken episode is reported; the next scene still flies
        result.error = f"{type(exc).__name__}: {exc}"
    finally:
        if m is not None:
            for method, path in (("POST", "recording/stop"), ("POST", "disarm")):
                try:
                    m.call(method, path, timeout=5.0)
                except Exception as exc:
                    result.error = result.error or f"{path}: {exc}"
        if bus is not None:
            bus.close()
        launcher.stop()
        if recording and Path(recording).exists():
            kept = out_dir / f"episode-{index:03d}.mcap"
            shutil.copy2(recording, kept)
            result.recording = str(kept)
        shutil.rmtree(state_dir, ignore_errors=True)
    result.wall_s = time.monotonic() - started
    return result


def episode_labels(path: Path, success: bool) -> dict[str, Any] | None:
    """The export's labels for one recording, from the times of its own messages: the start,
    the first ``gaze/target`` (approaching), the first with reason ``landing``, the capture."""
    from mcap.reader import make_reader

    first = last = approach = landing = capture = None
    with open(path, "rb") as handle:
        for _schema, channel, message in make_reader(handle).iter_messages(log_time_order=True):
            t = message.log_time
            first = t if first is None else first
            last = t
            if channel.topic.endswith("/gaze/target"):
                approach = approach or t
                if landing is None and json.loads(message.data).get("reason") == "landing":
                    landing = t
            elif channel.topic.endswith("/capture/event") and capture is None:
                capture = t
    if first is None:
        return None
    end = capture if capture is not None else last
    seconds = lambda t: round(max(0.0, (min(t, end) - first) / 1e9), 3)  # noqa: E731
    row = {"file": path.name, "start_s": 0.0, "end_s": seconds(end), "success": success and capture is not None,
           # no approach at all: all of it searching
           "approaching_s": seconds(approach) if approach is not None else seconds(end)}
    if landing is not None:
        row["landing_s"] = seconds(landing)
    return row if row["end_s"] > 0 else None


def export(results: list[EpisodeResult], out_dir: Path, dataset: Path) -> tuple[int, str]:
    recorded = [r for r in results if r.recording]
    rows = [row for r in recorded if (row := episode_labels(Path(r.recording), r.captured)) is not None]
    if not rows:
        return 1, "nothing recorded to export"
    labels = out_dir / "labels.json"
    labels.write_text(json.dumps({"version": 1, "episodes": rows}, indent=1))
    files = [str(out_dir / row["file"]) for row in rows]
    proc = subprocess.run([sys.executable, "-m", "shared.cli", "export", *files, "--out", str(dataset),
                           "--labels", str(labels), "--quiet", "--task", "land on the sea cucumber"],
                          capture_output=True, text=True)
    return proc.returncode, (proc.stdout + proc.stderr).strip()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trepang gaze demos",
        description="Record gaze demonstrations: on seeded simulator scenes a scripted pilot flies search, "
                    "approach and landing on an organism while the gaze tracker's simulated operator watches "
                    "the picture; one MCAP per episode, then `trepang export` of them into a dataset with "
                    "observation.gaze_map (paper 000's demonstrations; docs/gaze_tracker.md).")
    parser.add_argument("--episodes", type=int, required=True, help="how many demonstrations to record")
    parser.add_argument("--seed", type=int, default=0, help="episode i flies the scene of seed S + i (default 0)")
    parser.add_argument("--out", type=Path, help="folder for the recordings (default runs/gaze-demos-<time>/)")
    parser.add_argument("--export", type=Path, help="dataset folder (default OUT/dataset; created, must be empty)")
    parser.add_argument("--no-export", action="store_true", help="record only")
    parser.add_argument("--speedup", type=_speedup, default=1.0, metavar="X",
                        help="run the stack X times faster than real time (where the CPU allows)")
    parser.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT_S, metavar="S",
                        help=f"simulated seconds per episode before it counts as failed (default {DEFAULT_TIME_LIMIT_S:.0f})")
    parser.add_argument("--pushes", action="store_true",
                        help="the simulator's random pushes, like paper 000's rod pushes: the demonstrations "
                             "hold recoveries")
    parser.add_argument("--push-rate", type=_rate, metavar="PER_MIN",
                        help=f"mean pushes per simulated minute, with --pushes (default the simulator's, "
                             f"{SIMULATOR_PUSH_RATE_PER_MIN:g})")
    parser.add_argument("--verbose", action="store_true", help="the pilot's phase, depth and sticks as it flies")
    return parser


def _rate(text: str) -> float:
    """argparse type of --push-rate: a finite number, 0 or more."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be 0 or more per minute, not {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        print("[demos] --episodes must be 1 or more", file=sys.stderr)
        return 2
    if args.push_rate is not None and not args.pushes:
        print("[demos] --push-rate sets the rate of --pushes: give --pushes too", file=sys.stderr)
        return 2
    missing = [name for name in NEEDED if name not in discover()]
    if missing:
        print(f"[demos] cannot fly: {', '.join(missing)} not installed", file=sys.stderr)
        return 2
    out_dir = args.out or Path("runs") / time.strftime("gaze-demos-%Y%m%d-%H%M%S")
    dataset = args.export or out_dir / "dataset"
    if not args.no_export and dataset.exists() and any(dataset.iterdir()):
        print(f"[demos] {dataset} exists and is not empty: name another --export", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"[demos] {args.episodes} episode(s), seeds {args.seed}..{args.seed + args.episodes - 1}, "
          f"speedup {args.speedup:g}, pushes " + (f"{push_rate(args):g}/min" if args.pushes else "off")
          + f", into {out_dir}", flush=True)
    results = []
    try:
        for i in range(args.episodes):
            result = run_episode(i, args.seed + i, args, out_dir)
            results.append(result)
            print(result.line(), flush=True)
    except KeyboardInterrupt:
        print("[demos] interrupted", file=sys.stderr)
    captured = sum(r.captured for r in results)
    (out_dir / "episodes.json").write_text(json.dumps(
        [{k: v for k, v in r.__dict__.items() if k != "stalled_since"} for r in results], indent=1))
    print(f"[demos] {captured} of {len(results)} captured"
          + (f" with pushes {push_rate(args):g}/min" if args.pushes else "") + f"; recordings in {out_dir}", flush=True)
    if args.no_export or not results:
        return 0 if results else 1
    rc, text = export(results, out_dir, dataset)
    print(f"[demos] export to {dataset}: {'done' if rc == 0 else 'FAILED'}" + (f"\n{text}" if text else ""), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
