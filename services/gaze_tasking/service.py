"""Gaze tasking service: paper 001's selection by fixation and gaze waypoints wired to the bus.

Inputs (declared in the package's ServiceSpec): ``gaze/fixation`` (an onset asks for a crop; a
close ends a look, which selects only if it lasted ``select_dwell_ms``), ``gaze/sample`` (their
stamps say when a look has lasted that long), ``camera/forward`` (the newest JPEG, kept undecoded until a crop
needs it), ``detector/detections`` (each frame's boxes keep the selection on track; the newest
stand in for an unanswered crop), the latest ``vehicle/telemetry`` and ``servo/state``, and
``capture/event``.

Outputs: ``gaze/selection`` (on every change, with every tracked frame, and once a second while
nothing is selected) and ``gaze/waypoint`` (each fixation on no organism: a candidate that drives
nothing until the pilot confirms it, ``POST /api/v1/goto {"source": "gaze"}``). Serves
``tasking/control``: release the selection, hand over the newest waypoint, the status.
Calls ``detector/detect_crop``.

Threads: the Zenoh callbacks only file what arrived (under one lock with the selector); one crop
worker takes the newest onset (an older one waiting is dropped and counted: the pilot has moved
on), cuts the crop from the newest frame, asks the detector and applies the answer. The
selection's times are the camera's clock: the stamps of fixations and frames, advanced between
them by this host's clock times the nominal speedup.

Run alone: ``python -m services.gaze_tasking.service`` (``trepang run gaze_tasking``).
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, Field

from services.gaze_tasking.geometry import NOMINAL_SIZE_M, CameraModel, enlarge
from services.gaze_tasking.selection import Box, CropPlan, FrameBoxes, GazeSelector, Selection, SelectionSettings
from services.gaze_tasking.tasking import TaskingGeometry, VehiclePose
from shared import topics
from shared.bus import BusError
from shared.clock import nominal_speedup
from shared.jpeg import decode_image, encode_jpeg
from shared.runtime import Service, run_service
from shared.schemas import (BoundingBox, CaptureEvent, DetectRequest, Detections, Fixation, GazeSample, GazeSelection,
                            GazeWaypoint, ImageHeader, TaskingReply, TaskingRequest, Telemetry, Waypoint)
from shared.settings import ServiceSettings

ENGAGED_PHASES = ("approach", "align", "absorb", "confirm")


class CameraSettings(BaseModel):
    """The forward camera's intrinsics (at ``width`` x ``height``; scaled to the stream's size)
    and its mount: the simulator's camera by default (docs/simulator.md)."""

    width: int = Field(640, gt=0)
    height: int = Field(480, gt=0)
    fx: float = Field(381.36, gt=0.0, description="focal length in pixels (80 deg horizontal field of view)")
    fy: float = Field(381.36, gt=0.0)
    cx: float | None = Field(None, description="principal point; default the image centre")
    cy: float | None = None
    tilt_deg: float = Field(35.0, ge=-90.0, le=90.0, description="down from the vehicle's forward axis")
    mount_body: tuple[float, float, float] = Field((0.20, 0.0, -0.05), description="forward, right, down of "
                                                                                    "the vehicle's centre, m")

    def model(self) -> CameraModel:
        return CameraModel(self.width, self.height, self.fx, self.fy,
                           self.width / 2.0 if self.cx is None else self.cx,
                           self.height / 2.0 if self.cy is None else self.cy, self.tilt_deg, self.mount_body)


class GazeTaskingSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "gaze_tasking"

    camera: CameraSettings = Field(default_factory=CameraSettings)
    nominal_size_m: dict[str, tuple[float, float]] = Field(
        default_factory=lambda: dict(NOMINAL_SIZE_M),
        description="each class's footprint (length, width) in m, for eq. 21 (the site's typical animals)")
    tolerance_px: float = Field(24.0, ge=0.0, le=200.0, description="cross-check: the gaze may lie this far "
                                                                    "outside a box (pixels of the camera image)")
    min_score: float = Field(0.15, ge=0.0, le=1.0, description="a weaker box selects nothing")
    strong_score: float = Field(0.5, ge=0.0, le=1.0, description="a box this strong takes the gaze within "
                                                                 "tolerance_px; a weaker one needs it nearer (a "
                                                                 "third of it at min_score): clutter scores weakly")
    plausible_factor: float = Field(2.0, ge=1.0, description="a box whose eq. 21 range and seabed-ray range differ "
                                                             "by more than this factor is no organism")
    look_away_s: float = Field(6.0, gt=0.0, description="no fixation on the selection this long: released "
                                                       "(not while a capture run goes for it)")
    lost_release_s: float = Field(10.0, gt=0.0, description="the selection out of view this long: released")
    select_dwell_ms: float = Field(300.0, ge=0.0, le=3000.0, description="a look at an organism selects it once "
                                                                      "it has lasted this long")
    switch_window_s: float = Field(3.0, gt=0.0, description="during a capture run: a second look at another "
                                                           "organism within this switches to it")
    switch_dwell_ms: float = Field(700.0, gt=0.0, description="... or one look this long")
    use_frame_detections: bool = Field(True, description="the newest full-frame boxes (under 0.5 s old) stand in "
                                                         "for an unanswered crop")
    crop_scale: float = Field(2.0, ge=1.0, le=4.0, description="the crop is enlarged this many times for the "
                                                             "detector: far organisms seen as big as near ones "
                                                             "(measured: docs/gaze_tasking.md)")
    crop_timeout_s: float = Field(1.0, gt=0.0, le=10.0, description="wait this long for the detector's crop answer")
    max_goto_m: float = Field(5.0, gt=0.0, le=50.0, description="the waypoints' safety zone: no farther from the "
                                                              "vehicle than this (paper 001)")
    seabed_depth_m: float | None = Field(None, ge=0.0, le=11000.0,
                                         description="a flat seabed's depth, used without a DVL or a seabed estimate")
    floor_memory_s: float = Field(300.0, gt=0.0, description="without a DVL lock, the seabed depth the DVL last "
                                                           "measured stands this long (host seconds)")
    altitude_sensor_below_center_m: float = Field(0.127, ge=-2.0, le=2.0,
                                                  description="the DVL's transducer under the vehicle's centre, m")

    def selection(self) -> SelectionSettings:
        return SelectionSettings(tolerance_px=self.tolerance_px, min_score=self.min_score,
                                 strong_score=self.strong_score,
                                 look_away_s=self.look_away_s, lost_release_s=self.lost_release_s,
                                 switch_window_s=self.switch_window_s, switch_dwell_ms=self.switch_dwell_ms,
                                 select_dwell_ms=self.select_dwell_ms,
                                 use_frame_detections=self.use_frame_detections)

    def geometry(self) -> TaskingGeometry:
        return TaskingGeometry(self.camera.model(), dict(self.nominal_size_m), self.altitude_sensor_below_center_m,
                               self.seabed_depth_m, self.max_goto_m)


def box_of(b: BoundingBox) -> Box:
    return Box(float(b.x_min), float(b.y_min), float(b.x_max), float(b.y_max), b.label, float(b.score), b.object_id)


def pose_of(telemetry: Telemetry | None, seabed_depth_m: float | None) -> VehiclePose:
    if telemetry is None:
        return VehiclePose(seabed_depth_m=seabed_depth_m)
    p = telemetry.position
    valid = p is not None and p.valid
    return VehiclePose(depth_m=telemetry.depth_m, roll_rad=telemetry.roll_rad or 0.0,
                       pitch_rad=telemetry.pitch_rad or 0.0, heading_deg=telemetry.heading_deg,
                       altitude_m=telemetry.altitude_m, north_m=p.north_m if valid else None,
                       east_m=p.east_m if valid else None, seabed_depth_m=seabed_depth_m,
                       stamp_ns=telemetry.stamp_ns)


class GazeTaskingService(Service):
    """gaze/fixation + camera + detections -> gaze/selection, gaze/waypoint; serves tasking/control."""

    Settings = GazeTaskingSettings
    description = ("Paper 001's gaze tasking: a fixation on an organism selects it for the capture (crop "
                   "detection, cross-check, tracking, range from the box); a fixation on the seabed makes a waypoint.")

    def start(self) -> None:
        s: GazeTaskingSettings = self.settings
        self.selector = GazeSelector(s.selection())
        self.geometry = s.geometry()
        self.selector.plausible = self._plausible
        self.speedup = nominal_speedup()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: tuple[CropPlan, Fixation] | None = None
        self._frame: tuple[ImageHeader, bytes] | None = None
        self._clock: tuple[int, float] | None = None   # newest camera-clock stamp, host time it came
        self._waypoint: GazeWaypoint | None = None
        self.counts: collections.Counter[str] = collections.Counter()
        self.selection_pub = self.bus.publisher(topics.GAZE_SELECTION)
        self.waypoint_pub = self.bus.publisher(topics.GAZE_WAYPOINT)
        self.telemetry = self.bus.input(topics.TELEMETRY)
        self.servo_state = self.bus.input(topics.SERVO_STATE)
        self.bus.input(topics.GAZE_FIXATION, self._on_fixation)
        self.bus.input(topics.GAZE_SAMPLE, self._on_sample)
        self.bus.input(topics.CAMERA_FORWARD, self._on_frame)
        self.bus.input(topics.DETECTIONS, self._on_detections)
        self.bus.input(topics.CAPTURE, self._on_capture)
        self.bus.serve(topics.TASKING_CONTROL, self._on_control)
        self._last_published: Selection | None = None
        self._last_floor: tuple[float, float] | None = None   # seabed depth the DVL last measured, host time
        self._next_idle_publish = 0.0

    # ------------------------------------------------------------------ clock
    def _advance_clock(self, stamp_ns: int) -> None:
        if self._clock is None or stamp_ns > self._clock[0]:
            self._clock = (stamp_ns, time.monotonic())

    def now_ns(self) -> int:
        """The camera's clock now: the newest stamp seen, advanced by the host's clock since."""
        if self._clock is None:
            return 0
        stamp, host = self._clock
        return stamp + int((time.monotonic() - host) * self.speedup * 1e9)

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_frame(self, header: ImageHeader, jpeg: bytes) -> None:
        with self._lock:
            self._frame = (header, jpeg)
            self._advance_clock(header.stamp_ns)
            self.selector.picture(header.seq, header.stamp_ns, header.width, header.height)

    def _on_detections(self, det: Detections) -> None:
        if det.crop is not None:
            return   # a crop's answer (ours or another's): the worker applies its own
        frame = FrameBoxes(det.image_seq, det.image_stamp_ns, det.width, det.height,
                           tuple(box_of(b) for b in det.boxes))
        with self._lock:
            self._advance_clock(det.image_stamp_ns)
            self._update_engaged()
            selection = self.selector.detections(frame)
            self._publish(selection, force=selection.state != "none")

    def _on_sample(self, sample: GazeSample) -> None:
        with self._lock:
            self._advance_clock(sample.stamp_ns)
            self._publish(self.selector.gaze_time(sample.stamp_ns))

    def _on_fixation(self, fixation: Fixation) -> None:
        with self._wake:
            self._advance_clock(fixation.stamp_ns)
            if fixation.phase == "closed":
                self._publish(self.selector.closed(fixation.start_ns, fixation.duration_ms, self.now_ns()))
                return
            plan = self.selector.onset(fixation.u, fixation.v, fixation.start_ns, fixation.stamp_ns)
            if plan is None:
                self.counts["onsets_without_frame"] += 1
                return
            if self._pending is not None:
                self.counts["onsets_superseded"] += 1
            self._pending = (plan, fixation)
            self._wake.notify()

    def _on_capture(self, _event: CaptureEvent) -> None:
        with self._lock:
            self._publish(self.selector.captured(self.now_ns()))

    def _on_control(self, request: TaskingRequest, _blob: bytes | None) -> TaskingReply:
        with self._lock:
            if request.action == "release":
                selection = self.selector.release("released by the pilot")
                self._publish(selection)
                return TaskingReply(ok=True, message="released", selection=self._message(selection))
            if request.action == "waypoint":
                return self._waypoint_reply(request.max_age_s)
            return TaskingReply(ok=True, message=self.selector.reason, selection=self._message(self.selector.selection),
                                waypoint=self._waypoint)

    def _waypoint_reply(self, max_age_s: float) -> TaskingReply:
        wp = self._waypoint
        if wp is None:
            return TaskingReply(ok=False, message="no waypoint: look at a spot on the seabed first")
        age_s = (self.now_ns() - wp.stamp_ns) / 1e9
        if age_s > max_age_s:
            return TaskingReply(ok=False, message=f"the newest waypoint is {age_s:.1f} s old (over {max_age_s:g} s): "
                                                  "look at the spot again, then confirm")
        return TaskingReply(ok=True, message=f"waypoint {wp.waypoint.distance_m:.1f} m away", waypoint=wp)

    def _plausible(self, box: Box, width: int, height: int) -> bool:
        pose = self._pose()
        return self.geometry.plausible(box, width, height, pose, self.settings.plausible_factor)

    def _pose(self) -> VehiclePose:
        """The vehicle's pose from the newest telemetry; the seabed's depth, when the DVL has no
        lock (closer than 0.3 m to the sand, as after a capture), from the servo's estimate or the
        last the DVL measured (a net cage's seabed is flat over the few metres a goto covers)."""
        telemetry = self.telemetry.fresh()
        servo = self.servo_state.fresh()
        seabed = servo.seabed_depth_m if servo is not None else None
        if telemetry is not None and telemetry.altitude_m is not None and telemetry.depth_m is not None:
            self._last_floor = (telemetry.depth_m + self.settings.altitude_sensor_below_center_m + telemetry.altitude_m,
                                time.monotonic())
        elif seabed is None and self._last_floor is not None \
                and time.monotonic() - self._last_floor[1] < self.settings.floor_memory_s:
            seabed = self._last_floor[0]
        return pose_of(telemetry, seabed)

    def _update_engaged(self) -> None:
        """Whether a capture run goes for the selection (the servo approaches, aligns or absorbs it)."""
        state = self.servo_state.fresh()
        self.selector.engaged = state is not None and state.phase in ENGAGED_PHASES

    # ------------------------------------------------------------------ the crop worker (main loop)
    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            with self._wake:
                if self._pending is None:
                    self._wake.wait(0.2)
                job, self._pending = self._pending, None
                frame = self._frame
            if job is None:
                self._idle_publish()
            else:
                self._crop(job[0], job[1], frame)

    def _crop(self, plan: CropPlan, fixation: Fixation, frame: tuple[ImageHeader, bytes] | None) -> None:
        boxes, error = None, ""
        if frame is None:
            error = "no camera frame"
        else:
            try:
                boxes = self._detect_crop(plan, frame)
            except (BusError, ValueError) as exc:
                error = str(exc)
                self.counts["crop_errors"] += 1
                self.log.warning("crop for the fixation at (%.2f, %.2f) unanswered: %s", fixation.u, fixation.v, exc)
        with self._lock:
            self._update_engaged()
            selection = self.selector.crop_answered(plan, boxes, self.now_ns(), error)
            self._publish(selection)
            if self.selector.last_looked_at is None:   # on no organism (or nobody could say): the seabed
                self._make_waypoint(plan, fixation)

    def _detect_crop(self, plan: CropPlan, frame: tuple[ImageHeader, bytes]) -> list[Box]:
        header, jpeg = frame
        image = decode_image(jpeg)
        x0, y0, x1, y1 = (int(round(c * header.width / plan.width)) if i % 2 == 0
                          else int(round(c * header.height / plan.height)) for i, c in enumerate(plan.box))
        crop = enlarge(image[y0:y1, x0:x1], self.settings.crop_scale)
        request = DetectRequest(image_seq=header.seq, scale=self.settings.crop_scale, min_score=self.settings.min_score,
                                crop=BoundingBox(x_min=x0, y_min=y0, x_max=x1, y_max=y1, label="crop"))
        reply = self.bus.request(topics.DETECT_CROP, request, blob=encode_jpeg(crop, 90),
                                 timeout_s=self.settings.crop_timeout_s)
        self.counts["crops"] += 1
        self.counts["crop_boxes"] += len(reply.boxes)
        return [box_of(b) for b in reply.boxes]

    def _make_waypoint(self, plan: CropPlan, fixation: Fixation) -> None:
        """A fixation on no organism: the seabed point it looks at, a waypoint candidate."""
        pose = self._pose()
        fix, why = self.geometry.waypoint(fixation.u, fixation.v, plan.width, plan.height, pose)
        if fix is None:
            self.counts["waypoints_refused"] += 1
            self.selector.reason = f"no waypoint: {why}"
            return
        wp = GazeWaypoint(stamp_ns=fixation.stamp_ns, u=fixation.u, v=fixation.v,
                          fixation_start_ns=fixation.start_ns, ray_range_m=min(fix.ray_range_m, 1e5),
                          clipped=fix.clipped, altitude_source=fix.altitude_source,
                          waypoint=Waypoint(frame=fix.frame, north_m=fix.north_m, east_m=fix.east_m,
                                            heading_deg=fix.heading_deg, distance_m=fix.distance_m,
                                            set_stamp_ns=pose.stamp_ns, source="gaze"))
        self._waypoint = wp
        self.waypoint_pub.put(wp)
        self.counts["waypoints"] += 1

    # ------------------------------------------------------------------ publishing (under the lock)
    def _message(self, sel: Selection) -> GazeSelection:
        ranges = None
        if sel.box is not None and sel.width:
            pose = self._pose()
            ranges = self.geometry.ranges(sel.box, sel.width, sel.height, pose)
        box = None if sel.box is None else BoundingBox(x_min=sel.box.x_min, y_min=sel.box.y_min, x_max=sel.box.x_max,
                                                       y_max=sel.box.y_max, label=sel.box.label or "organism",
                                                       score=min(1.0, max(0.0, sel.box.score)))
        return GazeSelection(stamp_ns=max(self.now_ns(), 0), state=sel.state, track_id=sel.track_id,
                             label=sel.box.label if sel.box else "", box=box, image_seq=sel.image_seq,
                             image_stamp_ns=sel.image_stamp_ns, width=sel.width, height=sel.height,
                             range_m=_bounded(ranges.fused_m if ranges else None, 100.0),
                             range_box_m=_bounded(ranges.box_m if ranges else None, 1000.0),
                             range_ray_m=_bounded(ranges.ray_m if ranges else None, 1000.0),
                             fixation_start_ns=sel.fixation_start_ns, selected_stamp_ns=sel.selected_ns,
                             via=sel.via, reason=sel.reason[:200],
                             crop=None if sel.crop is None else BoundingBox(x_min=sel.crop[0], y_min=sel.crop[1],
                                                                           x_max=sel.crop[2], y_max=sel.crop[3],
                                                                           label="crop"))

    def _publish(self, sel: Selection, force: bool = False) -> None:
        if not force and sel == self._last_published:
            return
        self._last_published = sel
        self.selection_pub.put(self._message(sel))
        self.counts["selection_messages"] += 1

    def _idle_publish(self) -> None:
        """Once a second: the state, and the timeouts (lost, released) even when no frame comes."""
        if time.monotonic() < self._next_idle_publish:
            return
        self._next_idle_publish = time.monotonic() + 1.0
        with self._lock:
            selection = self.selector.tick(self.now_ns()) if self._clock is not None else self.selector.selection
            self._publish(selection, force=True)

    def stats_detail(self) -> dict[str, Any]:
        if not hasattr(self, "selector"):
            return {}
        sel = self.selector.selection
        return {"selection": sel.state, "track_id": sel.track_id, "reason": self.selector.reason,
                **self.selector.counts, **self.counts}


def _bounded(value: float | None, limit: float) -> float | None:
    return None if value is None or not (0.0 <= value <= limit) else float(value)


if __name__ == "__main__":
    sys.exit(run_service(GazeTaskingService))
