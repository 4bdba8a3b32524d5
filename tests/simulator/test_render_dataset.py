"""Rendering and projection, and the PASCAL VOC export read back with a standard VOC reader."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.simulator.dataset import voc_xml
from services.simulator.world import World, WorldConfig

REPO = Path(__file__).resolve().parents[2]


def looking_at_organism(seed: int = 3) -> tuple[World, int]:
    """A world whose vehicle hovers 1.2 m up, 1.5 m behind organism 0, facing it."""
    world = World(WorldConfig(seed=seed, currents=False, start_altitude_m=1.2, start_heading_deg=0.0))
    org = world.scene.organisms
    target = org.position[0]
    world.vehicle.state.position = np.array([target[0] - 1.5, target[1], world.scene.floor_depth_m - 1.2])
    return world, int(org.object_id[0])


def test_render_gives_a_640x480_bgr_image_with_truth_boxes():
    world, object_id = looking_at_organism()
    image, boxes = world.render()
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert 10 < image.mean() < 200 and image.std() > 3
    assert object_id in [b.object_id for b in boxes]
    for b in boxes:
        assert 0 <= b.x_min < b.x_max <= 640 and 0 <= b.y_min < b.y_max <= 480
        assert b.label in ("sea_cucumber", "sea_urchin", "scallop")


def test_an_organism_projected_from_the_truth_lands_inside_its_box_and_is_drawn_there():
    world, object_id = looking_at_organism()
    image, boxes = world.render()
    box = next(b for b in boxes if b.object_id == object_id)
    org = world.scene.organisms
    cam = world.camera
    r_wc, centre = cam.pose(world.vehicle.state.position, world.vehicle.rotation())
    point = np.array([[org.position[0, 0], org.position[0, 1], world.scene.floor_depth_m]])
    u, v = cam.project(cam.world_to_camera(point, r_wc, centre))[0]
    assert box.x_min <= u <= box.x_max and box.y_min <= v <= box.y_max
    # the organism is really in the picture: remove it and the pixels inside the box change
    world.scene.organisms.alive[0] = False
    world._renderer.remove_organism(0)
    after, after_boxes = world.render()
    assert object_id not in [b.object_id for b in after_boxes]
    x0, y0, x1, y1 = int(box.x_min), int(box.y_min), int(box.x_max) + 1, int(box.y_max) + 1
    inside = np.abs(image[y0:y1, x0:x1].astype(int) - after[y0:y1, x0:x1].astype(int)).mean()
    outside = np.abs(image[:40].astype(int) - after[:40].astype(int)).mean()
    assert inside > outside + 3, (inside, outside)


def _contrast_of_the_target(world: World, object_id: int, style=None) -> float:
    renderer, cam = world._renderer, world.camera
    r_wc, centre = cam.pose(world.vehicle.state.position, world.vehicle.rotation())
    box = next(b for b in cam.truth_boxes(world.scene, r_wc, centre) if b.object_id == object_id)
    return renderer.box_contrast([box], cam, r_wc, centre, world.time_s, float(centre[2]), style)[0]


def test_box_contrast_tells_a_visible_organism_from_one_lost_in_dark_turbid_water():
    from services.simulator.render import WaterStyle
    from services.simulator.dataset import MIN_CONTRAST_LEVELS

    world, object_id = looking_at_organism()
    before, _ = world.render()
    clear = _contrast_of_the_target(world, object_id)
    murky = _contrast_of_the_target(world, object_id, WaterStyle(
        beta=(1.2, 1.1, 1.6), veil=(0.5, 0.55, 0.2), daylight=(0.05, 0.05, 0.05), lamp=0.05))
    assert clear > 2 * MIN_CONTRAST_LEVELS, clear
    assert murky < MIN_CONTRAST_LEVELS, murky
    # measuring paints the organism out and back: the scene renders exactly as before, and the
    # texture pyramid and the render random stream are untouched (a twin world agrees frame by frame)
    twin, _ = looking_at_organism()
    twin_before, _ = twin.render()
    assert np.array_equal(before, twin_before) and before.any()
    assert np.array_equal(world.render()[0], twin.render()[0])
    for a, b in zip(world._renderer.levels, twin._renderer.levels):
        assert np.array_equal(a, b)


def test_voc_xml_marks_the_given_boxes_difficult():
    world, _ = looking_at_organism()
    _, boxes = world.render()
    assert len(boxes) >= 2
    text = voc_xml("x", 640, 480, boxes[:2], [True, False])
    flags = [o.findtext("difficult") for o in ET.fromstring(text).findall("object")]
    assert flags == ["1", "0"]


def test_rendering_is_deterministic_and_the_down_camera_works():
    a = World(WorldConfig(seed=8, down_camera=True))
    b = World(WorldConfig(seed=8, down_camera=True))
    for w in (a, b):
        w.step(0.5)
    assert np.array_equal(a.render()[0], b.render()[0])
    down, _ = a.render("down")
    assert down.shape == (480, 640, 3)
    with pytest.raises(RuntimeError):
        World(WorldConfig(seed=8, camera=False)).render()
    with pytest.raises(ValueError):
        World(WorldConfig(seed=8, camera=False)).truth_boxes("down")


def test_voc_xml_round_trips_through_torchvision_voc_reader():
    from torchvision.datasets import VOCDetection

    world, _ = looking_at_organism()
    _, boxes = world.render()
    assert boxes
    tree = ET.fromstring(voc_xml("x", 640, 480, boxes))
    parsed = VOCDetection.parse_voc_xml(tree)["annotation"]
    assert parsed["size"] == {"width": "640", "height": "480", "depth": "3"}
    objects = parsed["object"]
    assert len(objects) == len(boxes)
    for obj, truth in zip(objects, boxes):
        bb = obj["bndbox"]
        assert obj["name"] == truth.label
        # VOC: 1-based inclusive; xmin - 1 recovers the 0-based box within a pixel
        assert abs(int(bb["xmin"]) - 1 - truth.x_min) <= 1 and abs(int(bb["xmax"]) - truth.x_max) <= 1
        assert abs(int(bb["ymin"]) - 1 - truth.y_min) <= 1 and abs(int(bb["ymax"]) - truth.y_max) <= 1


def _export(out: Path, seed: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(out), "--images", "12",
                           "--seed", str(seed), "--images-per-scene", "6"], cwd=REPO, capture_output=True,
                          text=True, timeout=240)


def test_dataset_export_is_a_voc_folder_with_matching_boxes(tmp_path):
    from torchvision.datasets import VOCDetection

    out = tmp_path / "voc"
    result = _export(out, 4)
    assert result.returncode == 0, result.stderr
    ids = sorted(p.stem for p in (out / "JPEGImages").glob("*.jpg"))
    assert len(ids) == 12
    assert sorted(p.stem for p in (out / "Annotations").glob("*.xml")) == ids
    splits = {name: (out / "ImageSets" / "Main" / f"{name}.txt").read_text().split() for name in ("train", "val", "test")}
    assert sorted(splits["train"] + splits["val"] + splits["test"]) == ids
    summary = json.loads((out / "dataset.json").read_text())
    counts = {"sea_cucumber": 0, "sea_urchin": 0, "scallop": 0}
    for image_id in ids:
        image = cv2.imread(str(out / "JPEGImages" / f"{image_id}.jpg"))
        assert image.shape == (480, 640, 3)
        ann = VOCDetection.parse_voc_xml(ET.parse(out / "Annotations" / f"{image_id}.xml").getroot())
        objects = ann["annotation"].get("object", [])
        for obj in objects:
            counts[obj["name"]] += 1
            bb = {k: int(v) for k, v in obj["bndbox"].items()}
            assert 1 <= bb["xmin"] <= bb["xmax"] <= 640 and 1 <= bb["ymin"] <= bb["ymax"] <= 480
    assert counts == summary["objects"] and sum(counts.values()) >= 12
    # every object's measured contrast is in dataset.json, and the low-contrast ones are difficult
    threshold = summary["min_contrast_levels"]
    for record in summary["records"]:
        objects = ET.parse(out / "Annotations" / f"{record['id']}.xml").getroot().findall("object")
        assert len(record["contrast"]) == len(objects)
        for obj, contrast in zip(objects, record["contrast"]):
            bb = [int(obj.find("bndbox").findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax")]
            small = min(bb[2] - bb[0] + 1, bb[3] - bb[1] + 1) <= 11   # 10 px, give or take rounding
            if contrast < threshold - 0.05:
                assert obj.findtext("difficult") == "1"
            elif contrast > threshold + 0.05 and not small:
                assert obj.findtext("difficult") == "0"
    # same seed -> the same bytes
    again = tmp_path / "again"
    assert _export(again, 4).returncode == 0
    first = ids[5]
    assert (again / "JPEGImages" / f"{first}.jpg").read_bytes() == (out / "JPEGImages" / f"{first}.jpg").read_bytes()


def test_dataset_export_refuses_bad_arguments_clearly(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    result = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(tmp_path / "full"),
                             "--images", "2"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "not empty" in result.stderr
    result = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(tmp_path / "o"),
                             "--images", "2", "--split", "a,b"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--split" in result.stderr
    assert (tmp_path / "full" / "x").read_text() == "keep me"


def test_close_up_views_show_organisms_as_large_as_the_servo_sees_them_at_capture(tmp_path):
    """--close-fraction: the camera 0.25-0.7 m above the sand, an organism ahead in the lower
    half of the image; the default views almost never show one that large."""
    from services.simulator.dataset import export

    def largest_boxes(folder: Path) -> list[float]:
        sizes = []
        for xml in sorted((folder / "Annotations").glob("*.xml")):
            boxes = [[int(o.find("bndbox").findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax")]
                     for o in ET.parse(xml).getroot().findall("object")]
            sizes.append(max((((b[2] - b[0]) * (b[3] - b[1])) ** 0.5 for b in boxes), default=0.0))
        return sizes

    close = export(tmp_path / "close", 10, seed=5, images_per_scene=5, progress=False, close_fraction=1.0)
    usual = export(tmp_path / "usual", 10, seed=5, images_per_scene=5, progress=False)
    assert all(r["close_up"] for r in close["records"]) and not any(r["close_up"] for r in usual["records"])
    close_sizes, usual_sizes = largest_boxes(tmp_path / "close"), largest_boxes(tmp_path / "usual")
    # measured at seed 5: close-up medians 54 px (half of them 54-104 px), usual views 31 px
    assert sum(s >= 38 for s in close_sizes) >= 8, close_sizes
    assert sorted(close_sizes)[5] > 1.4 * sorted(usual_sizes)[5], (close_sizes, usual_sizes)
    result = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(tmp_path / "bad"),
                             "--images", "2", "--close-fraction", "1.5"], cwd=REPO, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "--close-fraction" in result.stderr


def test_the_highlight_knee_compresses_only_what_would_clip():
    from services.simulator.render import HIGHLIGHT_CEILING, HIGHLIGHT_KNEE, highlight_knee

    sand = (111.0, 146.0, 169.0)
    gain = np.array([[0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [3.0, 3.0, 3.0], [10.0, 10.0, 10.0]])
    offset = np.full((4, 3), 5.0)
    new_gain, new_offset = highlight_knee(gain, offset, sand)
    before = (gain * np.array(sand) + offset).max(axis=1)
    after = (new_gain * np.array(sand) + new_offset).max(axis=1)
    assert after[0] == pytest.approx(before[0])                          # 90 levels: untouched
    assert HIGHLIGHT_KNEE < after[1] < before[1]                          # 174 -> a little less
    assert after[1] < after[2] < after[3] < HIGHLIGHT_CEILING             # order kept, never clipped
    assert np.allclose(new_gain / gain, new_offset / offset)              # one exposure per cell


def test_an_organism_under_the_lamp_at_30_cm_is_not_lost_in_a_white_spot():
    """The lamp's spot on the sand right under the camera used to clip to white."""
    from services.simulator.render import WaterStyle

    world, object_id = looking_at_organism()
    target = world.scene.organisms.position[0]
    world.vehicle.state.position = np.array([target[0] - 0.45, target[1], world.scene.floor_depth_m - 0.35])
    world._renderer.style = WaterStyle(lamp=2.0, lamp_cone_deg=35.0)      # the brightest lamp of the dataset
    image, boxes = world.render()
    blown = (image.min(axis=2) >= 250).mean()
    assert blown < 0.02, f"{blown:.1%} of the image is white"              # 31 % without the knee
    assert object_id in [b.object_id for b in boxes]


def test_lawnmower_path_is_continuous_and_turns_between_legs():
    from services.simulator.dataset import lawnmower_path

    distance = np.arange(0.0, 30.0, 0.03)      # one pass (37.8 m) without the turn back
    points, heading = lawnmower_path(distance, 4.5, 2.5)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert steps.max() < 0.031 and steps.min() > 0.02          # no jumps, no stops
    assert np.all(np.abs(points) <= 4.5 + 1e-9)                # inside the surveyed square
    # the first leg flies north along the west edge, the second south 2.5 m east of it
    assert np.allclose(points[0], [-3.25, -4.5]) and abs(heading[0]) < 1e-9
    assert points[:, 0].max() == pytest.approx(4.5, abs=1e-3)  # the turn reaches the edge
    second_leg = distance > 6.5 + np.pi * 1.25 + 0.1
    first_of_second = np.flatnonzero(second_leg)[0]
    assert points[first_of_second, 1] == pytest.approx(-2.0) and abs(abs(heading[first_of_second]) - np.pi) < 1e-6


def test_a_cruise_sequence_is_a_video_with_organism_identities(tmp_path):
    """--sequence: consecutive frames in time order, all in the test split, the same organism
    keeping its id as it drifts across the image, and the distinct organisms in dataset.json."""
    out = tmp_path / "cruise"
    result = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(out), "--images", "40",
                             "--seed", "4", "--sequence", "--fps", "10"], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert "distinct organisms seen" in result.stdout
    test_ids = (out / "ImageSets" / "Main" / "test.txt").read_text().split()
    assert test_ids == [f"seq4_{i:06d}" for i in range(40)]
    assert (out / "ImageSets" / "Main" / "train.txt").read_text() == ""
    summary = json.loads((out / "dataset.json").read_text())
    assert summary["sequence"]["fps"] == 10.0
    times = [r["time_s"] for r in summary["records"]]
    assert times == pytest.approx([i / 10 for i in range(40)])
    moved = [np.hypot(b["north_m"] - a["north_m"], b["east_m"] - a["east_m"])
             for a, b in zip(summary["records"], summary["records"][1:])]
    assert max(moved) == pytest.approx(0.03, abs=0.002)       # 0.3 m/s at 10 fps
    tracks: dict[int, list[tuple[int, list[int]]]] = {}
    easy: dict[int, str] = {}
    for i, image_id in enumerate(test_ids):
        for obj in ET.parse(out / "Annotations" / f"{image_id}.xml").getroot().findall("object"):
            oid = int(obj.findtext("object_id"))
            tracks.setdefault(oid, []).append((i, [int(obj.find("bndbox").findtext(k)) for k in ("xmin", "ymin")]))
            if obj.findtext("difficult") == "0":
                easy[oid] = obj.findtext("name")
    assert len(tracks) >= 3
    longest = max(tracks.values(), key=len)
    assert len(longest) >= 10                                  # seen in many frames, under one id
    jumps = [np.hypot(b[1][0] - a[1][0], b[1][1] - a[1][1]) for a, b in zip(longest, longest[1:]) if b[0] == a[0] + 1]
    assert max(jumps) < 25                                     # it drifts, it does not teleport
    seen = summary["sequence"]["organisms_seen"]
    assert sum(seen.values()) == len(easy)
    bad = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(tmp_path / "bad"),
                          "--images", "5", "--sequence", "--fps", "0"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--fps" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "shared.cli", "sim", "dataset", "--out", str(tmp_path / "bad2"),
                          "--images", "5", "--sequence", "--close-fraction", "0.5"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "--close-fraction" in bad.stderr and "leave them out" in bad.stderr
