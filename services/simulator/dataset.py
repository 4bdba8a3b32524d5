"""PASCAL VOC export of rendered seabed images (the format of the URPC dataset of paper 002).

``trepang sim dataset --out DIR --images N --seed S`` writes::

    DIR/JPEGImages/<id>.jpg
    DIR/Annotations/<id>.xml          VOC: size, and per object name/pose/truncated/difficult/bndbox
    DIR/ImageSets/Main/train.txt      ids, one per line (also val.txt, test.txt, trainval.txt)
    DIR/dataset.json                  seed, counts per class, the randomised parameters of every image

Box convention: VOC's 1-based inclusive pixel coordinates, ``xmin = round(x_min) + 1``,
``xmax = round(x_max)`` (so a loader that subtracts 1 from xmin/ymin gets back the
simulator's 0-based, end-exclusive box). ``truncated`` is 1 when the box was cut by the
image border; ``difficult`` is 1 for boxes under 10 px on their shorter side and for organisms
rendered with less than ``--min-contrast`` (10) grey levels of contrast against the seabed
without them (:meth:`Renderer.box_contrast`): the ones a labeller could not see (the boxes either
side of the line: docs/results/detector/difficult_sheet.jpg). VOC's rule then applies: not
trained on, ignored by the metric. Each object's contrast is in dataset.json.

Domain randomisation, per image unless noted: water colour and turbidity, daylight,
lamp power and cone, caustics, marine snow, noise and blur (:func:`render.random_style`);
camera height above the seabed (0.4-3.0 m) and tilt (20-75 deg, or the down camera for
10 % of images), small roll and pitch; per scene (``--images-per-scene`` views each):
seabed depth, sand colour, organism density (0.3-1.5 per m^2), organism size (x0.8-1.25)
and class mix. Boxes of organisms too dark to see (lighting gain < 0.15 at the box centre: under ~15 grey levels of contrast) are
left out. Views are aimed near a random organism so most images hold some.

Same seed, same dataset, byte for byte, in any process: every draw comes from the seed, JPEG
encoding is deterministic, and the renderer's caches are keyed by the camera's intrinsics,
not by the camera object (``Renderer._ray_key``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from shared.angles import wrap_pi
from shared.jpeg import encode_jpeg
from shared.schemas import BoundingBox
from services.simulator.camera import Camera, CameraConfig, down_camera_config
from services.simulator.render import Renderer, random_style
from services.simulator.scene import LABELS, SceneConfig, generate_scene
from services.simulator.vehicle import euler_to_quat, quat_to_rot


# A labeller's judgement, made measurable (see Renderer.box_contrast): an organism whose
# rendered contrast against the seabed without it is under this many 8-bit grey levels is
# marked ``difficult`` (VOC: not trained on, ignored by the metric), as is one under 10 px.
MIN_CONTRAST_LEVELS = 10.0
MIN_EASY_SIDE_PX = 10
# The cruise's survey legs (export_sequence): the forward camera sees ~3 m of seabed across at
# 2 m, so legs 2.5 m apart showed organisms again on the next leg, which an online counter
# without positions cannot tell from new ones (5 of 26 sea cucumbers counted twice when the
# tracker ran on the labels themselves).
SURVEY_LEG_SPACING_M = 4.0


def difficult_flags(boxes: list[BoundingBox], contrast: list[float] | None = None,
                    min_contrast: float = MIN_CONTRAST_LEVELS) -> list[bool]:
    """VOC ``difficult`` per box: under 10 px on its shorter side, or (given the measured
    contrast) less than ``min_contrast`` grey levels against the seabed."""
    levels = contrast if contrast is not None else [math.inf] * len(boxes)
    return [min(b.width, b.height) < MIN_EASY_SIDE_PX or c < min_contrast for b, c in zip(boxes, levels)]


def voc_xml(image_id: str, width: int, height: int, boxes: list[BoundingBox],
            difficult: list[bool] | None = None) -> str:
    """The VOC annotation; ``difficult[i]`` marks box i (default: :func:`difficult_flags` by size)."""
    objects = []
    for b, hard in zip(boxes, difficult if difficult is not None else difficult_flags(boxes)):
        xmin = min(width, max(1, int(round(b.x_min)) + 1))
        ymin = min(height, max(1, int(round(b.y_min)) + 1))
        xmax = min(width, max(xmin, int(round(b.x_max))))
        ymax = min(height, max(ymin, int(round(b.y_max))))
        truncated = int(b.x_min <= 0.5 or b.y_min <= 0.5 or b.x_max >= width - 0.5 or b.y_max >= height - 0.5)
        objects.append(
            "  <object>\n"
            f"    <name>{escape(b.label)}</name>\n"
            "    <pose>Unspecified</pose>\n"
            f"    <truncated>{truncated}</truncated>\n"
            f"    <difficult>{int(bool(hard))}</difficult>\n"
            f"    <object_id>{b.object_id if b.object_id is not None else -1}</object_id>\n"
            "    <bndbox>\n"
            f"      <xmin>{xmin}</xmin>\n      <ymin>{ymin}</ymin>\n"
            f"      <xmax>{xmax}</xmax>\n      <ymax>{ymax}</ymax>\n"
            "    </bndbox>\n"
            "  </object>\n")
    return ("<annotation>\n"
            "  <folder>JPEGImages</folder>\n"
            f"  <filename>{escape(image_id)}.jpg</filename>\n"
            "  <source><database>Trepang simulator</database></source>\n"
            f"  <size>\n    <width>{width}</width>\n    <height>{height}</height>\n    <depth>3</depth>\n  </size>\n"
            "  <segmented>0</segmented>\n"
            + "".join(objects) +
            "</annotation>\n")


def _parse_split(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--split must be three numbers like 0.8,0.1,0.1, got {text!r}") from None
    if len(parts) != 3 or any(p < 0 or not math.isfinite(p) for p in parts) or sum(parts) <= 0:
        raise ValueError(f"--split must be three non-negative fractions, got {text!r}")
    total = sum(parts)
    return parts[0] / total, parts[1] / total, parts[2] / total


def export(out: Path, images: int, seed: int, split: tuple[float, float, float] = (0.8, 0.1, 0.1),
           images_per_scene: int = 25, min_objects: int = 1, jpeg_quality: int = 90, width: int = 640,
           height: int = 480, overwrite: bool = False, progress: bool = True,
           min_contrast: float = MIN_CONTRAST_LEVELS, close_fraction: float = 0.0) -> dict:
    """Render ``images`` images into a VOC folder; returns the summary written to dataset.json.

    ``close_fraction`` of the forward views are taken as the fuzzy servo sees its target in
    the last metre of a capture: camera 0.25-0.7 m above the sand, tilted 30-45 deg, an
    organism ahead in the lower half of the image (60-150 px). The default views (altitude
    0.4-3 m, tilt 20-75 deg) give almost none: 0.9 % of the boxes over 70 px, and the
    full-resolution detector lost scallops at 78-90 px that the servo was closing in on
    (docs/detector.md). 0 draws no extra random numbers: older seeds render as before."""
    from tqdm import tqdm

    if images < 1:
        raise ValueError("--images must be at least 1")
    if images_per_scene < 1:
        raise ValueError("--images-per-scene must be at least 1")
    if not 0.0 <= close_fraction <= 1.0:
        raise ValueError(f"--close-fraction must be in [0, 1], got {close_fraction}")
    out = _prepare_folder(Path(out), overwrite)
    root = np.random.SeedSequence([int(seed), 0x40A6F2F0])
    master = np.random.default_rng(root)
    counts = {label: 0 for label in LABELS}
    records = []
    ids: list[str] = []
    scene = renderer = None
    bar = tqdm(total=images, desc="rendering VOC images", unit="img", disable=not progress, file=sys.stderr)
    for index in range(images):
        if index % images_per_scene == 0:
            scene, renderer = _random_scene(np.random.default_rng(master.integers(0, 2**63)), cage_size_m=8.0,
                                            density=(0.3, 1.5), size_scale=(0.8, 1.25))
        view_rng = np.random.default_rng(master.integers(0, 2**63))
        style = random_style(view_rng)
        visibility = min(6.0, 1.6 / max(style.beta[1], 1e-3))  # green transmission ~0.2
        best = None
        close = close_fraction > 0 and view_rng.random() < close_fraction
        for attempt in range(6):
            down = not close and view_rng.random() < 0.1
            if close:
                tilt = float(view_rng.uniform(30.0, 45.0))
                cam = Camera(CameraConfig(width=width, height=height, tilt_deg=tilt, max_range_m=visibility))
                altitude = float(view_rng.uniform(0.25, 0.7))
            elif down:
                cam = Camera(down_camera_config(width=width, height=height, max_range_m=visibility))
                altitude = float(view_rng.uniform(0.3, 1.2))
                tilt = 90.0
            else:
                tilt = float(view_rng.uniform(20.0, 75.0))
                cam = Camera(CameraConfig(width=width, height=height, tilt_deg=tilt, max_range_m=visibility))
                altitude = float(view_rng.uniform(0.4, 3.0))
            heading = float(view_rng.uniform(-math.pi, math.pi))
            org = scene.organisms
            look_at = org.position[view_rng.integers(len(org))] if len(org) else np.zeros(2)
            ahead = 0.0 if down else altitude / math.tan(math.radians(tilt))
            if close:   # nearer than the optical axis' footprint: the lower half of the image
                ahead *= float(view_rng.uniform(0.45, 1.0))
            offset = view_rng.normal(0.0, 0.1 if close else 0.4, 2)
            n = look_at[0] - ahead * math.cos(heading) + offset[0]
            e = look_at[1] - ahead * math.sin(heading) + offset[1]
            lim = scene.half_size - 0.5
            n, e = float(np.clip(n, -lim, lim)), float(np.clip(e, -lim, lim))
            rot = quat_to_rot(euler_to_quat(float(view_rng.normal(0, 0.05)), float(view_rng.normal(0, 0.05)),
                                            heading))
            position = np.array([n, e, scene.floor_depth_m - altitude])
            if close:   # at 0.3 m the camera's mount offset matters: place the camera, not the hull
                position = position - rot @ cam.t_body
            r_wc, centre = cam.pose(position, rot)
            boxes = cam.truth_boxes(scene, r_wc, centre)
            if best is None or len(boxes) > len(best[3]):
                best = (cam, r_wc, centre, boxes, altitude, tilt, down)
            if len(boxes) >= min_objects:
                break
        cam, r_wc, centre, boxes, altitude, tilt, down = best
        time_s = float(view_rng.uniform(0, 100))
        image_id = f"sim{seed}_{index:06d}"
        boxes, contrast, difficult = _write_view(out, image_id, renderer, cam, r_wc, centre, boxes, time_s, style,
                                                 min_contrast, jpeg_quality)
        for b in boxes:
            counts[b.label] += 1
        records.append({"id": image_id, "objects": len(boxes), "difficult": int(sum(difficult)),
                        "contrast": [round(c, 1) for c in contrast], "altitude_m": round(altitude, 3),
                        "tilt_deg": round(tilt, 1), "camera": "down" if down else "forward", "close_up": close,
                        "floor_depth_m": round(scene.floor_depth_m, 2),
                        "style": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(style).items()}})
        ids.append(image_id)
        bar.update(1)
    bar.close()
    order = master.permutation(len(ids))
    n_train = int(round(split[0] * len(ids)))
    n_val = int(round(split[1] * len(ids)))
    parts = {"train": [ids[i] for i in order[:n_train]],
             "val": [ids[i] for i in order[n_train:n_train + n_val]],
             "test": [ids[i] for i in order[n_train + n_val:]]}
    _write_splits(out, parts)
    summary = {"format": "PASCAL VOC", "source": "Trepang simulator", "seed": seed, "images": len(ids),
               "min_contrast_levels": min_contrast,
               "classes": list(LABELS), "objects": counts, "split": {k: len(v) for k, v in parts.items()},
               "width": width, "height": height, "records": records}
    (out / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary


def _random_scene(rng: np.random.Generator, cage_size_m: float, density: tuple[float, float],
                  size_scale: tuple[float, float]) -> tuple:
    """A randomised scene and its renderer (per scene: seabed depth, organism density, size and
    class mix, rocks, shells, grass), drawn from ``rng`` in a fixed order: the same draws give
    the same scene, so a seed's images never change."""
    weights = rng.dirichlet((2.0, 2.0, 2.0)) * 0.6 + 0.4 / 3
    config = SceneConfig(cage_size_m=cage_size_m, floor_depth_m=float(rng.uniform(4.0, 8.0)),
                         organism_density_per_m2=float(rng.uniform(*density)),
                         class_weights=tuple(float(w) for w in weights),
                         size_scale=float(rng.uniform(*size_scale)),
                         rock_density_per_m2=float(rng.uniform(0.3, 1.5)),
                         shell_density_per_m2=float(rng.uniform(0.5, 3.0)),
                         grass_density_per_m2=float(rng.uniform(0.0, 1.2)), patches=6)
    scene = generate_scene(int(rng.integers(0, 2**31)), config, rng)
    renderer = Renderer(scene, np.random.default_rng(rng.integers(0, 2**63)),
                        np.random.default_rng(rng.integers(0, 2**63)))
    return scene, renderer


def _prepare_folder(out: Path, overwrite: bool) -> Path:
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out} is not empty; choose another folder or pass --overwrite")
    for sub in ("JPEGImages", "Annotations", "ImageSets/Main"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    return out


def _write_view(out: Path, image_id: str, renderer: Renderer, cam: Camera, r_wc: np.ndarray, centre: np.ndarray,
                boxes: list[BoundingBox], time_s: float, style, min_contrast: float, jpeg_quality: int):
    """Render one view, label it (visible boxes, contrast, ``difficult``) and write its JPEG and XML."""
    width, height = cam.config.width, cam.config.height
    image = renderer.render(cam, r_wc, centre, time_s, float(centre[2]), style)
    boxes = renderer.visible(boxes, min_gain=0.15)
    contrast = renderer.box_contrast(boxes, cam, r_wc, centre, time_s, float(centre[2]), style)
    difficult = difficult_flags(boxes, contrast, min_contrast)
    (out / "JPEGImages" / f"{image_id}.jpg").write_bytes(encode_jpeg(image, jpeg_quality))
    (out / "Annotations" / f"{image_id}.xml").write_text(voc_xml(image_id, width, height, boxes, difficult))
    return boxes, contrast, difficult


def _write_splits(out: Path, parts: dict[str, list[str]]) -> None:
    parts = {**parts, "trainval": parts["train"] + parts["val"]}
    for name, members in parts.items():
        (out / "ImageSets" / "Main" / f"{name}.txt").write_text("".join(f"{m}\n" for m in sorted(members)))


def lawnmower_path(distance_m: np.ndarray, half_extent_m: float, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """North/east positions and headings at the given distances along a survey pattern inside
    the square ``[-half_extent, half_extent]^2``: legs along north, ``spacing`` apart in east,
    joined by half-circle turns (radius spacing / 2) that reach the square's edge, as an ROV
    pilot flies a transect survey. Past the last leg that fits, it flies back the way it came."""
    reach = half_extent_m - spacing_m / 2.0              # where a leg ends and its turn begins
    if reach <= 0:
        raise ValueError(f"a survey {2 * half_extent_m} m across cannot have legs {spacing_m} m apart")
    leg = 2.0 * reach
    turn = math.pi * spacing_m / 2.0
    n_legs = max(1, int((2.0 * half_extent_m) // spacing_m) + 1)
    period = n_legs * leg + (n_legs - 1) * turn          # one pass, first leg to last
    points = np.empty((len(distance_m), 2))
    heading = np.empty(len(distance_m))
    for i, d in enumerate(np.asarray(distance_m, float)):
        d = d % (2.0 * period)
        reverse = d >= period
        d = 2.0 * period - d if reverse else d
        k = min(int(d // (leg + turn)), n_legs - 1)
        r = d - k * (leg + turn)
        east0 = -half_extent_m + k * spacing_m
        sign = 1.0 if k % 2 == 0 else -1.0               # even legs fly north, odd ones south
        if r <= leg:
            n, e, h = sign * (-reach + r), east0, 0.0 if sign > 0 else math.pi
        else:                                            # the turn towards the next leg
            a = (r - leg) / (spacing_m / 2.0)            # 0..pi
            cn, ce = sign * reach, east0 + spacing_m / 2.0
            n = cn + sign * (spacing_m / 2.0) * math.sin(a)
            e = ce - (spacing_m / 2.0) * math.cos(a)
            h = (0.0 if sign > 0 else math.pi) + a
        if reverse:
            h += math.pi
        points[i] = (n, e)
        heading[i] = wrap_pi(h)
    return points, heading


def export_sequence(out: Path, frames: int, seed: int, fps: float = 10.0, speed_m_s: float = 0.3,
                    jpeg_quality: int = 90, width: int = 640, height: int = 480, overwrite: bool = False,
                    progress: bool = True, min_contrast: float = MIN_CONTRAST_LEVELS) -> dict:
    """A video sequence for the URPC online counting error (paper 002 eq. 24, section V.B: "the
    realization of recognition during vehicle cruising ... more robust during the vehicle moving
    and shaking"): ``frames`` consecutive forward-camera frames at ``fps`` of one scene, the
    vehicle cruising a lawnmower survey (:func:`lawnmower_path`, legs ``SURVEY_LEG_SPACING_M`` apart) at
    ``speed_m_s``, at one altitude (1.0-1.6 m) and camera tilt (35-50 deg), with a slow sway in
    roll, pitch and heave. One water style for the whole sequence; the marine snow and caustics
    move with time. Every frame is in the test split, in time order; each box carries its
    organism's ``object_id``, so the number of distinct organisms seen (eq. 24's g_i) is known.
    ``dataset.json`` marks the folder as a sequence, which is how ``trepang detector eval``
    knows to count organisms rather than boxes."""
    from tqdm import tqdm

    if frames < 1:
        raise ValueError("--images must be at least 1")
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"--fps must be positive, got {fps}")
    if not (speed_m_s > 0 and math.isfinite(speed_m_s)):
        raise ValueError(f"--speed must be positive, got {speed_m_s}")
    out = _prepare_folder(Path(out), overwrite)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E0_0E4CE]))
    # a 14 m cage, and turns 1.5 m short of its net (legs 2.75 m short): the camera looks ~2 m
    # ahead, and an 8 m cage (the stills') had it staring at the net for a third of the cruise
    scene, renderer = _random_scene(rng, cage_size_m=14.0, density=(0.5, 1.2), size_scale=(0.9, 1.2))
    # A survey is flown when it can be: the water style is drawn like the stills' but redrawn
    # until the day is bright and the lamps strong (a dark-water seed gave a cruise in which a
    # person could make out 18 organisms in 60 s, most boxes `difficult`).
    style = random_style(rng)
    while style.daylight[1] < 0.9 * 0.8 or style.lamp < 1.2:
        style = random_style(rng)
    visibility = min(6.0, 1.6 / max(style.beta[1], 1e-3))
    altitude = float(rng.uniform(1.0, 1.6))
    tilt = float(rng.uniform(35.0, 50.0))
    cam = Camera(CameraConfig(width=width, height=height, tilt_deg=tilt, max_range_m=visibility))
    sway_phase = rng.uniform(0, 2 * math.pi, 3)
    times = np.arange(frames) / fps
    points, headings = lawnmower_path(times * speed_m_s, scene.half_size - 1.5, SURVEY_LEG_SPACING_M)
    counts = {label: 0 for label in LABELS}
    records, ids = [], []
    seen: dict[int, str] = {}
    bar = tqdm(total=frames, desc="rendering the cruise", unit="frame", disable=not progress, file=sys.stderr)
    for index, (t, (n, e), heading) in enumerate(zip(times, points, headings)):
        # the hull rocks gently (a 4-6 s swell), as a cruising ROV's camera does
        roll = 0.03 * math.sin(2 * math.pi * t / 5.0 + sway_phase[0])
        pitch = 0.03 * math.sin(2 * math.pi * t / 4.0 + sway_phase[1])
        heave = 0.05 * math.sin(2 * math.pi * t / 6.0 + sway_phase[2])
        rot = quat_to_rot(euler_to_quat(roll, pitch, float(heading)))
        position = np.array([n, e, scene.floor_depth_m - altitude + heave])
        r_wc, centre = cam.pose(position, rot)
        image_id = f"seq{seed}_{index:06d}"
        boxes, contrast, difficult = _write_view(out, image_id, renderer, cam, r_wc, centre,
                                                 cam.truth_boxes(scene, r_wc, centre), float(t), style,
                                                 min_contrast, jpeg_quality)
        for b, hard in zip(boxes, difficult):
            counts[b.label] += 1
            if not hard and b.object_id is not None:
                seen[int(b.object_id)] = b.label
        records.append({"id": image_id, "time_s": round(float(t), 3), "objects": len(boxes),
                        "difficult": int(sum(difficult)), "contrast": [round(c, 1) for c in contrast],
                        "north_m": round(float(n), 3), "east_m": round(float(e), 3),
                        "heading_deg": round(math.degrees(heading), 1)})
        ids.append(image_id)
        bar.update(1)
    bar.close()
    parts = {"train": [], "val": [], "test": ids}
    _write_splits(out, parts)
    organisms = {label: sum(1 for v in seen.values() if v == label) for label in LABELS}
    summary = {"format": "PASCAL VOC", "source": "Trepang simulator", "seed": seed, "images": len(ids),
               "min_contrast_levels": min_contrast, "classes": list(LABELS), "objects": counts,
               "split": {k: len(v) for k, v in parts.items()}, "width": width, "height": height,
               "sequence": {"fps": fps, "speed_m_s": speed_m_s, "altitude_m": round(altitude, 3),
                            "tilt_deg": round(tilt, 1), "floor_depth_m": round(scene.floor_depth_m, 2),
                            "organisms_seen": organisms},
               "records": records}
    (out / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(args: argparse.Namespace) -> int:
    import logging

    try:
        min_contrast = MIN_CONTRAST_LEVELS if args.min_contrast is None else args.min_contrast
        # the stills' own options, as given (None: export()'s default)
        stills = {"--split": args.split, "--images-per-scene": args.images_per_scene,
                  "--min-objects": args.min_objects, "--close-fraction": args.close_fraction}
        given = {flag: value for flag, value in stills.items() if value is not None}
        if getattr(args, "sequence", False):
            if given:
                raise ValueError(f"{', '.join(given)} shape the independent stills, not a --sequence "
                                 "(one scene, every frame in the test split): leave them out")
            summary = export_sequence(Path(args.out), args.images, args.seed, args.fps, args.speed,
                                      args.jpeg_quality, overwrite=args.overwrite, min_contrast=min_contrast)
        else:
            options = {flag.lstrip("-").replace("-", "_"): value for flag, value in given.items()}
            if "split" in options:
                options["split"] = _parse_split(options["split"])
            summary = export(Path(args.out), args.images, args.seed, jpeg_quality=args.jpeg_quality,
                             overwrite=args.overwrite, min_contrast=min_contrast, **options)
    except (ValueError, OSError) as exc:
        print(f"trepang sim dataset: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("trepang.simulator").info("dataset written")
    print(f"wrote {summary['images']} images to {args.out}: " +
          ", ".join(f"{k} {v}" for k, v in summary["objects"].items()) +
          f"; split {summary['split']['train']}/{summary['split']['val']}/{summary['split']['test']}")
    if "sequence" in summary:
        seen = summary["sequence"]["organisms_seen"]
        print(f"a {summary['images'] / summary['sequence']['fps']:.0f} s cruise (every frame in the test split, "
              f"in time order); distinct organisms seen: " + ", ".join(f"{k} {v}" for k, v in seen.items()))
    return 0
