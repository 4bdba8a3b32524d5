"""The JPEG helper: real encodes and decodes, quality honoured, garbage refused."""

import numpy as np
import pytest

from shared.jpeg import decode_image, encode_jpeg


def _scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = np.zeros((48, 64, 3), np.uint8)
    image[:, :32] = (200, 40, 10)                       # blue on the left (BGR)
    image[:, 32:] = (10, 40, 200)                       # red on the right
    return np.clip(image + rng.integers(-8, 8, image.shape), 0, 255).astype(np.uint8)


def test_round_trip_keeps_the_picture_and_the_channel_order():
    image = _scene()
    data = encode_jpeg(image, quality=90)
    assert data[:2] == b"\xff\xd8"
    bgr = decode_image(data)
    assert bgr.shape == image.shape and bgr.dtype == np.uint8
    assert np.abs(bgr.astype(int) - image.astype(int)).mean() < 6
    rgb = decode_image(data, order="rgb")
    assert np.array_equal(rgb, bgr[:, :, ::-1]) and rgb.flags["C_CONTIGUOUS"]
    assert rgb[10, 5, 2] > 150 and rgb[10, 60, 0] > 150     # blue stays left, red right


def test_quality_changes_the_size_and_the_same_input_gives_the_same_bytes():
    image = _scene(1)
    low, high = encode_jpeg(image, 20), encode_jpeg(image, 95)
    assert len(low) < len(high)
    assert encode_jpeg(image, 20) == low
    assert encode_jpeg(image) == high                       # the default is OpenCV's 95


@pytest.mark.parametrize("quality", [-1, 101])
def test_quality_out_of_range_is_refused(quality):
    with pytest.raises(ValueError, match="quality"):
        encode_jpeg(_scene(), quality)


@pytest.mark.parametrize("data", [b"", b"\xff\xd8 not a jpeg", bytes(range(256))])
def test_garbage_is_not_an_image(data):
    with pytest.raises(ValueError, match="not a readable image"):
        decode_image(data)
