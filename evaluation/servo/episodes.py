"""Seeded capture episodes in the in-process simulator (``services.simulator.world``).

One episode: a fresh world from a seed (currents and pushes on by default), the
vehicle armed in ALT_HOLD at its start altitude, the capture controller
enabled, and a control loop at ``control_hz`` on the simulated clock — faster
than real time, as fast as the CPU renders and detects. Each control period the
controller gets the detections of the current frame and the telemetry view
(depth, heading, roll from the simulated sensors); its axes go to
``set_pilot_input`` (ArduSub MANUAL_CONTROL meaning) and its pump to
``set_pump``. The episode ends at the first capture or at ``max_time_s``.

``select``: the pilot's gaze selection held fixed on one organism (its ``object_id``) for the
whole episode, the controller in target mode ``gaze`` (what gaze tasking would publish for a
pilot who looked at it before the start): each frame the selection's box is that organism's
ground-truth box in that frame (state "selected"), "lost" while it is out of view, and released
(none) once it is captured. The record names every captured organism (``captured_ids``, from the
simulator's capture events), so an evaluation checks that the servo took the looked-at one.

Detections come either from ground truth (``truth=True``: the simulator's truth
boxes, no rendering — for quick tuning) or from the real pipeline: the frame is
rendered and the shipped detector runs on it. Every result says which.

Metrics (the issue's and paper Fig. 17/18's):
success (a capture within ``max_time_s``), time to capture, RMS pixel error to
the desired point while approaching (approach and align phases), roll
fluctuation (standard deviation of roll, degrees), and the eq. 18 fitness along
the approach (what PSO maximises, with the capture outcome).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from services.fuzzy_servo.controller import Box, CaptureController, Frame, GazeTarget, Policy, ServoConfig, VehicleView
from services.fuzzy_servo.learning import sigmoid_fitness
from services.fuzzy_servo.net_view import net_fraction


@dataclass
class EpisodeSettings:
    max_time_s: float = 60.0
    control_hz: float = 10.0
    currents: bool = True
    pushes: bool = True
    truth: bool = True
    start_altitude_m: float = 1.5
    # Captures that end the episode. More than one measures the search between captures
    # (climb, pattern, re-acquisition), which the first capture of an episode started near an
    # organism does not: the stack demo captures 3 in a whole net cage.
    captures: int = 1
    # The simulated DVL (velocity over ground and altitude) and with it the autopilot's position
    # estimate; False is paper 002's DVL-less vehicle: the search dead-reckons.
    dvl: bool = True
    net_view_hz: float = 2.0     # rate of the net measure on rendered frames (net_view.py)
    # None: a random start near the cage centre (servo eval); "facing": looking at the organism
    # nearest the centre, as `trepang policy eval` starts both controllers.
    start_near: str | None = None


@dataclass
class EpisodeResult:
    seed: int
    policy: str
    detections: str              # "truth" or the detector's model name
    success: bool
    time_to_capture_s: float | None
    sim_time_s: float
    rms_px: float | None         # while approaching / aligning
    roll_std_deg: float
    fitness_eq18: float          # mean eq. 18 fitness over approach steps
    captures: int
    attempts: int
    rejected: dict = field(default_factory=dict)
    wall_s: float = 0.0
    phases: dict = field(default_factory=dict)   # seconds spent per phase
    touchdowns: int = 0          # times the hull rested on the seabed (the floor measured)
    capture_times_s: list = field(default_factory=list)   # simulated time of each capture
    captured_ids: list = field(default_factory=list)      # object_id of each captured organism, in order
    selected_id: int | None = None   # run_episode(select=...): the organism the gaze selection held
    trace: dict | None = None    # with run_episode(trace=True): what plot_search draws

    def as_dict(self) -> dict:
        return asdict(self)


DetectFn = Callable[[np.ndarray], list]


def dof_errors(ex: float, ey: float) -> np.ndarray:
    """The per-DOF errors eq. 18 compares each action with: the action that
    reduces the error has the error's sign. Surge closes a target above the
    desired point (``-e_y``), sway and yaw turn towards ``e_x``, heave descends
    while the target sits on the desired row (the line-of-sight descent):
    its error is ``-(1 - |e_y|)``."""
    return np.array([-ey, ex, -(1.0 - abs(ey)), ex])


def run_episode(seed: int, policy: Policy, settings: EpisodeSettings | None = None,
                servo_config: ServoConfig | None = None, detect: DetectFn | None = None,
                detector_name: str = "detector", world_factory=None, trace: bool = False,
                select: int | None = None) -> EpisodeResult:
    """Run one seeded capture episode. ``detect(image_bgr) -> boxes`` is used when
    ``settings.truth`` is False. ``trace``: keep the true and the planning track, the sightings
    and the captures in ``result.trace`` (for :func:`evaluation.servo.plot.plot_search`).
    ``select``: the object_id of the organism a fixed gaze selection holds (target ``gaze``,
    the module's docstring); None: target ``any``."""
    from services.simulator.world import World, WorldConfig

    s = settings or EpisodeSettings()
    if not s.truth and detect is None:
        raise ValueError("an episode on detector boxes needs a detect function (or truth=True)")
    t_wall = time.perf_counter()
    config = WorldConfig(seed=seed, currents=s.currents, pushes=s.pushes, camera=not s.truth,
                         start_altitude_m=s.start_altitude_m, dvl=s.dvl, start_near=s.start_near)
    world = world_factory(config) if world_factory else World(config)
    world.arm()
    world.set_mode("ALT_HOLD")
    cfg = servo_config or ServoConfig()
    controller = CaptureController(policy, cfg)
    if select is not None:
        controller.set_target_mode("gaze")
    selection: GazeTarget | None = None if select is None else GazeTarget(track_id=1, box=None, state="lost")
    dt = 1.0 / s.control_hz
    controller.enable(world.time_s, vehicle_view(world))
    errors_sq: list[float] = []
    fitness: list[float] = []
    rolls: list[float] = []
    phase_time: dict[str, float] = {}
    prev_err: np.ndarray | None = None
    capture_times: list[float] = []
    captured_ids: list[int | None] = []
    true_track: list[tuple[float, float, float]] = []
    captured_at: list[tuple[float, float, float]] = []
    seq = 0
    net = None
    while world.time_s < s.max_time_s:
        if s.truth:
            boxes = truth = world.truth_boxes()
        else:
            image, truth = world.render()
            boxes = detect(image)
            if seq % max(1, round(s.control_hz / s.net_view_hz)) == 0:
                net = net_fraction(image)
        frame = Frame(boxes, cfg.grid.width, cfg.grid.height, world.time_s, seq, image_seq=seq)
        if selection is not None:
            selection = _follow_selection(selection, select, truth, cfg, seq, world.time_s)
        seq += 1
        pose = world.pose
        out = controller.step(world.time_s, frame, vehicle_view(world, net), selection)
        if trace:
            true_track.append((world.time_s, pose.north, pose.east))
        phase_time[out.phase] = phase_time.get(out.phase, 0.0) + dt
        rolls.append(pose.roll)
        if out.phase in ("approach", "align") and out.error_px is not None and out.fresh:
            errors_sq.append(out.error_px[0] ** 2 + out.error_px[1] ** 2)
            err = dof_errors(*out.error_norm)
            d_err = np.zeros(4) if prev_err is None else (err - prev_err) / dt
            fitness.append(float(sigmoid_fitness(err, d_err, out.axes)))
            prev_err = err
        world.set_pilot_input(*(float(a) for a in out.axes))
        world.set_pump(out.pump)
        world.step(dt)
        caught = world.pop_captures()
        if caught:
            controller.notify_capture()
            capture_times.extend([world.time_s] * len(caught))
            captured_ids.extend(event.object_id for event in caught)
            if select is not None and select in captured_ids:
                selection = None   # captured: gaze tasking releases it
            if trace:
                org = world.scene.organisms
                for event in caught:
                    i = int(np.flatnonzero(org.object_id == event.object_id)[0])
                    captured_at.append((world.time_s, float(org.position[i, 0]), float(org.position[i, 1])))
            if len(capture_times) >= s.captures:
                break
    success = len(capture_times) >= s.captures
    done_at = capture_times[s.captures - 1] if success else None
    return EpisodeResult(
        seed=seed, policy=policy.name, detections="truth" if s.truth else detector_name,
        success=success, time_to_capture_s=done_at, sim_time_s=world.time_s,
        rms_px=math.sqrt(float(np.mean(errors_sq))) if errors_sq else None,
        roll_std_deg=math.degrees(float(np.std(rolls))) if rolls else 0.0,
        fitness_eq18=float(np.mean(fitness)) if fitness else 0.0,
        captures=len(capture_times), attempts=controller.attempts, capture_times_s=capture_times,
        captured_ids=captured_ids, selected_id=select,
        rejected=dict(controller.rejected), wall_s=time.perf_counter() - t_wall,
        phases={k: round(v, 2) for k, v in phase_time.items()}, touchdowns=controller.touchdowns,
        trace=_trace(world, controller, true_track, captured_at) if trace else None)


def _follow_selection(selection: GazeTarget, object_id: int, truth: list, cfg: ServoConfig, seq: int,
                      time_s: float) -> GazeTarget:
    """The fixed selection in this frame: the organism's truth box while it is in view
    ("selected"), its last box once it leaves it ("lost")."""
    mine = [b for b in truth if b.object_id == object_id]
    if not mine:
        return GazeTarget(selection.track_id, selection.box, selection.width, selection.height, selection.image_seq,
                          selection.image_stamp_s, None, "lost")
    return GazeTarget(selection.track_id, Box.of(mine[0]), cfg.grid.width, cfg.grid.height, image_seq=seq,
                      image_stamp_s=time_s, state="selected")


def vehicle_view(world, net: float | None = None) -> VehicleView:
    """What the vehicle's sensors tell the servo: depth, heading, attitude; with the DVL the
    autopilot's position estimate (when it trusts it) and the measured altitude; ``net`` the
    share of the last measured camera frame that the net fills."""
    pose = world.pose
    estimate = world.position_estimate
    north = east = None
    if estimate is not None and estimate.valid:
        north, east = estimate.north_m, estimate.east_m
    return VehicleView(world.depth_m, world.heading_deg, pose.roll, pose.pitch, north_m=north, east_m=east,
                       altitude_m=world.dvl_altitude_m, net_fraction=net)


def _trace(world, controller: CaptureController, true_track: list, captured_at: list) -> dict:
    """The search from above, as plain lists: the work area, the true track, the planning track
    (estimate or dead-reckoned), the remembered sightings, the organisms and the captures."""
    planner = controller.planner
    org = world.scene.organisms
    # A dead-reckoned frame starts where the search started; drawn from the true start position.
    offset = (true_track[0][1], true_track[0][2]) if planner.frame == "dead-reckoned" and true_track else (0.0, 0.0)
    return {
        "area": [list(v) for v in planner.area.vertices],
        "area_inner": [list(v) for v in planner.area.inner_vertices()],
        "margin_m": planner.area.margin_m,
        "offset": list(offset),
        "cage_half_m": world.scene.half_size,
        "true_track": [list(p) for p in true_track],
        "planned_track": [[t, n, e, frame] for t, n, e, frame in planner.track],
        "sightings": [{"north": x.north, "east": x.east, "label": x.label, "count": x.count,
                       "captured": x.captured, "given_up": x.given_up, "first_s": x.first_s} for x in planner.memory.sightings],
        "goals": [list(g) for g in planner.goals],
        "cells_searched": float(planner.coverage.fraction_searched),
        "organisms": [[float(p[0]), float(p[1])] for p in org.position],
        "captures": [list(c) for c in captured_at],
        "frame": planner.frame,
    }


def episode_fitness(result: EpisodeResult, max_time_s: float = 60.0) -> float:
    """What PSO maximises for one episode (our reading of eq. 17-19 for whole
    episodes: the paper evaluates eq. 18 per control step, which by itself
    rewards matching the sigmoid reference but not capturing): a capture is worth
    2 plus the fraction of the time budget left; the mean eq. 18 fitness of the
    approach adds a shaping term (scaled to about 0..1) and the RMS pixel error
    while approaching subtracts one (up to 0.5)."""
    shaping = 0.05 * min(result.fitness_eq18, 20.0)
    if result.rms_px is not None:
        shaping -= 0.5 * min(result.rms_px / 640.0, 1.0)   # Fig. 17b/18b: the pixel distance to the pipe
    if result.success and result.time_to_capture_s is not None:
        return 2.0 + (max_time_s - result.time_to_capture_s) / max_time_s + shaping
    return shaping


def summarise(results: list[EpisodeResult]) -> dict:
    """Aggregate metrics of a set of episodes."""
    n = len(results)
    ok = [r for r in results if r.success]
    times = [r.time_to_capture_s for r in ok if r.time_to_capture_s is not None]
    rms = [r.rms_px for r in results if r.rms_px is not None]
    return {
        "episodes": n,
        "success_rate": len(ok) / n if n else 0.0,
        "mean_time_to_capture_s": float(np.mean(times)) if times else None,
        "median_time_to_capture_s": float(np.median(times)) if times else None,
        "rms_px_approach": float(np.sqrt(np.mean(np.square(rms)))) if rms else None,
        "roll_std_deg": float(np.mean([r.roll_std_deg for r in results])) if results else None,
        "mean_fitness_eq18": float(np.mean([r.fitness_eq18 for r in results])) if results else None,
        "rejected_boxes": int(sum(sum(r.rejected.values()) for r in results)),
        "wall_s": float(sum(r.wall_s for r in results)),
        "sim_s": float(sum(r.sim_time_s for r in results)),
    }
