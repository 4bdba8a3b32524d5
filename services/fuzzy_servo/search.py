"""The search between captures: where the vehicle may go, where it has looked, what it has seen.

Plain Python + numpy, no bus (``controller.py`` uses it; tests drive it alone).

* :class:`WorkArea` — a convex polygon in the position estimator's NED frame (metres north,
  east of its origin) with a margin the vehicle keeps from its edges. For the simulator: its
  15 m x 15 m net cage centred on the origin (the estimator's origin is the cage centre at
  the surface), 1 m in from the net.
* :class:`CameraGeometry` — the forward camera's pinhole model (640 x 480, 80 deg hfov, tilted
  35 deg down, at body (0.20, 0, -0.05) m: ``services/simulator/camera.py``, the BlueROV2's
  low-light camera): a pixel's ray to the seabed, and the footprint the detector sees well.
* :class:`SightingMemory` — strong detections projected to the seabed; repeated sightings of
  one organism merged; captured ones marked.
* :class:`CoverageGrid` — the area cut into cells one swath wide, visited as lawn-mower legs
  (boustrophedon rows); a cell counts as searched once the camera's useful footprint has
  covered it.
* :class:`DeadReckoner` — without a position estimate (paper 002's DVL-less ROV): position from
  the compass heading and the commanded surge times a calibrated speed. It drifts with the
  current; the pattern it flies is bounded around where the search started.
* :class:`SearchPlanner` — the goal: the nearest organism seen and not yet captured, else the
  next cell of the lawn-mower (after a capture: starting from the nearest unsearched cell);
  :func:`steer_to` turns a goal into surge and yaw.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from shared.angles import wrap_deg_180


# ---------------------------------------------------------------------------------- the area
@dataclass(frozen=True)
class WorkArea:
    """A convex polygon (north, east vertices, m, either winding) and the margin kept inside it."""

    vertices: tuple[tuple[float, float], ...]
    margin_m: float = 1.0

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"a work area needs at least 3 finite (north, east) vertices, got {self.vertices!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f"the margin must be a non-negative number of metres, got {self.margin_m!r}")
        if self.signed_distance(tuple(v.mean(axis=0))) <= self.margin_m:
            raise ValueError("the work area is smaller than twice its margin")

    @classmethod
    def rectangle(cls, north_min: float, north_max: float, east_min: float, east_max: float,
                  margin_m: float = 1.0) -> "WorkArea":
        return cls(((north_min, east_min), (north_max, east_min), (north_max, east_max), (north_min, east_max)),
                   margin_m)

    @classmethod
    def cage(cls, size_m: float = 15.0, margin_m: float = 1.0, centre: tuple[float, float] = (0.0, 0.0)) -> "WorkArea":
        """A square net cage of ``size_m`` centred on ``centre`` (the simulator's: 15 m on the origin)."""
        h = size_m / 2.0
        return cls.rectangle(centre[0] - h, centre[0] + h, centre[1] - h, centre[1] + h, margin_m)

    @cached_property
    def _edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(start points, inward unit normals) of the edges (computed once: the area is frozen)."""
        v = np.asarray(self.vertices, float)
        a, b = v, np.roll(v, -1, axis=0)
        d = b - a
        normals = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
        if np.dot(normals[0], v.mean(axis=0) - a[0]) < 0:   # clockwise: flip to point inside
            normals = -normals
        return a, normals

    def signed_distance(self, point: tuple[float, float]) -> float:
        """Distance from ``point`` to the nearest edge, positive inside (convex polygon)."""
        a, normals = self._edges
        return float(np.min(np.einsum("ij,ij->i", np.asarray(point, float) - a, normals)))

    def contains(self, point: tuple[float, float], inset_m: float = 0.0) -> bool:
        """Inside the area and at least its margin (plus ``inset_m``) from every edge."""
        return self.signed_distance(point) >= self.margin_m + inset_m

    def inner_vertices(self) -> list[tuple[float, float]]:
        """The polygon the margin leaves: each edge moved ``margin_m`` inwards, adjacent ones
        intersected (convex polygon)."""
        a, normals = self._edges
        v = np.asarray(self.vertices, float)
        d = np.roll(v, -1, axis=0) - v
        starts = a + self.margin_m * normals
        out = []
        for i in range(len(v)):
            j = i - 1   # the edge before vertex i
            m = np.column_stack([d[j], -d[i]])
            t = np.linalg.solve(m, starts[i] - starts[j])
            p = starts[j] + t[0] * d[j]
            out.append((float(p[0]), float(p[1])))
        return out

    def bounds(self) -> tuple[float, float, float, float]:
        v = np.asarray(self.vertices, float)
        return float(v[:, 0].min()), float(v[:, 0].max()), float(v[:, 1].min()), float(v[:, 1].max())

    def clamp(self, point: tuple[float, float], inset_m: float = 0.0) -> tuple[float, float]:
        """``point`` if it is inside; else the point on the way to the centroid where the area
        (with its margin and ``inset_m``) begins."""
        if self.contains(point, inset_m):
            return float(point[0]), float(point[1])
        c = np.asarray(self.vertices, float).mean(axis=0)
        p = np.asarray(point, float)
        lo, hi = 0.0, 1.0   # fraction of the way from the centroid to the point
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if self.contains(tuple(c + mid * (p - c)), inset_m):
                lo = mid
            else:
                hi = mid
        q = c + lo * (p - c)
        return float(q[0]), float(q[1])


# ---------------------------------------------------------------------------------- the camera
@dataclass(frozen=True)
class CameraGeometry:
    """The forward camera (``services/simulator/camera.py``): pinhole, fixed tilt, on the bow."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 80.0
    tilt_deg: float = 35.0
    mount_forward_m: float = 0.20
    mount_up_m: float = 0.05

    @cached_property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def ray_body(self, u: float, v: float) -> np.ndarray:
        """The unit ray of pixel (u, v) in body axes (forward, right, down). The camera's z axis is
        (cos t, 0, sin t), x is the body's right, y = z x x (image down)."""
        t = math.radians(self.tilt_deg)
        x = (u - self.width / 2.0) / self.focal_px
        y = (v - self.height / 2.0) / self.focal_px
        ray = np.array([math.cos(t) - y * math.sin(t), x, math.sin(t) + y * math.cos(t)])
        return ray / np.linalg.norm(ray)

    def seabed_point(self, u: float, v: float, north: float, east: float, heading_deg: float,
                     camera_height_m: float, roll: float = 0.0, pitch: float = 0.0) -> tuple[float, float, float] | None:
        """Where the ray of pixel (u, v) meets a flat seabed ``camera_height_m`` below the camera:
        (north, east, slant range) in the frame of (north, east), or None above the horizon."""
        if not (camera_height_m > 0.05 and all(math.isfinite(x) for x in (u, v, north, east, heading_deg))):
            return None
        rot = _body_to_ned(roll, pitch, math.radians(heading_deg))
        ray = rot @ self.ray_body(u, v)
        if ray[2] < 0.02:
            return None
        s = camera_height_m / ray[2]
        mount = rot @ np.array([self.mount_forward_m, 0.0, -self.mount_up_m])
        return float(north + mount[0] + s * ray[0]), float(east + mount[1] + s * ray[1]), float(s)

    def footprint_body(self, camera_height_m: float, max_range_m: float, step_px: int = 40) -> np.ndarray:
        """Seabed points (forward, right, m from the vehicle centre, level vehicle) the camera sees
        within the slant range ``max_range_m`` (where the detector still finds organisms)."""
        pts = []
        for v in range(step_px // 2, self.height, step_px):
            for u in range(step_px // 2, self.width, step_px):
                p = self.seabed_point(u, v, 0.0, 0.0, 0.0, camera_height_m)
                if p is not None and p[2] <= max_range_m:
                    pts.append(p[:2])
        return np.asarray(pts, float).reshape(-1, 2)

    def swath_m(self, camera_height_m: float, max_range_m: float) -> float:
        """Width across track of the useful footprint."""
        fp = self.footprint_body(camera_height_m, max_range_m, step_px=10)
        return float(np.ptp(fp[:, 1])) if len(fp) else 0.0


def _body_to_ned(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


# ---------------------------------------------------------------------------------- sightings
@dataclass
class Sighting:
    north: float
    east: float
    label: str
    score: float
    first_s: float
    last_s: float
    count: int = 1
    captured: bool = False
    given_up: bool = False      # went there and did not find it

    @property
    def pending(self) -> bool:
        return not (self.captured or self.given_up)


class SightingMemory:
    """Organisms seen, on the seabed. A new sighting within ``merge_m`` (plus a share of its slant
    range: the projection's error grows with it) of a remembered one is the same organism, of any
    class (the detector may flip an organism's class between frames): their positions average,
    weighted by count, and the latest label stands."""

    def __init__(self, merge_m: float = 0.3, merge_per_m: float = 0.1, max_sightings: int = 400) -> None:
        self.merge_m, self.merge_per_m, self.max_sightings = merge_m, merge_per_m, max_sightings
        self.sightings: list[Sighting] = []

    def add(self, north: float, east: float, label: str, score: float, now_s: float, range_m: float = 0.0) -> Sighting:
        radius = self.merge_m + self.merge_per_m * max(0.0, range_m)
        near = self.nearest(north, east, radius, lambda s: not s.captured)
        if near is not None:
            w = min(near.count, 10)   # a bounded weight: a drifting estimate still follows
            near.north = (near.north * w + north) / (w + 1)
            near.east = (near.east * w + east) / (w + 1)
            near.count += 1
            near.label, near.score, near.last_s = label, max(near.score, score), now_s
            near.given_up = False   # seen again: worth going back to
            return near
        s = Sighting(north, east, label, score, now_s, now_s)
        self.sightings.append(s)
        if len(self.sightings) > self.max_sightings:   # the oldest pending one goes first
            self.sightings.remove(min(self.sightings, key=lambda x: (x.captured, x.last_s)))
        return s

    def nearest(self, north: float, east: float, radius: float = math.inf, keep=lambda s: s.pending) -> Sighting | None:
        best, best_d = None, radius
        for s in self.sightings:
            d = math.hypot(s.north - north, s.east - east)
            if d <= best_d and keep(s):
                best, best_d = s, d
        return best

    def mark_captured(self, north: float, east: float, radius: float = 0.35) -> int:
        """An organism was taken at (north, east): every pending sighting within ``radius`` is it."""
        n = 0
        for s in self.sightings:
            if not s.captured and math.hypot(s.north - north, s.east - east) <= radius:
                s.captured, n = True, n + 1
        return n

    def pending(self) -> list[Sighting]:
        return [s for s in self.sightings if s.pending]

    def captured(self) -> list[Sighting]:
        return [s for s in self.sightings if s.captured]


# ---------------------------------------------------------------------------------- coverage
class CoverageGrid:
    """The area in square cells ``cell_m`` wide (the leg spacing: the useful swath), their centres
    inside the area with its margin, in lawn-mower order: rows along east, alternating direction,
    stepping north."""

    def __init__(self, area: WorkArea, cell_m: float) -> None:
        if not (math.isfinite(cell_m) and cell_m > 0.1):
            raise ValueError(f"cell size must be > 0.1 m, got {cell_m!r}")
        self.area, self.cell_m = area, cell_m
        n0, n1, e0, e1 = area.bounds()
        rows = self._centred(n0 + area.margin_m, n1 - area.margin_m, cell_m)
        cols = self._centred(e0 + area.margin_m, e1 - area.margin_m, cell_m)
        # cell ids on the row x column lattice (-1: outside the area), for marking by lookup
        self._rows0, self._cols0 = float(rows[0]), float(cols[0])
        self._lattice = np.full((len(rows), len(cols)), -1, int)
        centres = []
        for i, n in enumerate(rows):
            for j in (range(len(cols)) if i % 2 == 0 else range(len(cols) - 1, -1, -1)):
                if area.contains((n, cols[j])):
                    self._lattice[i, j] = len(centres)
                    centres.append((n, cols[j]))
        if not centres:   # an area narrower than a cell: one cell at its centroid
            centres = [tuple(np.asarray(area.vertices, float).mean(axis=0))]
            self._rows0, self._cols0 = centres[0]
            self._lattice = np.zeros((1, 1), int)
        self.centres = np.asarray(centres, float)
        self.searched = np.zeros(len(self.centres), bool)

    @staticmethod
    def _centred(lo: float, hi: float, cell_m: float) -> np.ndarray:
        """Enough cell centres ``cell_m`` apart to cover [lo, hi], centred on it."""
        k = max(1, math.ceil((hi - lo) / cell_m - 1e-9))
        return 0.5 * (lo + hi) + (np.arange(k) - (k - 1) / 2.0) * cell_m

    def mark_seen(self, points_ne: np.ndarray) -> int:
        """Cells whose centre lies within half a cell of a seen seabed point become searched."""
        pts = np.asarray(points_ne, float).reshape(-1, 2)
        if len(pts) == 0:
            return 0
        i = np.rint((pts[:, 0] - self._rows0) / self.cell_m).astype(int)
        j = np.rint((pts[:, 1] - self._cols0) / self.cell_m).astype(int)
        inside = (i >= 0) & (i < self._lattice.shape[0]) & (j >= 0) & (j < self._lattice.shape[1])
        ids = self._lattice[i[inside], j[inside]]
        ids = np.unique(ids[ids >= 0])
        new = ids[~self.searched[ids]]
        self.searched[new] = True
        return int(new.size)

    def nearest_unsearched(self, north: float, east: float) -> int | None:
        idx = np.flatnonzero(~self.searched)
        if idx.size == 0:
            return None
        d = np.hypot(self.centres[idx, 0] - north, self.centres[idx, 1] - east)
        return int(idx[np.argmin(d)])

    def next_in_order(self, index: int) -> int | None:
        """The next unsearched cell after ``index`` in lawn-mower order (wrapping round)."""
        n = len(self.centres)
        for k in range(1, n + 1):
            j = (index + k) % n
            if not self.searched[j]:
                return j
        return None

    def reset(self) -> None:
        self.searched[:] = False

    @property
    def fraction_searched(self) -> float:
        return float(self.searched.mean())


# ---------------------------------------------------------------------------------- dead reckoning
class DeadReckoner:
    """Position from the compass heading and the commanded surge and sway, times the calibrated
    steady speed per unit stick (``speed_per_stick_mps``: 0.59 m/s, the simulated BlueROV2 in
    ALT_HOLD, joystick gain 0.5, T200 at 16 V, still water; measured 0.172 m/s at 0.3, 0.272 at
    0.45, 0.358 at 0.6 (the search's stick), 0.459 at 0.8, 0.554 at 1.0). It knows no current: its error
    grows with the current times the time, which is why the pattern it flies is kept small."""

    def __init__(self, speed_per_stick_mps: float = 0.59) -> None:
        self.speed = speed_per_stick_mps
        self.north = self.east = 0.0
        self._last_s: float | None = None

    def update(self, now_s: float, heading_deg: float | None, surge: float, sway: float) -> tuple[float, float]:
        if self._last_s is not None and heading_deg is not None and math.isfinite(heading_deg):
            dt = min(max(now_s - self._last_s, 0.0), 0.5)   # a gap is not a long cruise
            h = math.radians(heading_deg)
            vf, vr = self.speed * surge, self.speed * sway
            self.north += dt * (vf * math.cos(h) - vr * math.sin(h))
            self.east += dt * (vf * math.sin(h) + vr * math.cos(h))
        self._last_s = now_s
        return self.north, self.east


# ---------------------------------------------------------------------------------- steering
def steer_to(north: float, east: float, heading_deg: float, goal: tuple[float, float], surge_max: float,
             yaw_max: float, stop_m: float = 0.0, slow_m: float = 1.0, yaw_per_deg: float = 1.0 / 45.0,
             point_deg: float = 50.0) -> tuple[float, float, float]:
    """Waypoint steering: yaw towards the goal (proportional to the bearing error, saturating at
    ``yaw_max``), surge only when pointed (scaled by the cosine of the error, zero beyond
    ``point_deg``), slowing inside ``slow_m`` of the stop distance. Returns (surge, yaw, distance)."""
    dn, de = goal[0] - north, goal[1] - east
    dist = math.hypot(dn, de)
    err = wrap_deg_180(math.degrees(math.atan2(de, dn)) - heading_deg)
    yaw = max(-yaw_max, min(yaw_max, err * yaw_per_deg))
    surge = 0.0
    if dist > stop_m and abs(err) < point_deg:
        surge = surge_max * math.cos(math.radians(err)) * min(1.0, (dist - stop_m) / max(slow_m, 1e-3))
    return max(0.0, surge), yaw, dist


# ---------------------------------------------------------------------------------- the planner
@dataclass
class SearchConfig:
    area: WorkArea = field(default_factory=WorkArea.cage)
    camera: CameraGeometry = field(default_factory=CameraGeometry)
    # The slant range inside which the shipped detector finds most organisms at its acquisition
    # score (docs/fuzzy_servo.md, "The search": measured on rendered frames).
    detect_range_m: float = 2.0
    search_altitude_m: float = 1.2      # vehicle centre above the seabed while searching
    leg_spacing_m: float | None = None  # None: the swath at the search altitude, less 20 % overlap
    surge: float = 0.6                  # stick while searching (0.36 m/s)
    yaw: float = 0.6
    min_sighting_count: int = 2         # frames a sighting needs before the search goes back to it
    # a sighting is approached to stop_m (it is then in the lower half of the image)
    sighting_stop_m: float = 0.9
    arrive_s: float = 2.0               # at a sighting, facing it, this long without acquiring: give up
    sighting_timeout_s: float = 15.0    # going to one sighting for longer: give it up
    cell_timeout_s: float = 25.0        # trying to see one cell for longer (a current): skip it
    # net_view.net_fraction at which the net fills the view: turn away (measured on rendered frames:
    # 0.29-0.76 with the net 0.8-1.6 m ahead, at most 0.09 elsewhere)
    net_fills_view: float = 0.25
    net_back_off: float = 0.2           # reverse stick while turning away from the net
    # DVL-less: a square of this half-size around the point where the search started
    dead_reckoned_half_m: float = 4.0
    speed_per_stick_mps: float = 0.59


class SearchPlanner:
    """The goal of the search and the memory behind it, in one position frame: the estimator's
    (``frame == "estimate"``) or, without one, the dead-reckoned frame of :class:`DeadReckoner`
    (``"dead-reckoned"``), whose origin is where the search began without one. A gap in the
    estimate is bridged by dead reckoning in the estimator's frame; a first estimate after dead
    reckoning starts a fresh memory (positions in one frame mean nothing in the other)."""

    def __init__(self, config: SearchConfig | None = None) -> None:
        self.config = c = config or SearchConfig()
        self.camera_height_m = c.search_altitude_m + c.camera.mount_up_m
        spacing = c.leg_spacing_m or 0.8 * c.camera.swath_m(self.camera_height_m, c.detect_range_m)
        self.spacing_m = max(0.5, spacing)
        self.footprint = c.camera.footprint_body(self.camera_height_m, c.detect_range_m)
        self.frame: str | None = None
        self.bridging = False    # in the estimator's frame, dead-reckoning through a gap in the estimate
        self._bridge = (0.0, 0.0)
        self.offset_m = (0.0, 0.0)   # planning position minus the estimate (see locate)
        self.dead_reckoner = DeadReckoner(c.speed_per_stick_mps)
        self._start_frame(None, c.area)
        self.track: deque[tuple[float, float, float, str]] = deque(maxlen=20000)   # (t, north, east, frame)
        self.goals: deque[tuple[float, str, float, float]] = deque(maxlen=2000)    # (t, kind, north, east)

    def _start_frame(self, frame: str | None, area: WorkArea) -> None:
        self.frame, self.area = frame, area
        self.memory = SightingMemory()
        self.coverage = CoverageGrid(area, self.spacing_m)
        self.goal: tuple[str, object] | None = None   # ("sighting", Sighting) | ("cell", index)
        self.goal_since = 0.0
        self._cell_cursor: int | None = None

    # -------------------------------------------------------------- position
    def locate(self, now_s: float, north: float | None, east: float | None, heading_deg: float | None,
               surge: float, sway: float) -> tuple[float, float]:
        """The position to plan with: the estimate when given (finite); while it is missing after
        one was had (the DVL loses the bottom within 0.3 m of it, as in every absorption run),
        dead reckoning from the last position, in the estimator's frame; with none ever, dead
        reckoning in its own frame. Keeps the track.

        When the estimate comes back after a gap, the planning position stays where dead
        reckoning brought it and follows the estimate's changes from there (``offset_m``): an
        autopilot that dead-reckons a DVL holds its estimate while the DVL has no lock, so the
        estimate comes back where the gap began (measured on the simulator: 4 m off after a 10 s
        gap at capture depth, where the commanded surge had moved the vehicle 3 m)."""
        dr = self.dead_reckoner.update(now_s, heading_deg, surge, sway)
        has_estimate = north is not None and east is not None and math.isfinite(north) and math.isfinite(east)
        if has_estimate:
            if self.frame != "estimate":
                self._start_frame("estimate", self.config.area)
                self.offset_m = (0.0, 0.0)
            elif self.bridging:
                bridged = (dr[0] + self._bridge[0], dr[1] + self._bridge[1])
                self.offset_m = (bridged[0] - float(north), bridged[1] - float(east))
            pos = (float(north) + self.offset_m[0], float(east) + self.offset_m[1])
            self._bridge = (pos[0] - dr[0], pos[1] - dr[1])
            self.bridging = False
        elif self.frame == "estimate":
            pos = (dr[0] + self._bridge[0], dr[1] + self._bridge[1])
            self.bridging = True
        else:
            if self.frame != "dead-reckoned":
                h = self.config.dead_reckoned_half_m
                self._start_frame("dead-reckoned", WorkArea.rectangle(dr[0] - h, dr[0] + h, dr[1] - h, dr[1] + h, 0.0))
            pos = dr
        self.track.append((now_s, pos[0], pos[1], self.frame))
        return pos

    # -------------------------------------------------------------- what the camera saw
    def observe(self, now_s: float, pos: tuple[float, float], heading_deg: float | None,
                camera_height_m: float | None, boxes: list, roll: float = 0.0,
                pitch: float = 0.0) -> list[Sighting | None]:
        """A fresh frame: its footprint marks cells searched; each strong box (the caller's
        choice) is projected to the seabed and remembered. Boxes in the camera's pixels; the
        sighting of each box (None where it could not be placed) in the same order."""
        if heading_deg is None or camera_height_m is None or not math.isfinite(camera_height_m):
            return [None] * len(boxes)
        h = math.radians(heading_deg)
        rot = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
        self.coverage.mark_seen(self.footprint @ rot.T + np.asarray(pos))
        seen = []
        for b in boxes:
            u, v = b.center
            p = self.config.camera.seabed_point(u, v, pos[0], pos[1], heading_deg, camera_height_m, roll, pitch)
            if p is None or p[2] > 2.0 * self.config.detect_range_m \
                    or not self.area.contains(p[:2], -self.area.margin_m):   # beyond the net: out of reach
                seen.append(None)
                continue
            seen.append(self.memory.add(p[0], p[1], b.label, b.score, now_s, p[2]))
        return seen

    def captured_at(self, north: float, east: float, target: Sighting | None = None) -> None:
        """A capture with the pipe mouth at (north, east); ``target`` the sighting being approached."""
        if target is not None:
            target.captured = True
        self.memory.mark_captured(north, east)
        self.goal = None

    # -------------------------------------------------------------- the goal
    def restart(self) -> None:
        """A new search (after a capture, or a target lost): choose the goal afresh."""
        self.goal = None

    def choose_goal(self, now_s: float, pos: tuple[float, float]) -> tuple[float, float] | None:
        """The nearest organism seen and not yet captured (inside the area), else the lawn-mower's
        next unsearched cell — on a new search, the unsearched cell nearest to ``pos``."""
        c = self.config
        if self.goal is not None:
            kind, what = self.goal
            if kind == "sighting" and (not what.pending or now_s - self.goal_since > c.sighting_timeout_s):
                if what.pending:
                    what.given_up = True
                self.goal = None
            elif kind == "cell" and (self.coverage.searched[what] or now_s - self.goal_since > c.cell_timeout_s):
                self.coverage.searched[what] = True   # seen, or out of reach for now
                self._cell_cursor = what
                self.goal = None
        if self.goal is None or self.goal[0] == "cell":
            s = self.memory.nearest(*pos, keep=self._worth_going_to)
            if s is not None and (self.goal is None or self.goal[1] is not s):
                self.goal, self.goal_since = ("sighting", s), now_s
                self.goals.append((now_s, "sighting", s.north, s.east))
        if self.goal is None:
            if self._cell_cursor is None or self.coverage.searched.all():
                if self.coverage.searched.all():
                    self.coverage.reset()   # all of it seen: start over
                j = self.coverage.nearest_unsearched(*pos)
            else:
                j = self.coverage.next_in_order(self._cell_cursor)
            if j is None:
                return None
            self.goal, self.goal_since, self._cell_cursor = ("cell", j), now_s, j
            self.goals.append((now_s, "cell", *map(float, self.coverage.centres[j])))
        return self.goal_point()

    def _worth_going_to(self, s: Sighting) -> bool:
        """Pending, seen in ``min_sighting_count`` frames (one box may be a rock scored high once),
        and inside the net."""
        return s.pending and s.count >= self.config.min_sighting_count and \
            self.area.contains((s.north, s.east), -self.area.margin_m)

    def goal_point(self) -> tuple[float, float] | None:
        if self.goal is None:
            return None
        kind, what = self.goal
        if kind == "sighting":
            return what.north, what.east
        n, e = self.coverage.centres[what]
        return float(n), float(e)

    def skip_goal(self) -> None:
        """The way to the goal is blocked (the net ahead): a cell counts as seen, a sighting is
        given up, and the next goal is chosen afresh."""
        if self.goal is not None and self.goal[0] == "cell":
            self.coverage.searched[self.goal[1]] = True
            self._cell_cursor = None
        self.give_up_goal()

    def give_up_goal(self) -> None:
        """The goal sighting was not found where it was placed: drop it (until seen again)."""
        if self.goal is not None and self.goal[0] == "sighting":
            self.goal[1].given_up = True
        self.goal = None

    def new_search(self) -> None:
        """After a capture or a lost target: the next cell is the nearest unsearched one."""
        self.goal = None
        self._cell_cursor = None
