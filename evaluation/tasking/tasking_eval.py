"""Tasking by gaze measured on seeded scenes (paper 001 sec. V-C on the ROV): the capture of the
looked-at organism among several, and where a look at the seabed sends the vehicle.

* **Captures**: for each seed whose start shows at least ``min_in_view`` organisms, the servo
  is told to take one it would not take by itself (the organism in view farthest from where it
  looks for a new target: :func:`_other_than_own_pick`), as a gaze selection held on that
  organism (``evaluation.servo.episodes.run_episode(select=...)``, ground-truth boxes). Scored:
  the share of episodes whose first capture is the selected organism, and the time to it.
* **Waypoints**: the simulated operator (the gaze tracker's) is told to look at a spot on the
  seabed in the picture (a pilot's "seabed" target); its samples go through the I-DT; at the
  first fixation onset on the spot, gaze tasking's geometry (eq. 22 through the camera's
  intrinsics and the autopilot's attitude, the DVL's altitude, the safety zone) makes the
  waypoint; its error is the distance on the seabed to the spot, in the autopilot's position
  frame (the simulator's dead reckoning starts at the true position, so early in a dive the two
  frames agree to centimetres). Reported per range band of the spot.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from services.gaze_tasking.geometry import NOMINAL_SIZE_M, CameraModel
from services.gaze_tasking.tasking import TaskingGeometry, VehiclePose

TARGETS = {"waypoint_median_error_m": None}


@dataclass
class TaskingEvalSettings:
    max_time_s: float = 40.0
    min_in_view: int = 3
    waypoint_looks: int = 3          # seabed spots looked at per seed
    look_s: float = 3.0              # how long the operator is given to look at a spot


def _other_than_own_pick(boxes, width: int = 640, height: int = 480) -> int | None:
    """The organism in view farthest from the servo's own choice of a new target (the nearest:
    low in the image, central), so that going for it is the gaze selection's doing."""
    if not boxes:
        return None

    def own_cost(b) -> float:
        u, v = 0.5 * (b.x_min + b.x_max), 0.5 * (b.y_min + b.y_max)
        return abs(u - width / 2) / width + 0.7 * abs(v - 0.88 * height) / height

    return max(boxes, key=own_cost).object_id


def capture_episodes(seeds: list[int], s: TaskingEvalSettings, progress: bool = True) -> dict:
    from evaluation.servo.episodes import EpisodeSettings, run_episode
    from services.fuzzy_servo.controller import FuzzyPolicy
    from services.fuzzy_servo.rules import RuleSet
    from services.simulator.world import World, WorldConfig

    settings = EpisodeSettings(max_time_s=s.max_time_s)
    rows = []
    for seed in _progress(seeds, "capture episodes", progress):
        world = World(WorldConfig(seed=seed, currents=settings.currents, pushes=settings.pushes, camera=False,
                                  start_altitude_m=settings.start_altitude_m, dvl=settings.dvl))
        boxes = world.truth_boxes()
        if len({b.object_id for b in boxes}) < s.min_in_view:
            continue
        chosen = _other_than_own_pick(boxes)
        result = run_episode(seed, FuzzyPolicy(RuleSet.load_or_default(None)), settings, select=chosen)
        first = result.captured_ids[0] if result.captured_ids else None
        rows.append({"seed": seed, "in_view": len(boxes), "selected": chosen, "first_captured": first,
                     "took_the_selected": first == chosen, "time_to_capture_s": result.time_to_capture_s,
                     "wall_s": result.wall_s})
    took = [r for r in rows if r["took_the_selected"]]
    times = [r["time_to_capture_s"] for r in took if r["time_to_capture_s"] is not None]
    return {"episodes": len(rows), "took_the_selected": len(took),
            "share": len(took) / len(rows) if rows else None,
            "other_taken_first": sum(1 for r in rows if r["first_captured"] not in (None, r["selected"])),
            "nothing_captured": sum(1 for r in rows if r["first_captured"] is None),
            "median_time_s": float(np.median(times)) if times else None, "rows": rows}


def _spot_in_view(world, camera: CameraModel, rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float]]:
    """A seabed point in the picture (the lower 70 %, not at the edges) and its pixel."""
    from services.gaze_tasking.geometry import gaze_ray, rotation_body_to_ned

    p = world.pose
    r = rotation_body_to_ned(p.roll, p.pitch, p.yaw)
    centre = np.array([p.north, p.east, p.depth]) + r @ np.array(camera.mount_body)
    floor = world.scene.floor_depth_m
    for _ in range(100):
        u, v = rng.uniform(0.15, 0.85) * camera.width, rng.uniform(0.3, 0.9) * camera.height
        ray = gaze_ray(camera, u, v, r)
        if ray[2] < 0.1:
            continue
        spot = centre + ray * (floor - centre[2]) / ray[2]
        return spot, (u, v)
    raise RuntimeError("no seabed in view")


def waypoint_looks(seeds: list[int], s: TaskingEvalSettings, progress: bool = True) -> dict:
    """Each look: the operator told to look at a seabed spot; the waypoint of its first fixation
    on it against the spot (m, on the seabed)."""
    from services.gaze_tracker.idt import StreamingIDT
    from services.gaze_tracker.operator import OperatorSettings, SimulatedOperator
    from services.gaze_tracker.sim_source import SEABED, PixelBox, scene_from_boxes
    from services.simulator.world import World, WorldConfig

    camera = CameraModel()
    geometry = TaskingGeometry(camera, dict(NOMINAL_SIZE_M))
    rows = []
    for seed in _progress(seeds, "gaze waypoints", progress):
        world = World(WorldConfig(seed=seed, currents=True, camera=False, start_altitude_m=1.5))
        world.arm()
        world.set_mode("ALT_HOLD")
        world.step(3.0)                      # the DVL locks, the position estimate is valid
        rng = np.random.default_rng([seed, 0x5EA])
        operator = SimulatedOperator(OperatorSettings(seed=seed + 300))
        idt = StreamingIDT()
        for look in range(s.waypoint_looks):
            spot, (u, v) = _spot_in_view(world, camera, rng)
            found = None
            t_end = world.time_s + s.look_s
            while world.time_s < t_end and found is None:
                world.step(1.0 / 30.0)
                spot_px = _project(world, camera, spot)
                boxes = [PixelBox(b.x_min, b.y_min, b.x_max, b.y_max, b.label, b.object_id) for b in world.truth_boxes()]
                intent = PixelBox(spot_px[0] - 4, spot_px[1] - 4, spot_px[0] + 4, spot_px[1] + 4, SEABED)
                operator.observe(scene_from_boxes(world.stamp_ns, boxes, camera.width, camera.height, intent))
                for sample, truth in operator.advance(world.stamp_ns):
                    idt.push(sample)
                    for onset in idt.take_onsets():
                        if found is None and truth.label == SEABED:
                            found = (onset, _pose(world))
            if found is None:
                rows.append({"seed": seed, "look": look, "fixated": False})
                continue
            onset, pose = found
            fix, why = geometry.waypoint(onset.u, onset.v, camera.width, camera.height, pose)
            est = world.position_estimate
            if fix is None or fix.frame != "ned":
                rows.append({"seed": seed, "look": look, "fixated": True, "waypoint": None, "why": why})
                continue
            # the spot in the estimator's frame: the estimate's offset from the truth now, applied
            offset = np.array([est.north_m - world.pose.north, est.east_m - world.pose.east])
            target = spot[:2] + offset
            error = float(math.hypot(fix.north_m - target[0], fix.east_m - target[1]))
            distance = float(math.hypot(spot[0] - world.pose.north, spot[1] - world.pose.east))
            rows.append({"seed": seed, "look": look, "fixated": True, "error_m": error, "distance_m": distance,
                         "clipped": fix.clipped, "gaze_px": [onset.u * camera.width, onset.v * camera.height],
                         "spot_px": list(spot_px)})
    errors = [r for r in rows if "error_m" in r and not r["clipped"]]
    bands = {}
    for lo, hi in ((0.0, 2.0), (2.0, 3.5), (3.5, 99.0)):
        e = [r["error_m"] for r in errors if lo <= r["distance_m"] < hi]
        if e:
            bands[f"{lo:g}-{hi:g} m"] = {"looks": len(e), "median_m": float(np.median(e)),
                                        "p90_m": float(np.percentile(e, 90)),
                                        "median_relative": float(np.median([r["error_m"] / r["distance_m"]
                                                                            for r in errors
                                                                            if lo <= r["distance_m"] < hi]))}
    return {"looks": len(rows), "fixated": sum(r.get("fixated", False) for r in rows),
            "with_waypoint": len(errors), "clipped": sum(1 for r in rows if r.get("clipped")),
            "median_error_m": float(np.median([r["error_m"] for r in errors])) if errors else None,
            "by_distance": bands, "rows": rows}


def _project(world, camera: CameraModel, point: np.ndarray) -> tuple[float, float]:
    from services.gaze_tasking.geometry import rotation_body_to_ned

    p = world.pose
    r = rotation_body_to_ned(p.roll, p.pitch, p.yaw)
    centre = np.array([p.north, p.east, p.depth]) + r @ np.array(camera.mount_body)
    cam = (r @ camera.body_from_camera()).T @ (point - centre)
    return (camera.fx * cam[0] / cam[2] + camera.cx, camera.fy * cam[1] / cam[2] + camera.cy)


def _pose(world) -> VehiclePose:
    """What the telemetry would say: the sensors' attitude and depth, the DVL, the estimate."""
    readings = world.sensors.readings
    est = world.position_estimate
    valid = est is not None and est.valid
    return VehiclePose(depth_m=world.depth_m, roll_rad=readings.roll, pitch_rad=readings.pitch,
                       heading_deg=world.heading_deg, altitude_m=world.dvl_altitude_m,
                       north_m=est.north_m if valid else None, east_m=est.east_m if valid else None,
                       stamp_ns=world.stamp_ns)


def _progress(items, desc: str, on: bool):
    if not on:
        return items
    from tqdm import tqdm
    return tqdm(items, desc=desc, unit="seed")


def run(capture_seeds: list[int], waypoint_seeds: list[int], settings: TaskingEvalSettings | None = None,
        progress: bool = True) -> dict:
    s = settings or TaskingEvalSettings()
    t0 = time.perf_counter()
    out = {"settings": asdict(s), "captures": capture_episodes(capture_seeds, s, progress),
           "waypoints": waypoint_looks(waypoint_seeds, s, progress)}
    out["wall_s"] = time.perf_counter() - t0
    return out
