"""Camera geometry: pinhole intrinsics, the mount on the vehicle, projection and truth boxes.

* **Forward camera** — the BlueROV2's low-light camera behind the front dome, at body
  (0.20, 0, -0.05) m, tilted down by ``tilt_deg`` and kept there: paper 000 "kept the
  pitch of the camera fixed". Default 640 x 480 with an 80 deg horizontal field of view
  in water (fx = fy = 381 px), principal point at the image centre.
* **Down camera** — paper 002's wide-view camera "fixed on the absorptive pipe", at body
  (0.20, 0, 0.14) m looking straight down; the top of its image points forward.

Conventions: NED world (x north, y east, z down = depth), FRD body, and the OpenCV
camera frame (x right, y down, z along the optical axis).

Truth boxes: each organism's footprint ellipse (8 points) and its top (the height
above the sand) are projected; the box is their bounding rectangle clipped to the image.
A box is reported when the organism is in front of the camera, at most ``max_range_m``
away (beyond it the water hides it), at least ``min_box_px`` on both sides after
clipping, with at least 40 % of its projected area inside the image, and less than
70 % buried or occluded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.schemas import BoundingBox
from services.simulator.scene import LABELS, Scene


@dataclass
class CameraConfig:
    width: int = 640
    height: int = 480
    hfov_deg: float = 80.0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    tilt_deg: float = 35.0                   # forward camera, down from horizontal
    mount_body: tuple[float, float, float] = (0.20, 0.0, -0.05)
    kind: Literal["forward", "down"] = "forward"
    max_range_m: float = 6.0
    min_box_px: float = 6.0

    def intrinsics(self) -> np.ndarray:
        fx = self.fx or (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        fy = self.fy or fx
        cx = self.cx if self.cx is not None else self.width / 2.0
        cy = self.cy if self.cy is not None else self.height / 2.0
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def down_camera_config(**overrides) -> CameraConfig:
    values = dict(kind="down", mount_body=(0.20, 0.0, 0.14), hfov_deg=90.0, max_range_m=3.0)
    values.update(overrides)
    return CameraConfig(**values)


@dataclass
class Camera:
    config: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        c = self.config
        self.K = c.intrinsics()
        self.K_inv = np.linalg.inv(self.K)
        if c.kind == "forward":
            t = math.radians(c.tilt_deg)
            z_c = np.array([math.cos(t), 0.0, math.sin(t)])
        else:
            z_c = np.array([0.0, 0.0, 1.0])
        x_c = np.array([0.0, 1.0, 0.0])
        y_c = np.cross(z_c, x_c)
        self.R_body_cam = np.column_stack([x_c, y_c, z_c])   # camera axes in body coordinates
        self.t_body = np.array(c.mount_body, float)

    def pose(self, position_ned: np.ndarray, rot_body_to_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_cam, camera centre in NED): camera axes expressed in the world frame."""
        r_wc = rot_body_to_ned @ self.R_body_cam
        centre = position_ned + rot_body_to_ned @ self.t_body
        return r_wc, centre

    def world_to_camera(self, points_ned: np.ndarray, r_wc: np.ndarray, centre: np.ndarray) -> np.ndarray:
        return (points_ned - centre) @ r_wc

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        z = np.maximum(points_cam[..., 2:3], 1e-6)
        uv = points_cam[..., :2] / z
        return uv * np.array([self.K[0, 0], self.K[1, 1]]) + np.array([self.K[0, 2], self.K[1, 2]])

    def floor_homography(self, r_wc: np.ndarray, centre: np.ndarray, floor_depth: float,
                         origin_ne: tuple[float, float], resolution_m: float) -> np.ndarray:
        """Homography from floor-texture pixels (col = east, row = north) to image pixels.

        A texture pixel (i, j) is the floor point N = n0 + j res, E = e0 + i res, D = floor.
        """
        n0, e0 = origin_ne
        a = np.array([[0.0, resolution_m, n0 - centre[0]],
                      [resolution_m, 0.0, e0 - centre[1]],
                      [0.0, 0.0, floor_depth - centre[2]]])
        return self.K @ r_wc.T @ a

    def truth_boxes(self, scene: Scene, r_wc: np.ndarray, centre: np.ndarray) -> list[BoundingBox]:
        """Ground-truth boxes of the organisms this camera sees (see the module docstring)."""
        c = self.config
        org = scene.organisms
        if len(org) == 0:
            return []
        floor = scene.floor_depth_m
        rel = np.column_stack([org.position - centre[:2], np.full(len(org), floor - centre[2])])
        dist = np.linalg.norm(rel, axis=1)
        cam_centres = rel @ r_wc
        candidate = (org.alive & (dist < c.max_range_m + 0.3) & (cam_centres[:, 2] > 0.05)
                     & (np.maximum(org.buried, org.occluded) < 0.7))
        idx = np.flatnonzero(candidate)
        if idx.size == 0:
            return []
        idx = idx[dist[idx] <= c.max_range_m]
        if idx.size == 0:
            return []
        # 8 points on each footprint ellipse plus the top of the body, all organisms at once
        angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        lx = (org.length[idx, None] / 2) * np.cos(angles)[None, :]
        ly = (org.width[idx, None] / 2) * np.sin(angles)[None, :]
        cy_, sy_ = np.cos(org.yaw[idx])[:, None], np.sin(org.yaw[idx])[:, None]
        pts_n = org.position[idx, 0:1] + lx * cy_ - ly * sy_
        pts_e = org.position[idx, 1:2] + lx * sy_ + ly * cy_
        top = floor - org.height[idx] * (1.0 - org.buried[idx])
        pts = np.empty((idx.size, 9, 3))
        pts[:, :8, 0], pts[:, :8, 1], pts[:, :8, 2] = pts_n, pts_e, floor
        pts[:, 8, 0], pts[:, 8, 1], pts[:, 8, 2] = org.position[idx, 0], org.position[idx, 1], top
        cam = (pts - centre) @ r_wc
        in_front = np.all(cam[..., 2] >= 0.05, axis=1)
        uv = self.project(cam)
        x0, y0 = uv[..., 0].min(axis=1), uv[..., 1].min(axis=1)
        x1, y1 = uv[..., 0].max(axis=1), uv[..., 1].max(axis=1)
        full_area = np.maximum((x1 - x0) * (y1 - y0), 1e-6)
        w_img, h_img = float(c.width), float(c.height)
        cx0, cy0 = np.maximum(x0, 0.0), np.maximum(y0, 0.0)
        cx1, cy1 = np.minimum(x1, w_img), np.minimum(y1, h_img)
        keep = (in_front & (cx1 - cx0 >= c.min_box_px) & (cy1 - cy0 >= c.min_box_px)
                & ((cx1 - cx0) * (cy1 - cy0) / full_area >= 0.4))
        return [BoundingBox(x_min=float(cx0[k]), y_min=float(cy0[k]), x_max=float(cx1[k]), y_max=float(cy1[k]),
                            label=LABELS[org.label_index[idx[k]]], object_id=int(org.object_id[idx[k]]))
                for k in np.flatnonzero(keep)]
