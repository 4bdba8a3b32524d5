"""Paper 001's colour-based range baseline (sec. V-B, Table II's "Color-based" rows): "applying
ellipse fitting on color segmentation contours and estimating the ellipse major axis, we can
estimate the relative depth". Plain OpenCV and numpy on the crop the detector sees; no model.

The paper gives no more than that sentence, so the segmentation is ours, chosen to run on a real
camera's crop (nothing here knows how a frame was made):

* the **background** is the crop's own sand: a quadratic surface per CIE Lab channel fitted to
  the crop and refitted without the pixels that stand out, so that the lamps' spot, vignetting
  and the veil's gradient across the crop are not taken for an organism;
* each pixel's **colour distance** from it (CIE76 delta E, after a small blur that removes sand
  grain and JPEG blocks) is thresholded by Otsu on the central half of the crop around the gaze
  (a rock elsewhere in the crop must not set the threshold), never below ``NOISE_SIGMAS`` robust
  sigmas of the sand's own distances nor below ``MIN_DELTA_E``: a crop of plain sand then
  segments nothing instead of splitting its grain in two;
* the **contour** is the outer contour that contains the gaze point, else the nearest one within
  ``max_gaze_distance_px`` (paper 001's cross-check of the gaze, as for the detector's boxes);
* ``cv2.fitEllipse`` on it; the range is the pinhole relation on the major axis,
  ``d = f L / a_major`` (eq. 21 with one dimension: the organism's nominal length L).

Foreshortening: none, as in paper 001's baseline. An organism lying on the seabed seen from above
at a depression angle theta keeps its length across the line of sight and shrinks by sin(theta)
along it, so the major axis is the least foreshortened of its dimensions: the range is right for a
cucumber lying across the view and too far by min(1 / sin(theta), L / W) for one lying along it.
Nor does it correct the off-centre magnification (eq. 21 assumes the image centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

MIN_DELTA_E = 8.0          # below this colour distance nothing is an organism (sand's own shading)
NOISE_SIGMAS = 4.0         # ... nor below this many robust sigmas of the sand's distances
MIN_AREA_PX = 12.0         # a smaller blob is grain, a shell fragment or noise
BLUR_SIGMA_PX = 1.2
FIT_STEP_PX = 4            # the background surface is fitted on every 4th pixel (speed)


@dataclass(frozen=True)
class ColourRange:
    """The baseline's answer for one crop: ``range_m`` None with the ``reason`` when nothing segments."""

    range_m: float | None
    reason: str = ""
    major_axis_px: float = 0.0
    minor_axis_px: float = 0.0
    centre_px: tuple[float, float] = (0.0, 0.0)
    angle_deg: float = 0.0
    threshold_delta_e: float = 0.0


def _design(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])


def background_lab(lab: np.ndarray) -> np.ndarray:
    """The sand's Lab colour under the crop, a quadratic surface per channel fitted twice: the
    second fit leaves out the pixels more than 2.5 robust sigmas from the first (the organism)."""
    h, w, _ = lab.shape
    x = (np.arange(w, dtype=np.float64) + 0.5) / w - 0.5
    y = (np.arange(h, dtype=np.float64) + 0.5) / h - 0.5
    gy, gx = np.meshgrid(y[::FIT_STEP_PX], x[::FIT_STEP_PX], indexing="ij")
    samples = lab[::FIT_STEP_PX, ::FIT_STEP_PX].reshape(-1, 3).astype(np.float64)
    design = _design(gx.ravel(), gy.ravel())
    keep = np.ones(len(samples), bool)
    for _ in range(2):
        kept = design[keep]
        # the normal equations of a 6-term fit: a 6 x 6 solve, far cheaper than lstsq's SVD
        coef = np.linalg.solve(kept.T @ kept + 1e-9 * np.eye(6), kept.T @ samples[keep])
        dist = np.linalg.norm(samples - design @ coef, axis=1)
        sigma = 1.4826 * np.median(np.abs(dist - np.median(dist))) + 1e-6
        keep = dist <= np.median(dist) + 2.5 * sigma
    c = coef.astype(np.float32)
    xr, yc = x.astype(np.float32)[None, :, None], y.astype(np.float32)[:, None, None]
    return c[0] + c[1] * xr + c[2] * yc + c[3] * xr * xr + c[4] * xr * yc + c[5] * yc * yc


def to_lab(crop_rgb: np.ndarray) -> np.ndarray:
    """CIE Lab in its own units (L 0..100, a and b about -128..127), after the grain blur."""
    blurred = cv2.GaussianBlur(crop_rgb, (0, 0), BLUR_SIGMA_PX)
    return cv2.cvtColor(blurred.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def gaze_window(shape: tuple[int, ...], gaze_xy: tuple[float, float]) -> tuple[slice, slice]:
    """A window half the crop's side, centred on the gaze: where the organism looked at is."""
    h, w = shape[:2]
    half_h, half_w = max(h // 4, 4), max(w // 4, 4)
    cx = int(round(min(max(gaze_xy[0], 0), w - 1)))
    cy = int(round(min(max(gaze_xy[1], 0), h - 1)))
    return slice(max(cy - half_h, 0), cy + half_h), slice(max(cx - half_w, 0), cx + half_w)


def segment(crop_rgb: np.ndarray, gaze_xy: tuple[float, float]) -> tuple[np.ndarray, float]:
    """The mask of what differs in colour from the crop's sand, and the delta E threshold used.
    Otsu looks at the window around the gaze only: a rock or shell elsewhere in the crop would
    otherwise set a threshold above the organism's contrast."""
    lab = to_lab(crop_rgb)
    distance = np.linalg.norm(lab - background_lab(lab), axis=2)
    median = float(np.median(distance))
    sigma = 1.4826 * float(np.median(np.abs(distance - median)))
    window = distance[gaze_window(distance.shape, gaze_xy)]
    scale = max(float(window.max()), 1e-6)
    otsu, _ = cv2.threshold(np.clip(window / scale * 255.0, 0, 255).astype(np.uint8), 0, 255,
                            cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    threshold = max(otsu / 255.0 * scale, median + NOISE_SIGMAS * sigma, MIN_DELTA_E)
    mask = (distance > threshold).astype(np.uint8) * 255
    # opening drops grain-sized specks; closing joins a cucumber's papillae and an urchin's spines
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    return mask, threshold


def contour_at_gaze(mask: np.ndarray, gaze_xy: tuple[float, float], max_gaze_distance_px: float):
    """The outer contour containing the gaze, else the nearest within ``max_gaze_distance_px``
    (None when there is none): the blob the operator looks at."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    point = (float(gaze_xy[0]), float(gaze_xy[1]))
    best, best_key = None, (math.inf, 0.0)
    for contour in contours:
        area = cv2.contourArea(contour)
        if area < MIN_AREA_PX or len(contour) < 5:
            continue
        # pointPolygonTest: the signed distance to the edge, positive inside (outer contours never
        # nest, so at most one holds the gaze); of two equally near, the bigger
        key = (max(-cv2.pointPolygonTest(contour, point, True), 0.0), -area)
        if key < best_key:
            best, best_key = contour, key
    return best if best_key[0] <= max_gaze_distance_px else None


def colour_range(crop_rgb: np.ndarray, gaze_xy: tuple[float, float], focal_px: float, nominal_length_m: float,
                 max_gaze_distance_px: float = 30.0) -> ColourRange:
    """Paper 001's colour baseline on an RGB crop: segment by colour, fit an ellipse to the contour
    at the gaze (``gaze_xy`` in crop pixels), range ``f L / major axis`` (pinhole, eq. 21 in one
    dimension; no foreshortening correction, see the module docstring)."""
    if crop_rgb.ndim != 3 or crop_rgb.shape[2] != 3 or min(crop_rgb.shape[:2]) < 8:
        raise ValueError(f"an RGB crop of at least 8 x 8 pixels is needed, got shape {crop_rgb.shape}")
    if focal_px <= 0 or nominal_length_m <= 0:
        raise ValueError("the focal length and the nominal length must be positive")
    mask, threshold = segment(crop_rgb, gaze_xy)
    if not mask.any():
        return ColourRange(None, f"nothing differs from the sand by more than delta E {threshold:.1f}",
                           threshold_delta_e=threshold)
    contour = contour_at_gaze(mask, gaze_xy, max_gaze_distance_px)
    if contour is None:
        return ColourRange(None, f"no segmented blob within {max_gaze_distance_px:g} px of the gaze",
                           threshold_delta_e=threshold)
    (cx, cy), (axis_a, axis_b), angle = cv2.fitEllipse(contour)
    major, minor = max(axis_a, axis_b), min(axis_a, axis_b)
    if not (math.isfinite(major) and major > 1.0):
        return ColourRange(None, "the ellipse fit degenerated", threshold_delta_e=threshold)
    return ColourRange(focal_px * nominal_length_m / major, "", float(major), float(minor), (float(cx), float(cy)),
                       float(angle), threshold)
