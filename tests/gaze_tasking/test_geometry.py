"""Gaze tasking geometry: the crop at the image's edges, eq. 21, eq. 22 against a hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.gaze_tasking.geometry import (CameraModel, crop_box, crop_side_px, fuse_ranges, gaze_on_box, gaze_ray,
                                            range_eq21, range_on_seabed, rotation_body_to_ned, seabed_hit)

CAM = CameraModel()


def test_the_crop_is_paper_001s_share_of_the_height_and_slides_inward_at_the_edges():
    assert crop_side_px(540) == 300 and crop_side_px(480) == 267
    assert crop_box(0.5, 0.5, 640, 480) == (186, 106, 453, 373)
    assert crop_box(0.0, 0.0, 640, 480) == (0, 0, 267, 267)             # a corner: a full crop inside
    assert crop_box(1.0, 1.0, 640, 480) == (373, 213, 640, 480)
    assert crop_box(-0.3, 1.4, 640, 480) == (0, 213, 267, 480)          # gaze beside the picture: clamped
    assert crop_box(0.5, 0.5, 200, 150, side=300) == (0, 0, 200, 150)   # an image smaller than the crop: all of it


def test_the_cross_check_accepts_the_gaze_inside_or_near_a_box_and_rejects_it_farther():
    box = (100.0, 100.0, 140.0, 130.0)
    assert gaze_on_box(120, 110, box, 10) == 0.0
    assert gaze_on_box(148, 110, box, 10) == pytest.approx(8.0)
    assert gaze_on_box(151, 110, box, 10) is None
    assert gaze_on_box(146, 138, box, 10) == pytest.approx(10.0)        # the corner: a 6-8-10 triangle


def test_eq_21_on_known_sizes():
    # a 0.2 x 0.1 m object 2 m away with f = 400 px: a 40 x 20 px box
    assert range_eq21(400.0, 0.2, 0.1, 40.0, 20.0) == pytest.approx(2.0)
    assert range_eq21(400.0, 0.2, 0.1, 20.0, 10.0) == pytest.approx(4.0)  # half the box, twice the range
    with pytest.raises(ValueError):
        range_eq21(400.0, 0.2, 0.1, 0.0, 10.0)


def test_eq_21_on_the_seabed_is_eq_21_face_on_and_corrects_an_oblique_view():
    face_on = np.array([0.0, 0.0, 1.0])
    assert range_on_seabed(400, 0.2, 0.1, 40, 20, face_on, face_on) == pytest.approx(2.0)
    # looked at 30 deg above the seabed along the optical axis: the footprint's image shrinks by
    # sin 30 deg, which alone would put it sqrt(2) too far
    oblique = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    h = 40 * 0.5
    assert range_eq21(400, 0.2, 0.1, h, 20) == pytest.approx(2.0 * math.sqrt(2))
    assert range_on_seabed(400, 0.2, 0.1, h, 20, oblique, oblique) == pytest.approx(2.0)


def test_eq_22_the_image_centre_looks_along_the_tilted_optical_axis():
    level_north = rotation_body_to_ned(0.0, 0.0, 0.0)
    ray = gaze_ray(CAM, CAM.cx, CAM.cy, level_north)
    t = math.radians(35.0)
    assert ray == pytest.approx([math.cos(t), 0.0, math.sin(t)])
    east = rotation_body_to_ned(0.0, 0.0, math.radians(90.0))
    assert gaze_ray(CAM, CAM.cx, CAM.cy, east) == pytest.approx([0.0, math.cos(t), math.sin(t)], abs=1e-12)
    # a pixel fx to the right of the centre is 45 deg to the right in the camera
    right = gaze_ray(CAM, CAM.cx + CAM.fx, CAM.cy, level_north)
    assert right[1] == pytest.approx(math.sqrt(0.5))


def test_the_gaze_ray_meets_the_seabed_where_a_hand_computation_says():
    """Level, heading north, camera 2 m above a flat seabed; the image centre ray descends at
    35 deg: it meets the seabed 2 / tan 35 = 2.856 m ahead of the camera, which is 0.2 m ahead of
    the centre, at a range of 2 / sin 35 = 3.487 m."""
    hit = seabed_hit(CAM, CAM.cx, CAM.cy, rotation_body_to_ned(0, 0, 0), camera_height_m=2.0, max_distance_m=10.0)
    assert not hit.clipped
    assert hit.offset_ned == pytest.approx([0.2 + 2.0 / math.tan(math.radians(35)), 0.0, -0.05 + 2.0])
    assert hit.range_m == pytest.approx(2.0 / math.sin(math.radians(35)))
    far = seabed_hit(CAM, CAM.cx, CAM.cy, rotation_body_to_ned(0, 0, 0), camera_height_m=2.0, max_distance_m=2.0)
    assert far.clipped and far.horizontal_m == pytest.approx(2.0)       # the safety zone
    up = seabed_hit(CAM, CAM.cx, 0.0, rotation_body_to_ned(0, math.radians(30), 0), 2.0, 3.0)
    assert up.clipped and up.horizontal_m == pytest.approx(3.0, abs=0.25)  # above the horizon: along its bearing


def test_intrinsics_scale_with_the_stream():
    half = CAM.at(320, 240)
    assert (half.fx, half.cx, half.cy) == pytest.approx((CAM.fx / 2, 160, 120))
    assert gaze_ray(half, 100, 50, np.eye(3)) == pytest.approx(gaze_ray(CAM, 200, 100, np.eye(3)))


def test_fusion_leans_on_the_seabed_ray_and_takes_either_alone():
    assert fuse_ranges(None, 2.0) == 2.0 and fuse_ranges(2.0, None) == 2.0 and fuse_ranges(None, None) is None
    fused = fuse_ranges(2.4, 2.0)
    assert 2.0 < fused < 2.1
    assert fuse_ranges(4.5, 2.0) == 2.0          # three sigmas apart: the box is the outlier
