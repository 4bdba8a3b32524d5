"""Simulator service: wires the runner (world + ArduSub MAVLink + cameras) to the bus.

Publishes camera frames (JPEG payload, ImageHeader attached) on ``camera/forward``
(and ``camera/down`` with ``--down-camera``), ground truth on ``sim/truth`` (evaluation
only: no service may use it for control), organism captures on ``capture/event`` and
each new contact of the hull with a net wall or the seabed on ``sim/contact``.
The vehicle itself is controlled only over MAVLink, like a real ArduSub.

With ``lockstep`` it reads the answers to its frames (``detector/detections`` by default,
their ``image_stamp_ns``) and never runs more than ``lockstep_lead_s`` of simulated time
ahead of the newest one (see :mod:`.lockstep`).

Run: ``python -m services.simulator.service [simulator options] [service options]``
or ``trepang sim ...``. Where no Zenoh router answers, the vehicle serves MAVLink all the
same, says "bus off: ...", and joins a router started later (see :mod:`shared.runtime`);
``--no-bus`` runs the MAVLink vehicle without Zenoh at all.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from typing import Any, Callable, ClassVar

from pydantic import Field, field_validator, model_validator

from shared import topics
from shared.runtime import Service, run_service
from shared.schemas import BoundingBox, CaptureEvent, ImageHeader, SimContact, SimTruth
from shared.settings import ServiceSettings
from services.simulator.ardusub_link import ARDUSUB_BOOT_BANNER
from services.simulator.autopilot import FLYABLE_MODES
from services.simulator.runner import RunnerOptions, Sinks, SimulatorRunner
from services.simulator.scene import SceneConfig
from services.simulator.transport import DEFAULT_ENDPOINT, Endpoint, EndpointError
from services.simulator.world import WorldConfig, seabed_depth_for, start_depth_for


class SimulatorSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "simulator"

    seed: int = Field(0, description="scene and noise seed: the same seed gives the same scene")
    speedup: float = Field(1.0, ge=0.0, description="simulated seconds per wall second (0: as fast as possible)")
    mavlink: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT],
                               description="MAVLink endpoints: tcp:HOST:PORT, udp:HOST:PORT, udpout:HOST:PORT")
    camera: bool = Field(True, description="render and publish the forward camera")
    camera_hz: float = Field(30.0, gt=0.0, le=120.0, description="camera frame rate, simulated Hz")
    down_camera: bool = Field(False, description="also render the downward camera at the suction pipe")
    frame: str = Field("heavy", pattern="^(heavy|standard)$", description="heavy (8 thrusters) or standard (6)")
    currents: bool = Field(True, description="water current (constant + slow random walk)")
    pushes: bool = Field(False, description="random impulsive pushes (the rod pushes of paper 000)")
    push_rate_per_min: float = Field(2.0, ge=0.0, description="mean pushes per simulated minute")
    jpeg_quality: int = Field(85, ge=10, le=100)
    start_near: str | None = Field(None, pattern="^(facing|over)$",
                                   description="start facing (camera on it) or over (pipe above) an organism")
    start_altitude_m: float = Field(1.5, gt=0.0, description="start height above the seabed")
    start_depth_m: float | None = Field(None, ge=0.0, description=(
        "start depth instead of start_altitude_m (give one of them)"))
    seabed_depth_m: float | None = Field(None, ge=0.5, le=100.0, description=(
        "seabed depth (the BlueROV2 is rated to 100 m); None: drawn from the seed, 4-8 m"))
    cage_size_m: float = Field(15.0, ge=3.0, le=30.0, description=(
        "side of the square net cage (paper 002's URPC cage: 15 m); its walls are solid"))
    dvl: bool = Field(True, description=(
        "a Water Linked A50-like DVL: the autopilot dead-reckons a position (LOCAL_POSITION_NED, "
        "GLOBAL_POSITION_INT lat/lon) and reports the altitude (DISTANCE_SENSOR); false for paper 002's vehicle"))
    camera_width: int = Field(640, ge=64, le=4096, description="image width, px")
    camera_height: int = Field(480, ge=48, le=4096, description="image height, px")
    camera_hfov_deg: float = Field(80.0, gt=10.0, lt=170.0, description="horizontal field of view in water")
    camera_tilt_deg: float = Field(35.0, ge=-30.0, le=90.0, description="forward camera tilt below horizontal (fixed)")
    # ArduSub 4.7 behaviours a ground station must cope with
    boot_banner: str = Field(ARDUSUB_BOOT_BANNER, max_length=4096, description=(
        "plain text the first client of each TCP port receives before any MAVLink, as from SITL; '' for none"))
    boot_critical_s: float = Field(3.0, ge=0.0, description=(
        "HEARTBEAT system_status is MAV_STATE_CRITICAL for this long after boot (simulated s)"))
    origin_delay_s: float = Field(5.0, description=(
        "VFR_HUD/GLOBAL_POSITION_INT altitude reads 0 until the estimator sets its origin this long after boot "
        "(simulated s; ArduSub takes tens of seconds); 0: from boot; < 0: only when a GCS sends "
        "SET_GPS_GLOBAL_ORIGIN"))
    prearm_failure: str = Field("", max_length=40, description=(
        "a failing pre-arm check, e.g. 'Compass not calibrated': arming is refused with STATUSTEXT "
        "'PreArm: <this>' and COMMAND_ACK MAV_RESULT_FAILED until ARMING_CHECK is set to 0; '' arms"))
    refuse_modes: list[str] = Field(default_factory=list, description=(
        "flyable ArduSub modes this vehicle refuses (COMMAND_ACK MAV_RESULT_FAILED), e.g. [\"ALT_HOLD\"] "
        "as ArduSub without a depth sensor"))

    lockstep: bool = Field(False, description=(
        "pace the world on the consumer of its camera frames: never more than lockstep_lead_s of simulated "
        "time ahead of the newest frame answered on lockstep_topic (as ArduPilot SITL's lockstep); "
        "`trepang up` turns it on when it starts a detector"))
    lockstep_lead_s: float = Field(0.15, gt=0.0, le=10.0, description=(
        "simulated seconds the world may run ahead of the newest answered frame"))
    lockstep_timeout_s: float = Field(2.0, gt=0.0, le=60.0, description=(
        "wall seconds without an answer after which the world free-runs (a crashed or restarting "
        "detector must not freeze it); it locks again when answers return"))
    lockstep_topic: str = Field(topics.DETECTIONS.name, description=(
        "the topic whose messages answer frames: a JSON topic with image_stamp_ns (the frame's stamp)"))

    @field_validator("lockstep_topic")
    @classmethod
    def _answers_frames(cls, value: str) -> str:
        answer_topics = [t.name for t in topics.ALL_TOPICS
                         if t.kind == "json" and not t.per_service and "image_stamp_ns" in t.model.model_fields]
        if value not in answer_topics:
            raise ValueError(f"lockstep_topic {value!r} does not answer camera frames; "
                             f"topics that do: {', '.join(answer_topics)}")
        return value

    @field_validator("refuse_modes")
    @classmethod
    def _known_modes(cls, value: list[str]) -> list[str]:
        modes = [m.upper() for m in value]
        unknown = [m for m in modes if m not in FLYABLE_MODES]
        if unknown:
            raise ValueError(f"refuse_modes: {unknown} are not modes this vehicle flies ({', '.join(FLYABLE_MODES)}); "
                             "the others are refused anyway")
        return modes

    @model_validator(mode="after")
    def _start_fits_the_scene(self) -> "SimulatorSettings":
        if self.start_depth_m is not None and "start_altitude_m" in self.model_fields_set:
            raise ValueError("give start_depth_m or start_altitude_m, not both")
        config = WorldConfig(seed=self.seed, start_altitude_m=self.start_altitude_m, start_depth_m=self.start_depth_m,
                             scene=SceneConfig(cage_size_m=self.cage_size_m, floor_depth_m=self.seabed_depth_m))
        start_depth_for(config, seabed_depth_for(config))   # raises with the numbers when the hull cannot be there
        return self


class BusSinks(Sinks):
    wants_frames = True

    def __init__(self, service: "SimulatorService") -> None:
        bus = service.bus
        self.forward = bus.publisher(topics.CAMERA_FORWARD)
        self.down = bus.publisher(topics.CAMERA_DOWN)
        self.truth_pub = bus.publisher(topics.SIM_TRUTH)
        self.capture_pub = bus.publisher(topics.CAPTURE)
        self.contact_pub = bus.publisher(topics.SIM_CONTACT)

    def frame(self, camera: str, stamp_ns: int, jpeg: bytes, width: int, height: int,
              boxes: list[BoundingBox]) -> int | None:
        header = ImageHeader(camera=camera, width=width, height=height, encoding="jpeg",
                             frame_id=f"camera_{camera}", stamp_ns=stamp_ns)
        (self.forward if camera == "forward" else self.down).put_image(header, jpeg)
        return header.seq

    def truth(self, truth: SimTruth) -> None:
        self.truth_pub.put(truth)

    def capture(self, event: CaptureEvent) -> None:
        self.capture_pub.put(event)

    def contact(self, event: SimContact) -> None:
        self.contact_pub.put(event)


def options_from_settings(s: SimulatorSettings) -> RunnerOptions:
    return RunnerOptions(seed=s.seed, speedup=s.speedup, mavlink=list(s.mavlink), camera=s.camera,
                         camera_hz=s.camera_hz, down_camera=s.down_camera, frame=s.frame, currents=s.currents,
                         pushes=s.pushes, push_rate_per_min=s.push_rate_per_min, jpeg_quality=s.jpeg_quality,
                         camera_width=s.camera_width, camera_height=s.camera_height,
                         camera_hfov_deg=s.camera_hfov_deg, camera_tilt_deg=s.camera_tilt_deg,
                         start_near=s.start_near, start_altitude_m=s.start_altitude_m,
                         start_depth_m=s.start_depth_m, seabed_depth_m=s.seabed_depth_m, cage_size_m=s.cage_size_m,
                         boot_banner=s.boot_banner, boot_critical_s=s.boot_critical_s,
                         origin_delay_s=s.origin_delay_s, prearm_failure=s.prearm_failure,
                         refuse_modes=list(s.refuse_modes), dvl=s.dvl, lockstep=s.lockstep,
                         lockstep_lead_s=s.lockstep_lead_s, lockstep_timeout_s=s.lockstep_timeout_s)


class SimulatorService(Service):
    """ArduSub-compatible simulated BlueROV2 with a seabed scene and an underwater camera."""

    Settings = SimulatorSettings
    bus_off_note = "camera and truth not published until one answers; MAVLink is served all the same"
    description = ("Simulated BlueROV2 speaking ArduSub MAVLink (tcp:127.0.0.1:5760 by default) over a "
                   "15 m net cage of sea cucumbers, urchins and scallops; camera frames, truth and captures on the bus.")

    def start(self) -> None:
        self.runner = SimulatorRunner(options_from_settings(self.settings), BusSinks(self))
        if self.runner.lockstep is not None:
            topic = next(t for t in topics.ALL_TOPICS if t.name == self.settings.lockstep_topic)
            self.bus.subscribe(topic, self._on_answer)

    def _on_answer(self, answer: Any) -> None:
        if getattr(answer, "crop", None) is None:   # a crop's answer is not the frame's
            self.runner.answered(answer.image_stamp_ns)

    def run(self, stop: threading.Event) -> None:
        self.runner.run(stop)

    def close(self) -> None:
        self.runner.close()

    def stats_detail(self) -> dict[str, Any]:
        return self.runner.stats()


def _mavlink_endpoint(text: str) -> str:
    try:
        return str(Endpoint.parse(text))
    except EndpointError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulator's own options (shared by ``trepang sim`` and ``python -m ...service``)."""
    g = parser.add_argument_group("simulator")
    g.add_argument("--seed", type=int, help="scene and noise seed (default 0)")
    g.add_argument("--speedup", type=float, help="run K times faster than real time (0: as fast as possible)")
    g.add_argument("--mavlink", action="append", metavar="ENDPOINT", type=_mavlink_endpoint,
                   help=f"where the vehicle serves MAVLink, repeatable: tcp:HOST:PORT (default {DEFAULT_ENDPOINT}), "
                        "udp:HOST:PORT (listen), udpout:HOST:PORT (send to); a gateway or ground station "
                        "connects with the same tcp:HOST:PORT")
    g.add_argument("--no-camera", action="store_true", help="do not render or publish camera frames")
    g.add_argument("--camera-hz", type=float, help="camera frame rate in simulated Hz (default 30)")
    g.add_argument("--down-camera", action="store_true", help="also publish the downward camera at the suction pipe")
    g.add_argument("--frame", choices=["heavy", "standard"], help="thruster frame: heavy (8, default) or standard (6)")
    g.add_argument("--no-currents", action="store_true", help="still water")
    g.add_argument("--pushes", action="store_true", help="random pushes like the rod pushes of paper 000")
    g.add_argument("--push-rate", type=float, metavar="PER_MIN", help="mean pushes per simulated minute (default 2)")
    g.add_argument("--start-near", choices=["facing", "over"],
                   help="start with the camera on an organism (facing) or the suction pipe above one (over)")
    start = g.add_mutually_exclusive_group()
    start.add_argument("--start-altitude", type=float, metavar="M", help="start height above the seabed (default 1.5)")
    start.add_argument("--start-depth", type=float, metavar="M", help="start depth instead of a start altitude")
    g.add_argument("--seabed-depth", type=float, metavar="M",
                   help="seabed depth, 0.5-100 m (default: drawn from the seed, 4-8 m)")
    g.add_argument("--cage-size", type=float, metavar="M", help="side of the square net cage, 3-30 m (default 15)")
    g.add_argument("--no-dvl", action="store_true",
                   help="no DVL: no position estimate, no altitude (paper 002's vehicle)")
    g.add_argument("--no-boot-banner", action="store_true",
                   help="no plain-text boot banner to the first TCP client (SITL sends one)")
    g.add_argument("--boot-critical", type=float, metavar="S",
                   help="HEARTBEAT reports MAV_STATE_CRITICAL for S simulated seconds after boot (default 3)")
    g.add_argument("--origin-delay", type=float, metavar="S",
                   help="altitude reads 0 until the estimator origin is set S simulated s after boot (default 5; "
                        "0 at boot; negative: only when a GCS sends SET_GPS_GLOBAL_ORIGIN)")
    g.add_argument("--prearm-failure", metavar="TEXT",
                   help="refuse arming with 'PreArm: TEXT' (COMMAND_ACK FAILED) until ARMING_CHECK is set to 0")
    g.add_argument("--refuse-mode", action="append", metavar="MODE", choices=list(FLYABLE_MODES),
                   help="refuse this flyable mode (COMMAND_ACK FAILED), repeatable; e.g. ALT_HOLD")
    g.add_argument("--lockstep", action="store_true",
                   help="never run more than the lead ahead of the detector's answers to the frames "
                        "(free-run while it is silent)")
    g.add_argument("--lockstep-lead", type=float, metavar="S",
                   help="simulated seconds the world may run ahead of the newest answered frame (default 0.15)")
    g.add_argument("--lockstep-timeout", type=float, metavar="S",
                   help="wall seconds without an answer before the world free-runs (default 2)")
    g.add_argument("--no-bus", action="store_true",
                   help="no Zenoh session at all: MAVLink only, no camera rendered, nothing published (without it, "
                        "a missing router turns the bus off until one starts)")


# How each command-line option becomes a TREPANG_SIMULATOR_* setting: (argument, setting,
# value). Flags that turn a default off write "false"; absent options write nothing, so the
# environment or the config file still decide.
_ARG_SETTINGS: tuple[tuple[str, str, Callable[[Any], str]], ...] = (
    ("seed", "SEED", str), ("speedup", "SPEEDUP", str), ("mavlink", "MAVLINK", json.dumps),
    ("no_camera", "CAMERA", lambda _: "false"), ("camera_hz", "CAMERA_HZ", str),
    ("down_camera", "DOWN_CAMERA", lambda _: "true"), ("frame", "FRAME", str),
    ("no_currents", "CURRENTS", lambda _: "false"), ("pushes", "PUSHES", lambda _: "true"),
    ("start_near", "START_NEAR", str), ("start_altitude", "START_ALTITUDE_M", str),
    ("start_depth", "START_DEPTH_M", str), ("seabed_depth", "SEABED_DEPTH_M", str),
    ("cage_size", "CAGE_SIZE_M", str), ("push_rate", "PUSH_RATE_PER_MIN", str),
    ("no_dvl", "DVL", lambda _: "false"), ("no_boot_banner", "BOOT_BANNER", lambda _: ""),
    ("boot_critical", "BOOT_CRITICAL_S", str), ("origin_delay", "ORIGIN_DELAY_S", str),
    ("prearm_failure", "PREARM_FAILURE", str), ("lockstep", "LOCKSTEP", lambda _: "true"),
    ("lockstep_lead", "LOCKSTEP_LEAD_S", str), ("lockstep_timeout", "LOCKSTEP_TIMEOUT_S", str),
    ("refuse_mode", "REFUSE_MODES", json.dumps),
)


def env_from_args(args: argparse.Namespace) -> dict[str, str]:
    """The simulator's settings that the command line sets, as environment variables."""
    env: dict[str, str] = {}
    for arg, setting, text in _ARG_SETTINGS:
        value = getattr(args, arg)
        if value is None or value is False or value == [] or value == "":
            continue   # not given: bool flags default False, value options None
        env["TREPANG_SIMULATOR_" + setting] = text(value)
    return env


def run_without_bus(log_level: str = "INFO") -> int:
    """The MAVLink vehicle alone: no Zenoh session, outputs dropped. Stops on SIGTERM/SIGINT."""
    from shared.logs import setup_logging

    log = setup_logging("simulator", log_level)
    try:
        settings = SimulatorSettings()
        options = options_from_settings(settings)
        options.camera = False   # no bus, nobody to see frames: do not build the renderer
        runner = SimulatorRunner(options)
    except Exception as exc:
        log.error("cannot start the simulator: %s", exc)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"simulator ready (no bus); MAVLink on {', '.join(runner.bound)}", flush=True)
    runner.run(stop)
    logging.getLogger("trepang.simulator").info("simulator stopped after %.1f simulated s", runner.world.time_s)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(add_help=False)
    add_sim_arguments(parser)
    args, rest = parser.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        full = argparse.ArgumentParser(prog="python -m services.simulator.service", add_help=False,
                                       description=SimulatorService.description)
        add_sim_arguments(full)
        full.print_help()
        print()
    os.environ.update(env_from_args(args))
    if args.no_bus and not ("-h" in rest or "--help" in rest):
        level = "INFO"
        if "--log-level" in rest:
            i = rest.index("--log-level")
            level = rest[i + 1] if i + 1 < len(rest) else level
        return run_without_bus(level)
    return run_service(SimulatorService, rest)


if __name__ == "__main__":
    sys.exit(main())
