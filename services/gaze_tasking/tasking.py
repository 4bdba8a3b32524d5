"""Range and waypoints for gaze tasking: the vehicle's pose turns pixels into metres.

* **Range** of a selected organism (paper 001 eq. 21): from its box and the class's nominal
  size, corrected for an organism lying on the seabed seen obliquely
  (:func:`~.geometry.range_on_seabed`), and, when the seabed's height under the camera is known
  (the DVL's altitude), fused with the range along the ray through the box's centre to the
  seabed (:func:`~.geometry.fuse_ranges`). Both are published beside the fused one.
* **Waypoint** (paper 001 sec. V-C, eq. 22): the gaze ray through the camera's intrinsics and
  the vehicle's attitude, intersected with the seabed and clipped to the safety zone
  (``max_goto_m``); in the position estimator's NED frame when the vehicle has a position
  estimate, else forward/right of the vehicle at its heading then.

The seabed's height under the camera, in order of trust: the DVL's altitude (measured from its
transducer, ``altitude_sensor_below_center_m`` under the centre), the servo's seabed estimate
(``servo/state``), a fixed seabed depth from the settings. Without any, there is no waypoint
and no ray range (the reason says so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.gaze_tasking.geometry import (CameraModel, camera_centre, fuse_ranges, gaze_ray, range_on_seabed,
                                            ray_range, rotation_body_to_ned, seabed_hit)
from services.gaze_tasking.selection import Box


@dataclass(frozen=True)
class VehiclePose:
    """What the telemetry says of the vehicle (None: not known)."""

    depth_m: float | None = None
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    heading_deg: float | None = None
    altitude_m: float | None = None           # the DVL's, from its transducer
    north_m: float | None = None              # the position estimate, when valid
    east_m: float | None = None
    seabed_depth_m: float | None = None       # the servo's estimate, when it has one
    stamp_ns: int = 0

    def rotation(self) -> np.ndarray:
        return rotation_body_to_ned(self.roll_rad, self.pitch_rad, math.radians(self.heading_deg or 0.0))


@dataclass(frozen=True)
class Ranges:
    fused_m: float | None
    box_m: float | None
    ray_m: float | None


@dataclass(frozen=True)
class WaypointFix:
    """A seabed point a fixation pointed at, as a waypoint (frame ned or body)."""

    frame: str
    north_m: float
    east_m: float
    heading_deg: float | None
    distance_m: float
    ray_range_m: float
    clipped: bool
    altitude_source: str


@dataclass
class TaskingGeometry:
    camera: CameraModel
    nominal_size_m: dict[str, tuple[float, float]]
    altitude_sensor_below_center_m: float = 0.127
    seabed_depth_m: float | None = None       # a fixed seabed depth (flat-seabed assumption), if set
    max_goto_m: float = 5.0

    def camera_height(self, pose: VehiclePose, rotation: np.ndarray) -> tuple[float | None, str]:
        """The seabed's height under the camera (m) and where it came from."""
        if pose.depth_m is None:
            return None, "no depth in the telemetry"
        camera_depth = pose.depth_m + float(camera_centre(self.camera, rotation)[2])
        if pose.altitude_m is not None:
            sensor_depth = pose.depth_m + float((rotation @ np.array([0.0, 0.0, self.altitude_sensor_below_center_m]))[2])
            return sensor_depth + pose.altitude_m - camera_depth, "dvl"
        if pose.seabed_depth_m is not None:
            return pose.seabed_depth_m - camera_depth, "seabed_estimate"
        if self.seabed_depth_m is not None:
            return self.seabed_depth_m - camera_depth, "setting"
        return None, "no altitude (no DVL, no seabed estimate, no seabed_depth_m setting)"

    def ranges(self, box: Box, width: int, height: int, pose: VehiclePose) -> Ranges:
        """The camera-to-organism range: eq. 21 on the seabed, the seabed ray, and the two fused."""
        cam = self.camera.at(width, height)
        rotation = pose.rotation()
        u, v = box.center
        ray = gaze_ray(cam, u, v, rotation)
        axis = rotation @ cam.body_from_camera()[:, 2]
        box_m = None
        size = self.nominal_size_m.get(box.label)
        bw, bh = box.x_max - box.x_min, box.y_max - box.y_min
        if size is not None and bw > 0 and bh > 0:
            box_m = range_on_seabed(cam.focal, size[0], size[1], bh, bw, ray, axis)
        cam_height, _ = self.camera_height(pose, rotation)
        ray_m = ray_range(ray, cam_height) if cam_height is not None else None
        return Ranges(fuse_ranges(box_m, ray_m), box_m, ray_m)

    def plausible(self, box: Box, width: int, height: int, pose: VehiclePose, factor: float = 2.0) -> bool:
        """Whether an organism of the box's class could make this box where it lies: its eq. 21
        range and the seabed ray's agree within ``factor`` (a rock, a smear of sand or a box
        around several organisms is far too big or too small for its place). Without the
        seabed's height there is nothing to compare with: plausible."""
        r = self.ranges(box, width, height, pose)
        if r.box_m is None or r.ray_m is None:
            return True
        return 1.0 / factor <= r.box_m / r.ray_m <= factor

    def waypoint(self, u: float, v: float, width: int, height: int, pose: VehiclePose) -> tuple[WaypointFix | None, str]:
        """The waypoint a gaze at normalised (u, v) points at, or None and why."""
        if pose.heading_deg is None:
            return None, "no heading in the telemetry"
        rotation = pose.rotation()
        cam_height, source = self.camera_height(pose, rotation)
        if cam_height is None:
            return None, source
        cam = self.camera.at(width, height)
        hit = seabed_hit(cam, u * width, v * height, rotation, cam_height, self.max_goto_m)
        dn, de = float(hit.offset_ned[0]), float(hit.offset_ned[1])
        if pose.north_m is not None and pose.east_m is not None:
            fix = WaypointFix("ned", pose.north_m + dn, pose.east_m + de, None, hit.horizontal_m, hit.range_m,
                              hit.clipped, source)
        else:
            yaw = math.radians(pose.heading_deg)
            forward = dn * math.cos(yaw) + de * math.sin(yaw)
            right = -dn * math.sin(yaw) + de * math.cos(yaw)
            fix = WaypointFix("body", forward, right, pose.heading_deg % 360.0, hit.horizontal_m, hit.range_m,
                              hit.clipped, source)
        return fix, "clipped to the safety zone" if hit.clipped else "on the seabed"
