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
without them (:meth:`Renderer.box_contrast`): the ones a labeller could not see (crops by
contrast level in docs/detector_report/contrast_levels.jpg). VOC's rule then applies: not
trained on, ignored by the metric. Each object's contrast is in dataset.json.

Domain randomisation, per image unless noted: water colour and turbidity, daylight,
lamp power and cone, caustics, marine snow, noise and blur (:func:`render.random_style`);
camera height above the seabed (0.4-3.0 m) and tilt (20-75 deg, or the down camera for
10 % of images), small roll and pitch; per scene (``--images-per-scene`` views each):
seabed depth, sand colour, organism density (0.3-1.5 per m^2), organism size (x0.8-1.25)
and class mix. Boxes of organisms too dark to see (lighting gain < 0.15 at the box centre: under ~15 grey levels of contrast) are
left out. Views are aimed near a random organism so most images hold some.

Same seed, same dataset, byte for byte (JPEG encoding is deterministic).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from xml.sax.saxutils import escape

import cv2
import numpy as np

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
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out} is not empty; choose another folder or pass --overwrite")
    for sub in ("JPEGImages", "Annotations", "ImageSets/Main"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    root = np.random.SeedSequence([int(seed), 0x40A6F2F0])
    master = np.random.default_rng(root)
    counts = {label: 0 for label in LABELS}
    records = []
    ids: list[str] = []
    scene = renderer = None
    bar = tqdm(total=images, desc="rendering VOC images", unit="img", disable=not progress, file=sys.stderr)
    for index in range(images):
        if index % images_per_scene == 0:
            scene_rng = np.random.default_rng(master.integers(0, 2**63))
            weights = scene_rng.dirichlet((2.0, 2.0, 2.0)) * 0.6 + 0.4 / 3
            config = SceneConfig(cage_size_m=8.0, floor_depth_m=float(scene_rng.uniform(4.0, 8.0)),
                                 organism_density_per_m2=float(scene_rng.uniform(0.3, 1.5)),
                                 class_weights=tuple(float(w) for w in weights),
                                 size_scale=float(scene_rng.uniform(0.8, 1.25)),
                                 rock_density_per_m2=float(scene_rng.uniform(0.3, 1.5)),
                                 shell_density_per_m2=float(scene_rng.uniform(0.5, 3.0)),
                                 grass_density_per_m2=float(scene_rng.uniform(0.0, 1.2)), patches=6)
            scene = generate_scene(int(scene_rng.integers(0, 2**31)), config, scene_rng)
            renderer = Renderer(scene, np.random.default_rng(scene_rng.integers(0, 2**63)),
                                np.random.default_rng(scene_rng.integers(0, 2**63)))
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
        image = renderer.render(cam, r_wc, centre, time_s, float(centre[2]), style)
        boxes = renderer.visible(boxes, min_gain=0.15)
        contrast = renderer.box_contrast(boxes, cam, r_wc, centre, time_s, float(centre[2]), style)
        difficult = difficult_flags(boxes, contrast, min_contrast)
        image_id = f"sim{seed}_{index:06d}"
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        (out / "JPEGImages" / f"{image_id}.jpg").write_bytes(jpeg.tobytes())
        (out / "Annotations" / f"{image_id}.xml").write_text(voc_xml(image_id, width, height, boxes, difficult))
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
    parts["trainval"] = parts["train"] + parts["val"]
    for name, members in parts.items():
        (out / "ImageSets" / "Main" / f"{name}.txt").write_text("".join(f"{m}\n" for m in sorted(members)))
    summary = {"format": "PASCAL VOC", "source": "Trepang simulator", "seed": seed, "images": len(ids),
               "min_contrast_levels": min_contrast,
               "classes": list(LABELS), "objects": counts, "split": {k: len(v) for k, v in parts.items()},
               "width": width, "height": height, "records": records}
    (out / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(args: argparse.Namespace) -> int:
    import logging

    try:
        split = _parse_split(args.split)
        summary = export(Path(args.out), args.images, args.seed, split, args.images_per_scene, args.min_objects,
                         args.jpeg_quality, overwrite=args.overwrite,
                         min_contrast=MIN_CONTRAST_LEVELS if args.min_contrast is None else args.min_contrast,
                         close_fraction=args.close_fraction)
    except (ValueError, OSError) as exc:
        print(f"trepang sim dataset: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("trepang.simulator").info("dataset written")
    print(f"wrote {summary['images']} images to {args.out}: " +
          ", ".join(f"{k} {v}" for k, v in summary["objects"].items()) +
          f"; split {summary['split']['train']}/{summary['split']['val']}/{summary['split']['test']}")
    return 0
