"""Axis-aligned boxes in pixels: the one intersection-over-union for every box type that has
``x_min, y_min, x_max, y_max`` (schemas.BoundingBox and the services' light copies of it)."""

from __future__ import annotations

from typing import Protocol


class PixelBoxLike(Protocol):
    x_min: float
    y_min: float
    x_max: float
    y_max: float


def iou(a: PixelBoxLike, b: PixelBoxLike) -> float:
    """Intersection over union of two boxes (0 when they do not overlap or either is empty)."""
    w = min(a.x_max, b.x_max) - max(a.x_min, b.x_min)
    h = min(a.y_max, b.y_max) - max(a.y_min, b.y_min)
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    union = (a.x_max - a.x_min) * (a.y_max - a.y_min) + (b.x_max - b.x_min) * (b.y_max - b.y_min) - inter
    return inter / union if union > 0 else 0.0
