"""Paper 001's colour baseline: segmentation against the sand, the ellipse at the gaze, d = f L / a."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.gaze_tasking.colour_baseline import colour_range

FOCAL = 381.36


def sand_crop(seed: int = 0, side: int = 267) -> np.ndarray:
    """Sand-coloured RGB with grain and a lamp's brightness gradient across the crop."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.85, 1.15, side)[None, :, None]
    sand = np.array([150.0, 165.0, 120.0])[None, None, :] * ramp
    grain = rng.normal(0.0, 6.0, (side, side, 1))
    return np.clip(sand + grain, 0, 255).astype(np.uint8)


def with_ellipse(crop: np.ndarray, centre: tuple[int, int], half_axes: tuple[int, int], angle: float) -> np.ndarray:
    out = crop.copy()
    cv2.ellipse(out, centre, half_axes, angle, 0, 360, (70, 55, 45), -1, cv2.LINE_AA)
    return out


@pytest.mark.parametrize("half_major", [20, 40])
def test_an_ellipse_on_sand_gives_f_l_over_its_major_axis(half_major):
    crop = with_ellipse(sand_crop(), (140, 125), (half_major, half_major // 3), 35.0)
    result = colour_range(crop, (146, 130), FOCAL, 0.175)
    assert result.range_m is not None, result.reason
    assert result.major_axis_px == pytest.approx(2 * half_major, rel=0.06)
    assert result.range_m == pytest.approx(FOCAL * 0.175 / (2 * half_major), rel=0.06)
    assert result.centre_px == pytest.approx((140, 125), abs=2.0)


def test_plain_sand_segments_nothing():
    result = colour_range(sand_crop(seed=3), (133, 133), FOCAL, 0.175)
    assert result.range_m is None and "sand" in result.reason


def test_a_blob_far_from_the_gaze_is_not_the_one_looked_at():
    crop = with_ellipse(sand_crop(), (60, 60), (20, 8), 0.0)
    far = colour_range(crop, (200, 200), FOCAL, 0.175)
    assert far.range_m is None and "gaze" in far.reason
    near = colour_range(crop, (60 + 20 + 25, 60), FOCAL, 0.175)   # 25 px beyond its tip: within 30
    assert near.range_m is not None


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        colour_range(np.zeros((4, 4, 3), np.uint8), (2, 2), FOCAL, 0.175)
    with pytest.raises(ValueError):
        colour_range(sand_crop(), (2, 2), FOCAL, 0.0)
