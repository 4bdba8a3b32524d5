"""JPEG encoding and image decoding for camera frames, in one place.

Images are ``uint8`` arrays in OpenCV's channel order (BGR, H x W x 3, or H x W grey),
as the renderer draws them and as ``cv2.imdecode`` returns them. The encoder is OpenCV's
libjpeg with its default settings apart from the quality, so the same image and quality
give the same bytes in any process (the simulator's datasets rely on it).
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

DEFAULT_QUALITY = 95   # OpenCV's own default for IMWRITE_JPEG_QUALITY


def encode_jpeg(image: np.ndarray, quality: int = DEFAULT_QUALITY) -> bytes:
    """The JPEG bytes of a BGR (or grey) ``uint8`` image at ``quality`` (0..100)."""
    quality = int(quality)
    if not 0 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality} is outside 0..100")
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {getattr(image, 'shape', None)}")
    return data.tobytes()


def decode_image(data: bytes, order: Literal["bgr", "rgb"] = "bgr") -> np.ndarray:
    """A colour ``uint8`` image (H x W x 3) from JPEG or PNG bytes, channels in ``order``;
    ValueError when the bytes are not a readable image."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if len(data) else None
    if image is None:
        raise ValueError(f"{len(data)} bytes are not a readable image")
    return np.ascontiguousarray(image[:, :, ::-1]) if order == "rgb" else image
