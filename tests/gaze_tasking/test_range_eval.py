"""Paper 001's Table II harness on the simulator, and eq. 22 against the simulator's own camera."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evaluation.tasking.range_eval import (place_frame, camera_model, format_table, plot_ranges, range_table)
from services.gaze_tasking.colour_baseline import colour_range
from services.gaze_tasking.geometry import crop_box, rotation_body_to_ned, seabed_hit
from services.simulator.vehicle import euler_to_quat
from services.simulator.world import World, WorldConfig


@pytest.fixture(scope="module")
def small_table():
    return range_table(frames_per_distance=3, sizes=("nominal",), progress=False)


def test_eq_22_meets_the_seabed_where_the_simulators_camera_sees_it():
    """A seabed point projected by services/simulator/camera.py, back through our gaze ray (eq. 22)
    to the seabed: the same point, within 1 cm, at several attitudes."""
    world = World(WorldConfig(seed=1, camera=False, currents=False))
    cam = camera_model(world)
    floor = world.scene.floor_depth_m
    rng = np.random.default_rng(5)
    for _ in range(20):
        roll, pitch = rng.uniform(-0.15, 0.15, 2)
        yaw = rng.uniform(-math.pi, math.pi)
        world.vehicle.state.quaternion = euler_to_quat(roll, pitch, yaw)
        world.vehicle.state.position = np.array([0.0, 0.0, floor - rng.uniform(0.5, 3.0)])
        r_wc, centre = world.camera.pose(world.vehicle.state.position, world.vehicle.rotation())
        ahead = centre + r_wc[:, 2] * 2.0
        point = np.array([ahead[0] + rng.uniform(-0.5, 0.5), ahead[1] + rng.uniform(-0.5, 0.5), floor])
        u, v = world.camera.project(world.camera.world_to_camera(point[None, :], r_wc, centre))[0]
        hit = seabed_hit(cam, u, v, rotation_body_to_ned(roll, pitch, yaw), floor - centre[2], max_distance_m=50.0)
        assert not hit.clipped
        assert np.linalg.norm(world.vehicle.state.position + hit.offset_ned - point) < 0.01


def test_the_organism_is_placed_at_the_range_and_the_pixel_asked_for():
    scene = place_frame(0, 1, 0, 2.0, "sea_cucumber", "nominal")
    org = scene.world.scene.organisms
    point = np.array([*org.position[scene.target], scene.world.scene.floor_depth_m])
    r_wc, centre = scene.world.camera.pose(scene.world.vehicle.state.position, scene.world.vehicle.rotation())
    assert np.linalg.norm(point - centre) == pytest.approx(2.0, abs=1e-9)
    u, v = scene.world.camera.project(scene.world.camera.world_to_camera(point[None, :], r_wc, centre))[0]
    assert (u, v) == pytest.approx((scene.pose.u_px, scene.pose.v_px), abs=1e-6)
    assert 0.1 * 640 <= u <= 0.9 * 640 and 0.1 * 480 <= v <= 0.9 * 480
    assert org.buried[scene.target] <= 0.1 and scene.world.altitude_m >= 0.45


def test_the_nominal_setting_redraws_the_organism_at_the_nominal_size():
    """The renderer paints organisms when it is built: the nominal world's cucumber must come out
    smaller in the image by the length ratio (the colour baseline's major axis measures it)."""
    axes, lengths = [], []
    for size in ("drawn", "nominal"):
        scene = place_frame(0, 0, 0, 1.0, "sea_cucumber", size)
        t = scene.truth_box
        gaze = (0.5 * (t.x_min + t.x_max), 0.5 * (t.y_min + t.y_max))
        x0, y0, x1, y1 = crop_box(gaze[0] / 640, gaze[1] / 480, 640, 480)
        crop = np.ascontiguousarray(scene.image_bgr[y0:y1, x0:x1, ::-1])
        axes.append(colour_range(crop, (gaze[0] - x0, gaze[1] - y0), scene.camera.focal, 0.175).major_axis_px)
        lengths.append(scene.world.scene.organisms.length[scene.target])
    assert lengths[1] == 0.175 and abs(lengths[0] - 0.175) > 0.02
    assert axes[0] / axes[1] == pytest.approx(lengths[0] / lengths[1], rel=0.1)


def test_the_table_runs_and_range_errors_grow_with_distance(small_table):
    summary = small_table["sizes"]["nominal"]["summary"]
    near, mid, far = (summary[k]["methods"] for k in ("1", "2", "3"))
    assert near["eq21"]["frames"] == 3 and math.isfinite(near["eq21"]["rmse"])
    # eq. 21 is within 25 % at 1 m for organisms of the nominal size, and worse at 2 m
    assert near["eq21"]["rmse"] < 0.25
    assert mid["eq21"]["rmse"] is not None and mid["eq21"]["rmse"] > near["eq21"]["rmse"]
    # the detector misses no fewer far organisms than near ones
    assert near["eq21"]["misses"] <= mid["eq21"]["misses"] <= far["eq21"]["misses"]
    # the seabed ray through a detected box, with the DVL's altitude, is within 5 cm at 1 m
    assert near["ray"]["rmse"] < 0.05
    records = small_table["sizes"]["nominal"]["records"]
    assert all(r["true_range_m"] == pytest.approx(r["distance_m"]) for r in records)


def test_the_table_is_json_and_formats_and_plots(small_table, tmp_path):
    json.loads(json.dumps(small_table))
    text = format_table(small_table)
    assert "(0.109)" in text and "(0.524)" in text and "| 1 m | 2 m | 3 m |" in text
    path = plot_ranges(small_table, tmp_path / "range.png")
    assert path.stat().st_size > 10_000
