"""Detector service: camera frames in, :class:`~shared.schemas.Detections` out; crop requests answered.

Run alone: ``python -m services.detector.service`` (or ``trepang run detector``);
several identical processes share one camera stream (see :mod:`.sharing`).

* Input policy: **latest frame wins**. The Zenoh callback only files the frame
  (if it is this instance's share) into a one-slot mailbox; the worker thread
  takes the newest. A frame overwritten before the worker got to it is a stale
  drop, counted in the stats (``dropped_stale``): a slow detector never builds a queue.
* Output: one Detections per processed frame on ``detector/detections`` with the
  frame's ``seq`` and ``stamp_ns`` as ``image_seq`` / ``image_stamp_ns``, the
  decode + inference time as ``latency_ms`` and this process's instance id.
* Crop requests (``detector/detect_crop``, paper 001's 300x300 crop around a
  fixation): the request's ``crop`` says where the crop lies in the frame and
  the JPEG of the crop travels as the query attachment. The reply's boxes are
  in **full-frame pixels** (the crop's offset added back), ``width``/``height``
  are the crop's size and ``crop`` echoes the request. Every instance serves
  crop requests; Zenoh delivers a query to one or all of them, and the
  requester takes the first reply.
* **Crops preempt frames**: the worker takes waiting crops before the pending
  frame, so a crop waits at most for the inference in progress (gaze tasking
  waits on the reply; the servo only ever wants the newest frame, which stays in
  its mailbox and is overwritten by a newer one as before).
* A bad crop request is refused at once with an error reply, before it takes
  the worker, and counted (``bad_crops``): no JPEG, a JPEG that does not
  decode, an empty crop box, a box that reaches outside the frame (negative
  corners, or beyond the size of the frame ``image_seq`` names when this
  process saw it, else of the newest frame seen), or a JPEG whose size is not
  the box's.
* Device: CUDA when present (``device=auto``), else CPU. On CUDA the worker runs
  the pending frame and the waiting crop requests as one batch (up to ``max_batch``).
* Bad input never stops it: an undecodable JPEG is dropped and counted on the
  camera key (``bus.count_drop``); a checkpoint that is missing, unreadable or of
  other classes than ``classes`` is a logged error, the service stays up in
  state ``degraded`` (out of the frame share, crop requests answered with the
  error) and retries when the file changes; a bad replacement for a working
  model keeps the working one.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from services.detector.classes import DEFAULT_CLASSES
from services.detector.data import decode_jpeg_rgb
from services.detector.sharing import FrameSharing
from shared import topics
from shared.bus import Alive
from shared.checkpoints import FileWatch
from shared.runtime import Service, run_service
from shared.schemas import BoundingBox, DetectRequest, Detections, ImageHeader, ServiceStats
from shared.settings import ServiceSettings

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"


class DetectorSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "detector"

    model: Path = Field(DEFAULT_MODEL, description="checkpoint to run (the shipped real-time model by default)")
    device: str = Field("auto", description="auto (CUDA when present, else CPU), cpu, cuda, cuda:1 ...")
    classes: list[str] = Field(list(DEFAULT_CLASSES), description="classes the checkpoint must detect, in order")
    score_threshold: float = Field(0.3, ge=0.0, le=1.0, description="boxes below this score are not published")
    threads: int = Field(1, ge=0, description="torch CPU threads (0: torch's default). 1 by default: the detector "
                         "shares 2 cores with the stack, and there two OpenMP threads wait on each other (bench: "
                         "1.1 fps with 2 under load; on an idle machine 24 fps with 1, 41 with 2: raise it when "
                         "the detector has the cores to itself)")
    share_frames: bool = Field(True, description="share the camera stream with the other detector processes")
    max_batch: int = Field(8, ge=1, le=64, description="frames + crops per forward pass on CUDA")
    crop_timeout_s: float = Field(3.0, gt=0.0, description="how long a crop request may wait for the worker")
    max_crops_waiting: int = Field(16, ge=1, description="crop requests queued for the worker; more are refused "
                                   "as busy at once")
    reload_check_s: float = Field(2.0, gt=0.0, description="how often to check the checkpoint file for changes")


# Frame sizes remembered by seq, to check a crop request against the frame it names.
FRAME_SIZES_KEPT = 256
# A crop JPEG may differ from its box by this much: boxes are floats, crops whole pixels.
CROP_SIZE_TOLERANCE_PX = 1.0


class CropRequestError(ValueError):
    """A crop request that cannot be served as asked (the reply says why)."""


def check_crop(crop: BoundingBox, image_shape: tuple[int, ...], frame_size: tuple[int, int] | None,
               scale: float = 1.0) -> None:
    """Refuse a crop box that is empty, reaches outside the frame (``frame_size`` = (width, height)
    when known) or disagrees with the size of its decoded JPEG (``image_shape``, rows first; the
    box's size times ``scale``, the request's enlargement)."""
    w, h = crop.x_max - crop.x_min, crop.y_max - crop.y_min
    if not (w > 0 and h > 0):
        raise CropRequestError(f"empty crop box {crop.x_min:g},{crop.y_min:g} - {crop.x_max:g},{crop.y_max:g}")
    if crop.x_min < 0 or crop.y_min < 0:
        raise CropRequestError(f"crop box starts outside the frame at ({crop.x_min:g}, {crop.y_min:g})")
    if frame_size is not None and (crop.x_max > frame_size[0] + CROP_SIZE_TOLERANCE_PX
                                   or crop.y_max > frame_size[1] + CROP_SIZE_TOLERANCE_PX):
        raise CropRequestError(f"crop box ends at ({crop.x_max:g}, {crop.y_max:g}), outside the "
                               f"{frame_size[0]}x{frame_size[1]} frame")
    rows, cols = image_shape[:2]
    if abs(cols - w * scale) > CROP_SIZE_TOLERANCE_PX * scale or abs(rows - h * scale) > CROP_SIZE_TOLERANCE_PX * scale:
        raise CropRequestError(f"crop JPEG is {cols}x{rows} px but its box is {w:g}x{h:g}"
                               + (f" enlarged {scale:g} times" if scale != 1.0 else ""))


@dataclass(eq=False)          # compared by identity (it holds an image array)
class _CropJob:
    request: DetectRequest
    image: np.ndarray
    done: threading.Event = field(default_factory=threading.Event)
    reply: Detections | None = None
    error: str | None = None


class DetectorService(Service):
    """Organism detector (paper 002): detections per camera frame and crop requests."""

    Settings = DetectorSettings
    description = "organism detector: camera frames -> detections; crop requests (paper 001)"

    def start(self) -> None:
        import torch

        s: DetectorSettings = self.settings
        if s.threads:
            torch.set_num_threads(s.threads)
        self.detector = None
        self.model_error = ""
        self._model_file = FileWatch(s.model)
        self.sharing = FrameSharing(self.bus.instance, s.share_frames)
        self._load_model(initial=True)
        self._cond = threading.Condition()
        self._pending: tuple[ImageHeader, bytes, float] | None = None
        self._crops: collections.deque[_CropJob] = collections.deque()
        self._frame_sizes: collections.OrderedDict[int, tuple[int, int]] = collections.OrderedDict()
        self._last_frame_size: tuple[int, int] | None = None
        self.counts = collections.Counter()
        self._latencies: collections.deque[float] = collections.deque(maxlen=200)
        self._done_times: collections.deque[float] = collections.deque(maxlen=200)
        self._camera_key = self.bus.key(topics.CAMERA_FORWARD)
        self._pub = self.bus.publisher(topics.DETECTIONS)
        self.bus.watch_health(self._on_member, service="detector")
        self.bus.subscribe(topics.STATS, self._on_stats, "detector", "*")
        self.bus.subscribe(topics.CAMERA_FORWARD, self._on_frame)
        # the crop handler waits for the inference worker (up to crop_timeout_s): answered from
        # two bus worker threads, never on Zenoh's callback thread (frames keep arriving meanwhile)
        self.bus.serve(topics.DETECT_CROP, self._on_crop, workers=2, max_waiting=s.max_crops_waiting)

    # ------------------------------------------------------------------ model
    def _load_model(self, initial: bool = False) -> None:
        from services.detector.inference import CheckpointError, Detector

        s: DetectorSettings = self.settings
        path = Path(s.model)
        self._model_file.mark()
        try:
            detector = Detector(path, s.device, expected_classes=s.classes, score_threshold=s.score_threshold)
        except (CheckpointError, OSError, ValueError, RuntimeError) as exc:
            self.model_error = str(exc)
            if self.detector is None:
                self.state = "degraded"
                self.sharing.set_self_ready(False)
                self.log.error("no usable model, detecting nothing until %s is fixed: %s", path, exc)
            else:
                self.log.error("new checkpoint rejected, keeping %s: %s", self.detector.name, exc)
            return
        self.detector = detector
        self.model_error = ""
        self.state = "running"
        self.sharing.set_self_ready(True)
        self.log.info("%s model %s on %s, classes %s", "loaded" if initial else "reloaded", detector.name,
                      detector.device, detector.classes)

    def _check_reload(self) -> None:
        if self._model_file.changed():
            self._load_model()

    # ------------------------------------------------------------------ inputs (Zenoh threads: keep short)
    def _on_member(self, alive: Alive, appeared: bool) -> None:
        self.sharing.set_alive(alive.instance, appeared)

    def _on_stats(self, stats: ServiceStats) -> None:
        if stats.service == "detector":
            self.sharing.set_state(stats.instance, stats.state != "degraded")

    def _on_frame(self, header: ImageHeader, data: bytes) -> None:
        self.counts["received"] += 1
        self._remember_size(header)
        if not self.sharing.owns(header.seq):
            self.counts["not_mine"] += 1
            return
        with self._cond:
            if self._pending is not None:
                self.counts["dropped_stale"] += 1
            self._pending = (header, data, time.monotonic())
            self._cond.notify()

    def _remember_size(self, header: ImageHeader) -> None:
        """Every frame's size by seq (also the frames another process takes: a crop may name any)."""
        size = (header.width, header.height)
        with self._cond:
            self._last_frame_size = size
            self._frame_sizes[header.seq] = size
            while len(self._frame_sizes) > FRAME_SIZES_KEPT:
                self._frame_sizes.popitem(last=False)

    def _frame_size(self, image_seq: int) -> tuple[int, int] | None:
        with self._cond:
            return self._frame_sizes.get(image_seq, self._last_frame_size)

    def _on_crop(self, request: DetectRequest, blob: bytes | None) -> Detections:
        """A bus worker thread: check and decode the crop here (a bad one is refused without
        waiting for the model), then queue it ahead of the frames and wait for the worker."""
        if self.detector is None:
            raise RuntimeError(f"detector has no usable model: {self.model_error}")
        try:
            if not blob:
                raise CropRequestError("crop request without the JPEG crop as attachment")
            try:
                image = decode_jpeg_rgb(blob)
            except ValueError as exc:
                raise CropRequestError(f"bad crop image: {exc}") from exc
            check_crop(request.crop, image.shape, self._frame_size(request.image_seq), request.scale)
        except CropRequestError:
            self.counts["bad_crops"] += 1
            raise
        job = _CropJob(request, image)
        with self._cond:
            if len(self._crops) >= self.settings.max_crops_waiting:
                self.counts["crops_busy"] += 1
                raise RuntimeError(f"detector busy: {len(self._crops)} crop requests already waiting")
            self._crops.append(job)
            self._cond.notify()
        if not job.done.wait(self.settings.crop_timeout_s):
            with self._cond:          # nobody waits for it any more: do not spend an inference on it
                if job in self._crops:
                    self._crops.remove(job)
            self.counts["crops_timed_out"] += 1
            raise TimeoutError(f"crop not processed within {self.settings.crop_timeout_s:.1f} s")
        if job.error:
            raise RuntimeError(job.error)
        return job.reply

    # ------------------------------------------------------------------ worker
    def run(self, stop: threading.Event) -> None:
        next_reload = time.monotonic() + self.settings.reload_check_s
        while not stop.is_set():
            with self._cond:
                if self._pending is None and not self._crops:
                    self._cond.wait(0.1)
                frame, crops = self._next_batch()
            if frame is not None or crops:
                try:
                    self._process(frame, crops)
                except Exception as exc:  # a model bug must not end the service
                    self.counts["errors"] += 1
                    self.log.exception("detection failed")
                    for job in crops:
                        job.error = f"{type(exc).__name__}: {exc}"
                        job.done.set()
            if time.monotonic() >= next_reload:
                self._check_reload()
                next_reload = time.monotonic() + self.settings.reload_check_s

    def _next_batch(self) -> tuple[tuple[ImageHeader, bytes, float] | None, list[_CropJob]]:
        """What the next forward pass runs (call holding ``_cond``): the waiting crops first, up to
        the batch size (1 on CPU), then the pending frame if there is room. A frame left behind
        stays in its mailbox, where a newer frame replaces it (drop-oldest, counted)."""
        limit = self.settings.max_batch if self._on_cuda() else 1
        crops = []
        while self._crops and len(crops) < limit:
            crops.append(self._crops.popleft())
        frame = None
        if len(crops) < limit:
            frame, self._pending = self._pending, None
        return frame, crops

    def _on_cuda(self) -> bool:
        return self.detector is not None and self.detector.device.type == "cuda"

    def _process(self, frame: tuple[ImageHeader, bytes, float] | None, crops: list[_CropJob]) -> None:
        detector = self.detector
        start = time.perf_counter()
        images, kinds = [], []
        if frame is not None:
            header, data, _ = frame
            if detector is None:
                self.counts["no_model"] += 1
            else:
                try:
                    images.append(decode_jpeg_rgb(data))
                    kinds.append(("frame", frame))
                except ValueError as exc:
                    self.counts["bad_frames"] += 1
                    self.bus.count_drop(self._camera_key, f"frame seq {header.seq}: {exc}")
        for job in crops:
            images.append(job.image)
            kinds.append(("crop", job))
        if not images or detector is None:
            for job in crops:
                if not job.done.is_set():
                    job.error = f"detector has no usable model: {self.model_error}"
                    job.done.set()
            return
        # a crop may ask for weaker boxes than frames publish (gaze tasking cross-checks them with the gaze)
        thresholds = [None if kind == "frame" else item.request.min_score for kind, item in kinds]
        predictions = detector.predict_batch(images, thresholds)
        latency = (time.perf_counter() - start) * 1000.0
        for (kind, item), image, pred in zip(kinds, images, predictions):
            h, w = image.shape[:2]
            if kind == "frame":
                header = item[0]
                msg = Detections(image_seq=header.seq, image_stamp_ns=header.stamp_ns, width=w, height=h,
                                 boxes=self._boxes(pred, detector.classes, 0.0, 0.0), latency_ms=latency,
                                 detector=self.bus.instance, model=detector.name)
                self._pub.put(msg)
                self.counts["processed"] += 1
                self._latencies.append(latency)
                self._done_times.append(time.monotonic())
            else:
                job: _CropJob = item
                crop = job.request.crop
                scale = job.request.scale
                job.reply = Detections(image_seq=job.request.image_seq, image_stamp_ns=job.request.stamp_ns,
                                       width=max(1, round(w / scale)), height=max(1, round(h / scale)), latency_ms=latency, detector=self.bus.instance,
                                       model=detector.name, crop=crop,
                                       boxes=self._boxes(pred, detector.classes, crop.x_min, crop.y_min, scale))
                self.counts["crops"] += 1
                job.done.set()

    @staticmethod
    def _boxes(pred, classes: list[str], dx: float, dy: float, scale: float = 1.0) -> list[BoundingBox]:
        out = []
        for (x0, y0, x1, y1), score, label in zip(pred.boxes, pred.scores, pred.labels):
            out.append(BoundingBox(x_min=float(x0) / scale + dx, y_min=float(y0) / scale + dy,
                                   x_max=float(x1) / scale + dx, y_max=float(y1) / scale + dy, label=classes[int(label)],
                                   score=float(min(1.0, max(0.0, score)))))
        return out

    def stats_detail(self) -> dict[str, Any]:
        if not hasattr(self, "counts"):
            return {}
        lat = np.asarray(self._latencies) if self._latencies else np.zeros(0)
        times = list(self._done_times)
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        members = self.sharing.members
        return {
            **{k: int(v) for k, v in self.counts.items()},
            "members": len(members),
            "rank": members.index(self.bus.instance) if self.bus.instance in members else -1,
            "fps": round(fps, 2),
            "latency_p50_ms": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
            "latency_p99_ms": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
            "model": self.detector.name if self.detector else None,
            "device": str(self.detector.device) if self.detector else None,
            "model_error": self.model_error,
        }


if __name__ == "__main__":
    sys.exit(run_service(DetectorService))
