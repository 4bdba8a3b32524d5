"""The simulated operator as a gaze source: a pilot's eyes on the simulator's camera picture.

Plain code, no bus: :mod:`.service` hands it what the pilot would see (the simulator's
truth boxes of the frame on screen, normalised by the frame's size, and the box the servo
approaches) and reads 90 Hz samples from it like from any tracker.

Why the simulator's truth: the operator stands in for a person looking at the picture, and a
person sees the organisms that are there, not the detector's boxes. Nothing here steers the
vehicle; the truth of what the operator looked at (``gaze/truth``) is for evaluation only.

Clock: the samples are stamped on the camera's clock (the simulator's), extrapolated between
frames by the host's monotonic clock times the nominal speedup, and never further than
``max_ahead_s`` past the newest frame (a paused simulator pauses the operator's time too):
this is the clock a screen tracker synchronised to the host has when the video is live.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from services.gaze_tracker.operator import OperatorScene, OperatorSettings, OperatorTruth, SceneTarget, SimulatedOperator
from services.gaze_tracker.samples import RawSample
from services.gaze_tracker.sources.base import SampleBook, SourceStatus
from shared.boxes import iou


SEABED = "seabed"          # a pilot's target label that names a spot on the seabed, not an organism
SEABED_SPOT_ID = -1000     # its id in the operator's scene (organisms' ids are 0 and up)


@dataclass(frozen=True)
class PixelBox:
    x_min: float
    y_min: float
    x_max: float
    y_max: float
    label: str = ""
    object_id: int | None = None


def scene_from_boxes(t_ns: int, boxes: list[PixelBox], width: int, height: int,
                     approached: PixelBox | None) -> OperatorScene:
    """The operator's scene from a frame's boxes in pixels; the attended organism is the truth box
    that overlaps the approached box most (none when nothing is approached or nothing overlaps)."""
    targets = []
    for i, b in enumerate(boxes):
        oid = b.object_id if b.object_id is not None else -1 - i
        targets.append(SceneTarget(object_id=oid, label=b.label, u=0.5 * (b.x_min + b.x_max) / width,
                                   v=0.5 * (b.y_min + b.y_max) / height, w=(b.x_max - b.x_min) / width,
                                   h=(b.y_max - b.y_min) / height))
    attending = None
    if approached is not None and approached.label == SEABED:
        # a spot on the seabed the pilot means to send the vehicle to (gaze waypoints): the eye
        # treats it as it treats an organism, a small target to fixate and follow
        targets.append(SceneTarget(object_id=SEABED_SPOT_ID, label=SEABED,
                                   u=0.5 * (approached.x_min + approached.x_max) / width,
                                   v=0.5 * (approached.y_min + approached.y_max) / height,
                                   w=max(approached.x_max - approached.x_min, 1.0) / width,
                                   h=max(approached.y_max - approached.y_min, 1.0) / height))
        return OperatorScene(t_ns=t_ns, targets=targets, attending_id=SEABED_SPOT_ID)
    if approached is not None and targets:
        overlaps = [(iou(approached, b), t.object_id) for b, t in zip(boxes, targets)]
        best, oid = max(overlaps)
        attending = oid if best > 0.1 else None
    return OperatorScene(t_ns=t_ns, targets=targets, attending_id=attending)



class SimulatedOperatorSource:
    """:class:`.operator.SimulatedOperator` behind the gaze-source interface."""

    name = "sim"

    def __init__(self, settings: OperatorSettings, speedup: float = 1.0, max_ahead_s: float = 0.2,
                 host: Callable[[], float] = time.monotonic) -> None:
        self.operator = SimulatedOperator(settings)
        self.rate_hz = settings.rate_hz
        self.speedup = speedup
        self.max_ahead_ns = int(max_ahead_s * 1e9)
        self._host = host
        self._lock = threading.Lock()
        self._frame: tuple[int, float] | None = None   # newest frame: (stamp ns, host s)
        self._scene: OperatorScene | None = None
        self._t_ns: int | None = None                   # the operator's clock: samples made up to here
        self.truths: list[tuple[RawSample, OperatorTruth]] = []
        self.book = SampleBook()
        self.connected = False

    def open(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def status(self) -> SourceStatus:
        detail = "" if self._frame is not None else "no camera picture yet: the operator has nothing to look at"
        return self.book.status(self.connected, "simulated operator", detail=detail)

    def see(self, scene: OperatorScene) -> None:
        """A new picture on the screen (a camera frame and its boxes)."""
        with self._lock:
            self._frame = (scene.t_ns, self._host())
            self._scene = scene

    def _now_ns(self) -> int | None:
        if self._frame is None:
            return None
        stamp, host_at = self._frame
        ahead = int((self._host() - host_at) * self.speedup * 1e9)
        return stamp + min(max(ahead, 0), self.max_ahead_ns)

    def read(self, timeout_s: float) -> list[RawSample]:
        """The samples due by now (waits up to one sample period for the first); their truths
        wait in :attr:`truths` for the caller."""
        deadline = self._host() + timeout_s
        while True:
            with self._lock:
                scene, now = self._scene, self._now_ns()
                if scene is not None:
                    self.operator.observe(scene)
                    self._scene = None
                if now is not None and self._t_ns is None:
                    self._t_ns = now
                out: list[tuple[RawSample, OperatorTruth]] = []
                if now is not None and now > (self._t_ns or now):
                    out = self.operator.advance(now)
                    self._t_ns = now
            if out:
                self.truths.extend(out)
                for sample, _ in out:
                    self.book.offer(sample.t_ns, sample.u, sample.v, sample.valid, sample.confidence)
                return [sample for sample, _ in out]
            if self._host() >= deadline:
                return []
            time.sleep(min(1.0 / (self.rate_hz * max(self.speedup, 1e-3)), max(0.0, deadline - self._host())))

    def take_truths(self) -> list[tuple[RawSample, OperatorTruth]]:
        out, self.truths = self.truths, []
        return out
