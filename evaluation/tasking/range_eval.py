"""Paper 001's Table II on the simulator: the range to the organism the pilot looks at, from the
detector's box in the gaze crop, against the colour-based baseline.

Paper 001 (sec. V-B) hovers a quadrotor 1, 2 and 3 m in front of the user, who looks at it; the
detector runs on the 300 x 300 crop around the gaze, and the range from the box by eq. 21 is
compared with the motion-capture truth over about 90 frames per distance (RMSE and STD, Table II).
Here, per nominal distance and frame:

* a seeded world (:class:`~services.simulator.world.World`) and one organism in it that is fully
  visible (at most ``MAX_BURIED`` buried, no sea grass drawn over it, no other organism touching
  it), the classes taken in turn;
* the vehicle teleported so that the camera centre is exactly that distance from the organism's
  centre on the seabed, seen at a random pixel of the central 80 % of the image, at a random
  heading and a small random roll and pitch (``ROLL_PITCH_MAX_DEG``), never lower than
  ``MIN_VEHICLE_ALTITUDE_M`` above the seabed (the hull clear of the sand and the DVL locked: so
  at 1 m the organism is in the lower part of the image only);
* the frame rendered and JPEG-coded as the simulator publishes it; the gaze at the organism's box
  centre plus N(0, ``GAZE_SD_PX``) px; the crop of :func:`crop_box` around it JPEG-coded again as
  the tasking service sends it to the detector; the shipped detector's boxes in the crop; the box
  at the gaze, as the gaze selector takes it (inside, or the nearest within a reach that grows
  with its score up to ``MATCH_TOLERANCE_PX``, score at least ``MIN_SCORE``), the crop enlarged
  ``CROP_SCALE`` times for the detector as gaze tasking sends it; no such box is a miss;
* the ranges: ``eq21`` (paper 001 eq. 21 with the detected class's nominal length and width),
  ``eq21_seabed`` (:func:`range_on_seabed`: eq. 21 for a footprint on the seabed off the image
  centre), ``ray`` (the ray through the box centre, eq. 22, to the seabed below the camera at the
  DVL's altitude), ``fused`` (:func:`fuse_ranges` of the two) and ``colour`` (paper 001's baseline,
  :mod:`services.gaze_tasking.colour_baseline`, on the same crop with the organism's nominal
  length: it has no classifier, so it is told the class, as paper 001's single drone class was);
  and, as a diagnostic, ``eq21_truth_box``: eq. 21 on the organism's truth box, what a perfect
  detector would give, which separates eq. 21's own error (an oblique view of a body lying at any
  heading) from the detector's.

The attitude the geometry uses is the autopilot's (AHRS noise), the altitude the DVL model's: the
truth plus N(0, 1 cm + 0.5 %) (services/simulator/dvl.py). Two size settings: ``nominal`` (every
organism of the scene made its class's :data:`NOMINAL_SIZE_M` before the seabed texture is
drawn: eq. 21's assumption holds) and ``drawn`` (the sizes the scene drew: sea cucumbers 10-25 cm,
the real spread). Both use the same worlds and organisms (chosen on their drawn sizes) and the
same pose draws, so they differ in size only (and in a pose where one setting refused a draw).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.gaze_tasking.colour_baseline import colour_range
from services.gaze_tasking.selection import Box, GazeSelector, SelectionSettings
from services.gaze_tasking.geometry import (NOMINAL_SIZE_M, CameraModel, crop_box, enlarge, fuse_ranges, gaze_on_box,
                                            gaze_ray, range_eq21, range_on_seabed, ray_range, rotation_body_to_ned)
from services.simulator.scene import LABELS, ORGANISM_SIZES
from services.simulator.vehicle import euler_to_quat
from services.simulator.world import World, WorldConfig
from shared.jpeg import decode_image, encode_jpeg

DISTANCES_M = (1.0, 2.0, 3.0)
METHODS = ("eq21", "eq21_seabed", "ray", "fused", "colour")
DETECTOR_METHODS = ("eq21", "eq21_seabed", "ray", "fused")
# eq. 21 on the organism's truth box with its class's nominal size: what a perfect detector would
# give, so the table separates eq. 21's own error (oblique view, heading, size) from the detector's
TRUTH_BOX = "eq21_truth_box"
SIZE_SETTINGS = ("nominal", "drawn")
# Paper 001's Table II (m): its detector with eq. 21 ("Ours") and the colour-based baseline.
PAPER_TABLE_II = {
    "frames": (106, 122, 91),
    "ours": {"rmse": (0.109, 0.125, 0.297), "std": (0.054, 0.074, 0.106)},
    "colour": {"rmse": (0.524, 0.594, 0.953), "std": (0.447, 0.440, 0.810)},
}
JPEG_QUALITY = 85               # the simulator's camera stream
GAZE_SD_PX = 10.0               # the gaze's offset from the organism's centre: tracker error and where the eye rests
CROP_SCALE = 2.0                # gaze tasking's crop enlargement (GazeTaskingSettings.crop_scale)
MATCH_TOLERANCE_PX = SelectionSettings().tolerance_px   # the gaze selector's cross-check (selection.py)
MIN_SCORE = SelectionSettings().min_score
MAX_BURIED = 0.1                # "fully visible": at most a tenth of the length under the sand
ROLL_PITCH_MAX_DEG = 5.0        # a hovering BlueROV2's attitude wobble
MIN_VEHICLE_ALTITUDE_M = 0.45   # the hull's bottom 0.32 m clear and the DVL (>= 0.3 m) locked
IMAGE_MARGIN = 0.1              # the organism's centre lies in the central 80 % of each axis
CAGE_MARGIN_M = 4.0             # organisms this far inside the net: the vehicle stays in the cage
POSE_TRIES = 40
WORLD_TRIES = 20


@dataclass(frozen=True)
class Pose:
    roll: float
    pitch: float
    yaw: float
    u_px: float
    v_px: float
    position_ned: np.ndarray
    camera_ned: np.ndarray


def camera_model(world: World) -> CameraModel:
    """The geometry's camera for the world's forward camera (its calibration, as on the vehicle)."""
    c = world.camera.config
    return CameraModel.from_hfov(c.width, c.height, c.hfov_deg, tilt_deg=c.tilt_deg, mount_body=tuple(c.mount_body))


def set_nominal_sizes(world: World) -> None:
    """Every organism at its class's nominal length and width (height by the class's ratio)."""
    org = world.scene.organisms
    for index, label in enumerate(LABELS):
        mask = org.label_index == index
        length, width = NOMINAL_SIZE_M[label]
        org.length[mask], org.width[mask] = length, width
        org.height[mask] = length * ORGANISM_SIZES[label][2]


def make_world(seed: int) -> World:
    """A seeded world without its renderer yet: the renderer paints the organisms into the seabed
    texture once, when it is built, so sizes must be set before :func:`draw_seabed`."""
    return World(WorldConfig(seed=seed, camera=False, currents=False))


def draw_seabed(world: World, size: str) -> None:
    if size == "nominal":
        set_nominal_sizes(world)
    elif size != "drawn":
        raise ValueError(f"size setting {size!r} is not one of {SIZE_SETTINGS}")
    world._build_renderer()


def eligible_targets(world: World, label: str) -> list[int]:
    """Organisms of ``label`` that are fully visible: barely buried, no grass over them, none
    touching, and far enough inside the cage for the vehicle to stand 3 m off in any direction."""
    scene, org = world.scene, world.scene.organisms
    d = scene.distractors
    grass = d.position[d.kind == 2]
    grass_size = d.size[d.kind == 2]
    limit = scene.half_size - CAGE_MARGIN_M
    out = []
    for i in np.flatnonzero((org.label_index == LABELS.index(label)) & org.alive & (org.buried <= MAX_BURIED)):
        p = org.position[i]
        if np.abs(p).max() > limit:
            continue
        others = np.delete(np.arange(len(org)), i)
        gaps = np.hypot(*(org.position[others] - p).T) - 0.6 * (org.length[others] + org.length[i])
        if np.any(gaps < 0.02):
            continue
        if len(grass) and np.any(np.hypot(*(grass - p).T) < grass_size + org.length[i] / 2):
            continue
        out.append(int(i))
    return out


def draw_pose(world: World, camera: CameraModel, target: int, range_m: float, rng: np.random.Generator) -> Pose | None:
    """A vehicle pose that sees the target's centre at a random pixel of the central image at
    ``range_m`` from the camera centre (None when the draw puts the vehicle too low)."""
    limit = math.radians(ROLL_PITCH_MAX_DEG)
    roll, pitch = rng.uniform(-limit, limit, 2)
    yaw = rng.uniform(-math.pi, math.pi)
    u = rng.uniform(IMAGE_MARGIN, 1.0 - IMAGE_MARGIN) * camera.width
    v = rng.uniform(IMAGE_MARGIN, 1.0 - IMAGE_MARGIN) * camera.height
    rot = rotation_body_to_ned(roll, pitch, yaw)
    ray = gaze_ray(camera, u, v, rot)
    floor = world.scene.floor_depth_m
    organism = np.array([*world.scene.organisms.position[target], floor])
    camera_ned = organism - range_m * ray
    position = camera_ned - rot @ np.asarray(camera.mount_body)
    if ray[2] <= 0 or floor - position[2] < MIN_VEHICLE_ALTITUDE_M or position[2] < 0.3:
        return None
    return Pose(roll, pitch, yaw, u, v, position, camera_ned)


def teleport(world: World, pose: Pose) -> None:
    world.vehicle.state.position = pose.position_ned.copy()
    world.vehicle.state.quaternion = euler_to_quat(pose.roll, pose.pitch, pose.yaw)
    world.vehicle.state.velocity = np.zeros(6)
    world.sensors.update(world.vehicle, world.config.physics_dt)


def whole_box(box, width: int, height: int) -> bool:
    return box.x_min > 0.5 and box.y_min > 0.5 and box.x_max < width - 0.5 and box.y_max < height - 0.5


def target_box(boxes, object_id: int, width: int, height: int):
    """The target's truth box when it is whole in the image (None: clipped, unlit or unseen)."""
    for box in boxes:
        if box.object_id == object_id and whole_box(box, width, height):
            return box
    return None


@dataclass
class PlacedFrame:
    """One frame ready to evaluate: the world posed, its JPEG-coded frame and the target's truth."""

    world: World
    camera: CameraModel
    target: int
    label: str
    pose: Pose
    image_bgr: np.ndarray
    truth_box: Any
    world_seed: int


def pose_and_render(world: World, camera: CameraModel, target: int, range_m: float,
                    rng: np.random.Generator) -> tuple[Pose, np.ndarray, Any] | None:
    object_id = int(world.scene.organisms.object_id[target])
    for _ in range(POSE_TRIES):
        pose = draw_pose(world, camera, target, range_m, rng)
        if pose is None:
            continue
        teleport(world, pose)
        if target_box(world.truth_boxes(), object_id, camera.width, camera.height) is None:
            continue
        image, boxes = world.render("forward")
        truth = target_box(boxes, object_id, camera.width, camera.height)
        if truth is not None:
            published = decode_image(encode_jpeg(image, JPEG_QUALITY), "bgr")
            return pose, published, truth
    return None


def place_frame(seed: int, distance_index: int, frame_index: int, range_m: float, label: str,
                size: str) -> PlacedFrame:
    """The frame's world, organism and pose: the same for both size settings (the draws depend
    on the seed, the distance and the frame only; a world without a usable organism is skipped)."""
    for attempt in range(WORLD_TRIES):
        entropy = [int(seed), distance_index, frame_index, attempt]
        world_seed = int(np.random.SeedSequence(entropy).generate_state(1)[0] % 2**31)
        world = make_world(world_seed)
        targets = eligible_targets(world, label)
        if not targets:
            continue
        draw_seabed(world, size)
        camera = camera_model(world)
        rng = np.random.default_rng(entropy)
        target = int(targets[rng.integers(len(targets))])
        found = pose_and_render(world, camera, target, range_m, rng)
        if found is not None:
            return PlacedFrame(world, camera, target, label, *found, world_seed)
    raise RuntimeError(f"no {label} could be placed at {range_m:g} m in {WORLD_TRIES} worlds (seed {seed})")


def jpeg_crop(frame_bgr: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The crop as the detector receives it: cut from the published frame, JPEG-coded, RGB."""
    x0, y0, x1, y1 = box
    return decode_image(encode_jpeg(np.ascontiguousarray(frame_bgr[y0:y1, x0:x1]), JPEG_QUALITY), "rgb")


def match_gaze(boxes: np.ndarray, scores: np.ndarray, gaze: tuple[float, float]) -> int | None:
    """Paper 001's cross-check as gaze tasking makes it (GazeSelector.looked_at: the box holding
    the gaze, else the nearest within a reach that grows with the box's score)."""
    candidates = [Box(*map(float, box), score=float(score)) for box, score in zip(boxes, scores)]
    chosen = GazeSelector().looked_at(gaze[0], gaze[1], candidates)
    return None if chosen is None else candidates.index(chosen)


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def camera_height_from_dvl(world: World, rot_est: np.ndarray, rng: np.random.Generator) -> float:
    """The camera's height above the seabed from a DVL ping: the transducer's altitude (truth plus
    the DVL model's N(0, 1 cm + 0.5 %)) and the lever arm to the camera along the vertical."""
    dvl = world.config.dvl_config
    rot_true = world.vehicle.rotation()
    transducer_depth = world.vehicle.state.position[2] + rot_true[2] @ np.asarray(dvl.mount_body)
    altitude = world.scene.floor_depth_m - transducer_depth
    altitude += rng.standard_normal() * (dvl.altitude_noise_m + dvl.altitude_noise_fraction * altitude)
    lever = np.asarray(dvl.mount_body) - np.asarray(world.camera.config.mount_body)
    return float(altitude + rot_est[2] @ lever)


def timed(fn, *args):
    start = time.perf_counter()
    value = fn(*args)
    return value, (time.perf_counter() - start) * 1000.0


def detector_ranges(frame: PlacedFrame, box: np.ndarray, label: str, rot_est: np.ndarray,
                    camera_height_m: float) -> tuple[dict[str, float | None], dict[str, float]]:
    """eq21, eq21_seabed, ray and fused for one detected box (full-frame pixels), and their times."""
    cam = frame.camera
    length, width = NOMINAL_SIZE_M[label]
    box_w, box_h = float(box[2] - box[0]), float(box[3] - box[1])
    centre_u, centre_v = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    ranges, times = {}, {}
    ranges["eq21"], times["eq21"] = timed(range_eq21, cam.focal, length, width, box_h, box_w)

    def seabed() -> float:
        ray = gaze_ray(cam, centre_u, centre_v, rot_est)
        axis = rot_est @ cam.body_from_camera()[:, 2]
        return range_on_seabed(cam.focal, length, width, box_h, box_w, ray, axis)

    def ray_only() -> float | None:
        return ray_range(gaze_ray(cam, centre_u, centre_v, rot_est), camera_height_m)

    ranges["eq21_seabed"], times["eq21_seabed"] = timed(seabed)
    ranges["ray"], times["ray"] = timed(ray_only)
    ranges["fused"], fuse_ms = timed(fuse_ranges, ranges["eq21_seabed"], ranges["ray"])
    times["fused"] = times["eq21_seabed"] + times["ray"] + fuse_ms
    return ranges, times


def line_of_sight(frame: PlacedFrame) -> tuple[float, float]:
    """The true range (camera centre to the organism's centre on the seabed, m) and its depression
    below the horizontal (deg)."""
    world = frame.world
    sight = np.array([*world.scene.organisms.position[frame.target], world.scene.floor_depth_m]) - frame.pose.camera_ned
    distance = float(np.linalg.norm(sight))
    return distance, math.degrees(math.asin(sight[2] / distance))


def base_record(frame: PlacedFrame, gaze: tuple[float, float], crop: tuple[int, int, int, int],
                camera_height_m: float) -> dict[str, Any]:
    truth, org = frame.truth_box, frame.world.scene.organisms
    true_range, depression = line_of_sight(frame)
    length, width = NOMINAL_SIZE_M[frame.label]
    box_h, box_w = truth.y_max - truth.y_min, truth.x_max - truth.x_min
    return {
        "world_seed": frame.world_seed, "label": frame.label, "object_id": int(truth.object_id),
        "true_range_m": true_range, "depression_deg": depression,
        "length_m": float(org.length[frame.target]), "width_m": float(org.width[frame.target]),
        "image_uv_px": [frame.pose.u_px, frame.pose.v_px], "gaze_px": list(gaze),
        "attitude_deg": [math.degrees(a) for a in (frame.pose.roll, frame.pose.pitch, frame.pose.yaw)],
        "camera_height_m": camera_height_m, "truth_box": [truth.x_min, truth.y_min, truth.x_max, truth.y_max],
        "crop": list(crop), "ranges": {TRUTH_BOX: range_eq21(frame.camera.focal, length, width, box_h, box_w)},
        "times_ms": {},
    }


def evaluate_frame(frame: PlacedFrame, detector, rng: np.random.Generator) -> dict[str, Any]:
    """One frame's record: the gaze, the crop, the matched box and every method's range and time."""
    cam, truth = frame.camera, frame.truth_box
    gaze = (0.5 * (truth.x_min + truth.x_max) + rng.normal(0.0, GAZE_SD_PX),
            0.5 * (truth.y_min + truth.y_max) + rng.normal(0.0, GAZE_SD_PX))
    crop = crop_box(gaze[0] / cam.width, gaze[1] / cam.height, cam.width, cam.height)
    in_crop = (gaze[0] - crop[0], gaze[1] - crop[1])
    crop_rgb, crop_ms = timed(jpeg_crop, frame.image_bgr, crop)
    # as gaze tasking asks: the crop enlarged CROP_SCALE times (far organisms seen as near ones)
    big = decode_image(encode_jpeg(enlarge(crop_rgb[:, :, ::-1], CROP_SCALE), 90), "rgb")
    prediction, detect_ms = timed(detector.predict, big)
    prediction.boxes = prediction.boxes / CROP_SCALE
    readings = frame.world.sensors.readings
    rot_est = rotation_body_to_ned(readings.roll, readings.pitch, readings.yaw)
    camera_height = camera_height_from_dvl(frame.world, rot_est, rng)
    record = base_record(frame, gaze, crop, camera_height)
    record["times_ms"].update(crop_jpeg=crop_ms, detector=detect_ms)
    match = match_gaze(prediction.boxes, prediction.scores, in_crop)
    record["detected"] = None
    record["ranges"].update({m: None for m in DETECTOR_METHODS})
    if match is not None:
        box = prediction.boxes[match] + np.array([crop[0], crop[1], crop[0], crop[1]])
        label = detector.classes[int(prediction.labels[match])]
        record["detected"] = {"box": box.tolist(), "label": label, "score": float(prediction.scores[match]),
                              "iou_with_truth": iou(box, record["truth_box"])}
        ranges, times = detector_ranges(frame, box, label, rot_est, camera_height)
        record["ranges"].update(ranges)
        record["times_ms"].update(times)
    colour, record["times_ms"]["colour"] = timed(colour_range, crop_rgb, in_crop, cam.focal,
                                                 NOMINAL_SIZE_M[frame.label][0])
    record["ranges"]["colour"] = colour.range_m
    record["colour"] = {"reason": colour.reason, "major_axis_px": colour.major_axis_px,
                        "threshold_delta_e": colour.threshold_delta_e}
    return record


def error_stats(records: list[dict], method: str) -> dict[str, Any]:
    """Table II's figures for one method over the frames of one distance: RMSE, STD of the error,
    mean error (bias), frames used and frames without a range."""
    errors = np.array([r["ranges"][method] - r["true_range_m"] for r in records if r["ranges"][method] is not None])
    truths = np.array([r["true_range_m"] for r in records if r["ranges"][method] is not None])
    out: dict[str, Any] = {"frames": len(errors), "misses": len(records) - len(errors)}
    if len(errors):
        out.update(rmse=float(np.sqrt(np.mean(errors ** 2))), std=float(np.std(errors)),
                   mean_error=float(np.mean(errors)), median_abs_error=float(np.median(np.abs(errors))),
                   rel_rmse=float(np.sqrt(np.mean((errors / truths) ** 2))))
    else:
        out.update(rmse=None, std=None, mean_error=None, median_abs_error=None, rel_rmse=None)
    return out


def summarise(records: list[dict], classes: tuple[str, ...]) -> dict[str, Any]:
    """Per distance: every method's error statistics, overall and per class, and the detector's
    matches that were another organism or the sand (a box at the gaze that is not the target)."""
    out = {}
    for distance in DISTANCES_M:
        rows = [r for r in records if r["distance_m"] == distance]
        if not rows:
            continue
        matched = [r for r in rows if r["detected"] is not None]
        out[f"{distance:g}"] = {
            "frames": len(rows),
            "wrong_box": int(sum(r["detected"]["iou_with_truth"] < 0.3 for r in matched)),
            "wrong_class": int(sum(r["detected"]["label"] != r["label"] for r in matched)),
            "methods": {m: error_stats(rows, m) for m in (*METHODS, TRUTH_BOX)},
            "by_class": {c: {m: error_stats([r for r in rows if r["label"] == c], m) for m in METHODS}
                         for c in classes if any(r["label"] == c for r in rows)},
        }
    return out


def timing_summary(records: list[dict]) -> dict[str, dict[str, float]]:
    """Per-frame time of each step (ms, mean and median over the frames that ran it). A detector
    method's full cost is the crop's JPEG, the detector and its own arithmetic."""
    keys = sorted({k for r in records for k in r["times_ms"]})
    out = {}
    for key in keys:
        values = np.array([r["times_ms"][key] for r in records if key in r["times_ms"]])
        out[key] = {"mean_ms": float(values.mean()), "median_ms": float(np.median(values)), "frames": len(values)}
    return out


def load_detector(model: Path | None = None):
    import torch

    from services.detector.inference import DEFAULT_MODEL, Detector

    torch.set_num_threads(1)
    return Detector(model or DEFAULT_MODEL, "cpu")


def range_table(frames_per_distance: int = 90, seed: int = 0, sizes: tuple[str, ...] = SIZE_SETTINGS,
                progress: bool = True, classes: tuple[str, ...] = LABELS, detector=None) -> dict[str, Any]:
    """Paper 001's Table II on the simulator (see the module docstring): per size setting and
    nominal distance, ``frames_per_distance`` frames; JSON-able results with every frame's record."""
    from tqdm import tqdm

    detector = detector or load_detector()
    total = len(sizes) * len(DISTANCES_M) * frames_per_distance
    bar = tqdm(total=total, desc="range eval", unit="frame", file=sys.stderr, disable=not progress)
    result: dict[str, Any] = {
        "paper": "001 sec. V-B, Table II", "seed": seed, "frames_per_distance": frames_per_distance,
        "classes": list(classes), "detector": detector.name,
        "settings": {"jpeg_quality": JPEG_QUALITY, "gaze_sd_px": GAZE_SD_PX, "match_tolerance_px": MATCH_TOLERANCE_PX,
                     "min_score": MIN_SCORE, "max_buried": MAX_BURIED, "roll_pitch_max_deg": ROLL_PITCH_MAX_DEG,
                     "min_vehicle_altitude_m": MIN_VEHICLE_ALTITUDE_M, "image_margin": IMAGE_MARGIN,
                     "nominal_size_m": {k: list(v) for k, v in NOMINAL_SIZE_M.items()}},
        "paper_table_ii": PAPER_TABLE_II, "sizes": {},
    }
    for size in sizes:
        records = []
        for d_index, distance in enumerate(DISTANCES_M):
            for k in range(frames_per_distance):
                label = classes[k % len(classes)]
                frame = place_frame(seed, d_index, k, distance, label, size)
                record = evaluate_frame(frame, detector, np.random.default_rng([seed, d_index, k, 99]))
                record.update(distance_m=distance, frame=k)
                records.append(record)
                bar.update(1)
        result["sizes"][size] = {"summary": summarise(records, classes), "timing": timing_summary(records),
                                 "records": records}
    bar.close()
    return result


METHOD_NAMES = {
    "eq21": "eq. 21 (paper 001's method)",
    "eq21_seabed": "eq. 21 on the seabed",
    "ray": "seabed ray (DVL altitude)",
    "fused": "fused (eq. 21 on the seabed + ray)",
    "colour": "colour baseline (ellipse major axis)",
    TRUTH_BOX: "(diagnostic) eq. 21 on the truth box, every frame",
}
PAPER_ROWS = {"eq21": "ours", "colour": "colour"}


def _cell(value: float | None, paper: float | None = None) -> str:
    text = "-" if value is None else f"{value:.3f}"
    return text if paper is None else f"{text} ({paper:.3f})"


def size_table(summary: dict[str, Any]) -> list[str]:
    """One size setting in Table II's layout: per method RMSE, STD, mean error and frames used;
    the paper's figure in brackets where Table II has one."""
    keys = [f"{d:g}" for d in DISTANCES_M if f"{d:g}" in summary]
    lines = ["| | " + " | ".join(f"{k} m" for k in keys) + " |", "| --- |" + " --- |" * len(keys)]
    frames = [str(summary[k]["frames"]) for k in keys]
    lines.append("| frames (paper 001's) | " + " | ".join(
        f"{f} ({PAPER_TABLE_II['frames'][DISTANCES_M.index(float(k))]})" for f, k in zip(frames, keys)) + " |")
    lines.append("| detector box at the gaze not the organism (wrong class) | " + " | ".join(
        f"{summary[k]['wrong_box']} ({summary[k]['wrong_class']})" for k in keys) + " |")
    for method in METHODS:
        paper = PAPER_TABLE_II.get(PAPER_ROWS.get(method, ""), {})
        for stat, label in (("rmse", "RMSE"), ("std", "STD"), ("mean_error", "mean error")):
            cells = []
            for k in keys:
                figures = paper.get(stat)
                cells.append(_cell(summary[k]["methods"][method][stat],
                                   figures[DISTANCES_M.index(float(k))] if figures else None))
            lines.append(f"| {METHOD_NAMES[method]} {label} | " + " | ".join(cells) + " |")
        lines.append(f"| {METHOD_NAMES[method]} frames used / no range | " + " | ".join(
            f"{summary[k]['methods'][method]['frames']} / {summary[k]['methods'][method]['misses']}" for k in keys)
            + " |")
    for stat, label in (("rmse", "RMSE"), ("mean_error", "mean error")):
        lines.append(f"| {METHOD_NAMES[TRUTH_BOX]} {label} | " + " | ".join(
            _cell(summary[k]["methods"][TRUTH_BOX][stat]) for k in keys) + " |")
    return lines


def class_table(summary: dict[str, Any], methods: tuple[str, ...] = ("eq21", "eq21_seabed", "colour")) -> list[str]:
    """eq. 21's and the baseline's RMSE per class (frames used in brackets)."""
    keys = [f"{d:g}" for d in DISTANCES_M if f"{d:g}" in summary]
    classes = sorted({c for k in keys for c in summary[k]["by_class"]}, key=LABELS.index)
    lines = ["| method, class | " + " | ".join(f"{k} m" for k in keys) + " |", "| --- |" + " --- |" * len(keys)]
    for method in methods:
        for c in classes:
            cells = []
            for k in keys:
                stats = summary[k]["by_class"].get(c, {}).get(method)
                cells.append("-" if not stats or stats["rmse"] is None else f"{stats['rmse']:.3f} ({stats['frames']})")
            lines.append(f"| {method}, {c} | " + " | ".join(cells) + " |")
    return lines


def timing_table(timing: dict[str, dict[str, float]]) -> list[str]:
    """Per-frame time of each method (ms): its own arithmetic, and with the crop's JPEG and the
    detector it needs (the colour baseline needs neither)."""
    base = timing["crop_jpeg"]["mean_ms"] + timing["detector"]["mean_ms"]
    lines = ["| method | own ms / frame | with crop JPEG + detector |", "| --- | --- | --- |"]
    for method in METHODS:
        if method not in timing:
            continue
        own = timing[method]["mean_ms"]
        total = "-" if method == "colour" else f"{own + base:.1f}"
        lines.append(f"| {METHOD_NAMES[method]} | {own:.3f} | {total} |")
    lines.append(f"| (crop JPEG {timing['crop_jpeg']['mean_ms']:.1f} ms, detector "
                 f"{timing['detector']['mean_ms']:.1f} ms) | | |")
    return lines


def format_table(result: dict[str, Any]) -> str:
    """Markdown: Table II per size setting, the RMSE per class, and the per-frame times."""
    titles = {"nominal": "(a) organisms at the nominal size", "drawn": "(b) organisms at their drawn sizes"}
    parts = [f"Range error (m) against the truth, paper 001's Table II figures in brackets "
             f"({result['frames_per_distance']} frames per distance, seed {result['seed']}, "
             f"detector {result['detector']}).", ""]
    for size, block in result["sizes"].items():
        parts += [f"### {titles.get(size, size)}", "", *size_table(block["summary"]), "",
                  "RMSE per class (frames used):", "", *class_table(block["summary"]), "",
                  "Time per frame (2 cores, one torch thread):", "", *timing_table(block["timing"]), ""]
    return "\n".join(parts)


def plot_ranges(result: dict[str, Any], path: Path) -> Path:
    """Per size setting: estimated against true range for each method (jittered, the line of no
    error) and the error's box plot per distance and method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(result["sizes"])
    colours = dict(zip(METHODS, ("tab:blue", "tab:orange", "tab:grey", "tab:green", "tab:red")))
    fig, axes = plt.subplots(len(sizes), 2, figsize=(13, 4.8 * len(sizes)), squeeze=False)
    for row, size in enumerate(sizes):
        records = result["sizes"][size]["records"]
        scatter, box = axes[row]
        for m_index, method in enumerate(METHODS):
            pts = [(r["true_range_m"], r["ranges"][method]) for r in records if r["ranges"][method] is not None]
            if not pts:
                continue
            x, y = np.array(pts).T
            jitter = (m_index - (len(METHODS) - 1) / 2) * 0.09
            scatter.scatter(x + jitter, np.minimum(y, 6.0), s=9, alpha=0.55, color=colours[method],
                            label=METHOD_NAMES[method])
        # the truth of each group (the methods are spread sideways, so no diagonal)
        scatter.hlines(DISTANCES_M, [d - 0.3 for d in DISTANCES_M], [d + 0.3 for d in DISTANCES_M],
                       color="black", lw=1.0, label="true range")
        scatter.set_xlim(0.5, 3.5)
        scatter.set_ylim(0, 6.05)
        scatter.set_xlabel("true range (m); the methods side by side")
        scatter.set_ylabel("estimated range (m), clipped at 6")
        scatter.set_title(f"{size} sizes: estimated vs true range", fontsize=10)
        scatter.legend(fontsize=7, loc="upper left")
        data, positions, face = [], [], []
        for d_index, distance in enumerate(DISTANCES_M):
            rows = [r for r in records if r["distance_m"] == distance]
            for m_index, method in enumerate(METHODS):
                errors = [r["ranges"][method] - r["true_range_m"] for r in rows if r["ranges"][method] is not None]
                data.append(errors or [np.nan])
                positions.append(d_index * (len(METHODS) + 1) + m_index)
                face.append(colours[method])
                box.text(positions[-1], -1.95, f"{len(errors)}/{len(rows)}", ha="center", va="bottom",
                         fontsize=6, rotation=90, bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.5})
        parts = box.boxplot(data, positions=positions, widths=0.8, patch_artist=True, showfliers=True,
                            flierprops={"markersize": 2})
        for patch, colour in zip(parts["boxes"], face):
            patch.set_facecolor(colour)
            patch.set_alpha(0.6)
        centre = (len(METHODS) - 1) / 2
        box.set_xticks([d * (len(METHODS) + 1) + centre for d in range(len(DISTANCES_M))],
                       [f"{d:g} m" for d in DISTANCES_M])
        box.axhline(0.0, color="black", lw=0.8)
        box.set_ylim(-2.0, 2.5)
        box.set_ylabel("range error (m), estimated - true")
        box.set_title(f"{size} sizes: error per distance (colours as left; frames with a range / all)",
                      fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


HELP = """Paper 001's Table II on the simulator: the range to the organism the pilot looks at.

Per nominal distance (1, 2, 3 m) and frame: a seeded world, one fully visible organism (the
classes in turn), the vehicle placed so that the camera is exactly that far from it, the organism
at a random pixel of the central 80 % of the image, a random heading and a small roll and pitch;
the gaze at its box plus N(0, 10 px); the 267 x 267 crop JPEG-coded for the shipped detector; the
box at the gaze. Ranges: eq21 (paper 001 eq. 21, the class's nominal size), eq21_seabed (eq. 21
for a footprint on the seabed off the image centre), ray (the ray through the box to the seabed at
the DVL's altitude), fused (the two combined) and colour (paper 001's colour-segmentation and
ellipse baseline on the same crop). Two size settings: nominal (every organism at its class's
nominal size) and drawn (the scene's real spread, sea cucumbers 10-25 cm). Prints the table;
--json keeps every frame, --plot draws estimated vs true ranges and the errors per distance."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=90, help="frames per distance and size setting (default 90, "
                                                               "as paper 001's 'over 90 frames per sequence')")
    parser.add_argument("--seed", type=int, default=0, help="seed of the worlds, poses and gaze errors (default 0)")
    parser.add_argument("--sizes", default="nominal,drawn",
                        help="comma list of size settings: nominal, drawn (default both)")
    parser.add_argument("--classes", default=",".join(LABELS),
                        help=f"comma list of classes looked at, in turn (default {','.join(LABELS)})")
    parser.add_argument("--detector-model", type=Path, default=None, help="detector checkpoint (default: shipped)")
    parser.add_argument("--json", type=Path, default=None, help="write the results with every frame's record here")
    parser.add_argument("--plot", type=Path, default=None, help="write the figure (PNG) here")
    parser.add_argument("--markdown", type=Path, default=None, help="write the markdown tables here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _choices(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    chosen = tuple(t.strip() for t in text.split(",") if t.strip())
    unknown = [c for c in chosen if c not in allowed]
    if unknown or not chosen:
        raise SystemExit(f"range_eval: unknown {what} {unknown or text!r}; choose from {', '.join(allowed)}")
    return chosen


def run(args: argparse.Namespace) -> int:
    if args.frames < 1:
        raise SystemExit("range_eval: --frames must be at least 1")
    sizes = _choices(args.sizes, SIZE_SETTINGS, "size setting")
    classes = _choices(args.classes, LABELS, "class")
    result = range_table(args.frames, args.seed, sizes, not args.no_progress, classes,
                         load_detector(args.detector_model))
    table = format_table(result)
    print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table + "\n")
    if args.plot:
        plot_ranges(result, args.plot)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.tasking.range_eval", description=HELP,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
