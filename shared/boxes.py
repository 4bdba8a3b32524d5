"""Axis-aligned boxes in pixels: a light detection box for the algorithms (``Box``, a plain copy of
``schemas.BoundingBox`` without validation), and the one intersection-over-union for every box type
that has ``x_min, y_min, x_max, y_max``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol


@dataclass
class Box:
    """A detection box in pixels."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    label: str = ""
    score: float = 1.0
    object_id: int | None = None

    @property
    def center(self) -> tuple[float, float]:
        return 0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max)

    @property
    def size(self) -> float:
        """sqrt(width x height): the box's linear size."""
        return math.sqrt(max(self.x_max - self.x_min, 0.0) * max(self.y_max - self.y_min, 0.0))

    @property
    def corners(self) -> tuple[float, float, float, float]:
        return self.x_min, self.y_min, self.x_max, self.y_max

    @classmethod
    def of(cls, b) -> "Box":
        """From anything box-like (a schemas.BoundingBox)."""
        return cls(float(b.x_min), float(b.y_min), float(b.x_max), float(b.y_max), str(getattr(b, "label", "")),
                   float(getattr(b, "score", 1.0)), getattr(b, "object_id", None))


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
