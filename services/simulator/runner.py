"""The simulator's main loop: World + ArduSub MAVLink link + cameras, paced against wall time.

Time: the loop advances the world in physics steps (10 ms of simulated time) and
paces them so simulated time runs ``speedup`` times faster than the wall clock
(``speedup = 0``: as fast as the CPU allows). Everything the vehicle does — stream
rates, failsafe timeouts, camera frames — runs on simulated time, as ArduSub SITL does
with ``--speedup``; so at speedup 3 the 10 Hz ATTITUDE stream arrives at 30 Hz of wall
time and the 3 s pilot-input failsafe fires after 1 s of wall time. Incoming MAVLink is
handled between physics steps, never in the middle of one.

If the CPU cannot keep up, simulated time falls behind the target; the loop does not
try to catch up by more than 0.5 s at once (it re-bases its clock and counts the lag).

Outputs go to a :class:`Sinks` object (the bus service gives one that publishes; tests
and ``--no-bus`` may give none): camera frames (JPEG) with their truth boxes, truth at
the frame rate (10 Hz without a camera), capture events, and contact events (the hull hit a
net wall or the seabed; the truth carries their count).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import cv2

from shared.jpeg import encode_jpeg
from shared.schemas import BoundingBox, CaptureEvent, SimContact, SimTruth
from services.simulator.ardusub_link import ARDUSUB_BOOT_BANNER, ArduSubLink, LinkConfig
from services.simulator.camera import CameraConfig
from services.simulator.scene import SceneConfig
from services.simulator.transport import DEFAULT_ENDPOINT, Endpoint, Transports
from services.simulator.world import World, WorldConfig

log = logging.getLogger("trepang.simulator")
cv2.setNumThreads(1)  # the simulator is specified (and benchmarked) on one core


@dataclass
class RunnerOptions:
    seed: int = 0
    speedup: float = 1.0
    mavlink: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    camera: bool = True
    camera_hz: float = 30.0
    down_camera: bool = False
    frame: str = "heavy"
    currents: bool = True
    pushes: bool = False
    push_rate_per_min: float = 2.0
    jpeg_quality: int = 85
    truth_hz: float = 10.0           # truth rate when no camera is rendered
    epoch_ns: int | None = None      # simulated epoch; None: the wall clock at start
    camera_width: int = 640
    camera_height: int = 480
    camera_hfov_deg: float = 80.0
    camera_tilt_deg: float = 35.0
    start_near: str | None = None    # "facing" | "over" an organism, else random near the centre
    start_altitude_m: float = 1.5
    dvl: bool = True                 # a DVL: the autopilot has a position estimate (LOCAL_POSITION_NED)
    start_depth_m: float | None = None        # given: start at this depth instead of start_altitude_m
    seabed_depth_m: float | None = None       # None: drawn from the seed (4-8 m)
    cage_size_m: float = 15.0
    # ArduSub 4.7 boot and refusal behaviours (see ardusub_link.py)
    boot_banner: str = ARDUSUB_BOOT_BANNER   # to the first client of each TCP port; "" for none
    boot_critical_s: float = 3.0             # HEARTBEAT MAV_STATE_CRITICAL for this long after boot
    origin_delay_s: float = 5.0              # altitude reads 0 until then; < 0: until the GCS sets the origin
    prearm_failure: str = ""                 # a failing pre-arm check: arming refused ("" = arms)
    refuse_modes: list[str] = field(default_factory=list)   # flyable modes refused anyway


class Sinks:
    """Where the runner's outputs go. The default drops them."""

    wants_frames = False

    def frame(self, camera: str, stamp_ns: int, jpeg: bytes, width: int, height: int,
              boxes: list[BoundingBox]) -> int | None:
        """Publish one frame; return its sequence number (for the truth's image_seq)."""
        return None

    def truth(self, truth: SimTruth) -> None:
        pass

    def capture(self, event: CaptureEvent) -> None:
        pass

    def contact(self, event: SimContact) -> None:
        pass


class SimulatorRunner:
    def __init__(self, options: RunnerOptions, sinks: Sinks | None = None) -> None:
        self.options = o = options
        self.sinks = sinks or Sinks()
        if o.speedup < 0:
            raise ValueError(f"speedup must be >= 0 (0 = as fast as possible), got {o.speedup}")
        if o.camera_hz <= 0:
            raise ValueError(f"camera_hz must be > 0, got {o.camera_hz}")
        endpoints = [Endpoint.parse(e) for e in o.mavlink]
        epoch = o.epoch_ns if o.epoch_ns is not None else time.time_ns()
        config = WorldConfig(seed=o.seed, currents=o.currents, pushes=o.pushes, camera=o.camera,
                             down_camera=o.down_camera and o.camera, frame=o.frame, failsafes=True,
                             epoch_ns=epoch, start_near=o.start_near, start_altitude_m=o.start_altitude_m,
                             start_depth_m=o.start_depth_m,
                             scene=SceneConfig(cage_size_m=o.cage_size_m, floor_depth_m=o.seabed_depth_m))
        config.dvl = o.dvl
        config.push.rate_per_min = o.push_rate_per_min
        config.camera_config = CameraConfig(width=o.camera_width, height=o.camera_height, hfov_deg=o.camera_hfov_deg,
                                            tilt_deg=o.camera_tilt_deg)
        self.world = World(config)
        ap = self.world.autopilot.config
        ap.prearm_failure = o.prearm_failure
        ap.refused_modes = tuple(m.upper() for m in o.refuse_modes)
        self.transports = Transports(endpoints, banner=o.boot_banner.encode("ascii", "replace"))
        self.link = ArduSubLink(self.world, self.transports, LinkConfig(
            boot_critical_s=o.boot_critical_s, origin_delay_s=None if o.origin_delay_s < 0 else o.origin_delay_s))
        self.frames = 0
        self.lag_events = 0
        self.wall_started = 0.0
        self.render_s = 0.0
        log.info("simulated BlueROV2 (%s frame) at depth %.2f m over a %.2f m seabed in a %g m cage; MAVLink on %s",
                 o.frame, self.world.pose.depth, self.world.scene.floor_depth_m, self.world.scene.config.cage_size_m,
                 ", ".join(self.transports.bound))

    @property
    def bound(self) -> list[str]:
        return self.transports.bound

    def stats(self) -> dict:
        elapsed = time.monotonic() - self.wall_started if self.wall_started else 0.0
        return {
            "sim_time_s": round(self.world.time_s, 3),
            "real_time_factor": round(self.world.time_s / elapsed, 3) if elapsed > 0 else 0.0,
            "frames": self.frames,
            "remaining": self.world.remaining,
            "captured": self.world.captured_total,
            "contacts": self.world.contacts,
            "armed": self.world.armed,
            "mode": self.world.mode,
            "mavlink_clients": len(self.transports.connections()),
            "mavlink": self._counters(),
            "lag_events": self.lag_events,
        }

    def _counters(self) -> dict:
        # read from the stats thread while the loop may add a key: retry on the rare race
        for _ in range(3):
            try:
                return dict(self.link.counters)
            except RuntimeError:
                continue
        return {}

    def run(self, stop: threading.Event, max_sim_s: float | None = None) -> None:
        o = self.options
        world = self.world
        dt = world.config.physics_dt
        frame_period = 1.0 / o.camera_hz
        render = o.camera and self.sinks.wants_frames   # nobody to show frames to: do not render them
        truth_period = frame_period if render else 1.0 / o.truth_hz
        next_frame = 0.0
        next_truth = 0.0
        self.wall_started = wall0 = time.monotonic()
        sim0 = world.time_s
        try:
            while not stop.is_set():
                if max_sim_s is not None and world.time_s >= max_sim_s:
                    return
                if o.speedup > 0:
                    target = wall0 + (world.time_s + dt - sim0) / o.speedup
                    now = time.monotonic()
                    if now - target > 0.5:   # fell behind: re-base instead of racing to catch up
                        self.lag_events += 1
                        wall0, sim0 = now, world.time_s
                        target = now
                    wait = target - now
                    messages = self.transports.poll(min(max(wait, 0.0), 0.05))
                    for conn, msg in messages:
                        self.link.handle(conn, msg)
                    if time.monotonic() < target:
                        continue
                else:
                    for conn, msg in self.transports.poll(0.0):
                        self.link.handle(conn, msg)
                world.step(dt)
                self.link.account_energy(dt)
                self.link.tick()
                for event in world.pop_captures():
                    log.info("captured %s #%s at depth %.2f m", event.label, event.object_id, event.vehicle_depth_m)
                    self.sinks.capture(event)
                for event in world.pop_contacts():
                    log.info("contact with the %s at %.2f m/s", event.surface.replace("_", " "), event.normal_speed_mps)
                    self.sinks.contact(event)
                if render and world.time_s + 1e-9 >= next_frame:
                    next_frame += frame_period
                    if next_frame < world.time_s:
                        next_frame = world.time_s + frame_period
                    self._emit_frames()
                    next_truth = next_frame
                elif not render and world.time_s + 1e-9 >= next_truth:
                    next_truth += truth_period
                    self.sinks.truth(self._truth(None, []))
        finally:
            self.close()

    def _emit_frames(self) -> None:
        o = self.options
        world = self.world
        started = time.perf_counter()
        stamp = world.stamp_ns
        image, boxes = world.render("forward")
        seq = self.sinks.frame("forward", stamp, encode_jpeg(image, o.jpeg_quality), image.shape[1], image.shape[0], boxes)
        if world.down_camera is not None:
            down, down_boxes = world.render("down")
            self.sinks.frame("down", stamp, encode_jpeg(down, o.jpeg_quality), down.shape[1], down.shape[0], down_boxes)
        self.frames += 1
        self.sinks.truth(self._truth(seq, boxes, stamp))
        self.render_s += time.perf_counter() - started

    def _truth(self, image_seq: int | None, boxes: list[BoundingBox], stamp_ns: int | None = None) -> SimTruth:
        world = self.world
        pose = world.pose
        vel = world.velocity_ned
        return SimTruth(position_m=(pose.north, pose.east, pose.depth),
                        velocity_mps=(float(vel[0]), float(vel[1]), float(vel[2])),
                        rpy_rad=(pose.roll, pose.pitch, pose.yaw), image_seq=image_seq, boxes=boxes,
                        remaining=world.remaining, contacts=world.contacts, stamp_ns=stamp_ns or world.stamp_ns)

    def close(self) -> None:
        self.transports.close()

