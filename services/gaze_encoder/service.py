"""Gaze encoder service: camera frames in, paper 000's state encoding out.

Run alone: ``python -m services.gaze_encoder.service`` (or ``trepang run gaze_encoder``).

* Input policy: **latest frame wins**. The Zenoh callback files the frame into a one-slot
  mailbox; the worker thread takes the newest. A frame replaced before the worker got to it
  is counted (``dropped_stale``): a slow model never builds a queue. The depth is the latest
  ``vehicle/telemetry`` (stale after the input's timeout, 1 s).
* Outputs, one each per processed frame, with the frame's ``seq`` and stamp:
  ``gaze/features`` (:class:`~shared.schemas.GazeFeatures`: the bottleneck, the depth in
  metres and normalised to [-1, 1] over ``depth_min_m`` .. ``depth_max_m``; without fresh
  depth ``depth_valid`` is false and the depth 0 / -1) and ``gaze/predicted_map``
  (:class:`~shared.schemas.GazeMap`: the model's 64 x 64 map, values rounded to 6 decimals,
  and its peak — the model's predicted gaze point; ``samples`` and ``accepted_windows`` are 0).
* Bad input never stops it: an undecodable JPEG is dropped and counted (``bad_frames`` and
  the camera key's drop count); a checkpoint that is missing or unreadable is a logged
  error, the service stays up in state ``degraded`` and retries when the file appears or
  changes; a bad replacement for a working model keeps the working one.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from shared import topics
from shared.jpeg import decode_image
from shared.checkpoints import FileWatch
from shared.runtime import Service, run_service
from shared.schemas import GazeFeatures, GazeMap, ImageHeader
from shared.settings import ServiceSettings

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"


class GazeEncoderSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "gaze_encoder"

    model: Path = Field(DEFAULT_MODEL, description="gaze-model checkpoint (`trepang encoder train`, "
                        "`trepang encoder ship`); the service waits for the file when it is missing")
    device: str = Field("auto", description="auto (CUDA when present, else CPU), cpu, cuda, cuda:1 ...")
    threads: int = Field(1, ge=0, description="torch CPU threads (0: torch's default); 1 shares 2 cores "
                         "with the stack best, as for the detector")
    depth_min_m: float = Field(0.0, description="depth mapped to -1 (the surface)")
    depth_max_m: float = Field(10.0, description="depth mapped to +1; deeper is clipped. Set it to the deepest "
                               "depth of the demonstrations the policy learned from")
    publish_map: bool = Field(True, description="publish the predicted gaze map on gaze/predicted_map")
    reload_check_s: float = Field(2.0, gt=0.0, description="how often to check the checkpoint file for changes")


class GazeEncoderService(Service):
    """Paper 000's gaze encoder: camera frames -> bottleneck + depth, predicted gaze map."""

    Settings = GazeEncoderSettings
    description = "gaze encoder (paper 000): camera frames -> 512-d features + depth, predicted gaze map"

    def start(self) -> None:
        import torch

        s: GazeEncoderSettings = self.settings
        if s.depth_max_m <= s.depth_min_m:
            raise ValueError(f"depth_max_m ({s.depth_max_m}) must be above depth_min_m ({s.depth_min_m})")
        if s.threads:
            torch.set_num_threads(s.threads)
        self.encoder = None
        self.model_error = ""
        self._model_file = FileWatch(self.settings.model)
        self.counts: collections.Counter = collections.Counter()
        self._latencies: collections.deque[float] = collections.deque(maxlen=200)
        self._done: collections.deque[float] = collections.deque(maxlen=200)
        self._cond = threading.Condition()
        self._pending: tuple[ImageHeader, bytes] | None = None
        self._load_model(initial=True)
        self._camera_key = self.bus.key(topics.CAMERA_FORWARD)
        self._features = self.bus.publisher(topics.GAZE_FEATURES)
        self._maps = self.bus.publisher(topics.GAZE_PREDICTED_MAP)
        self._telemetry = self.bus.input(topics.TELEMETRY)
        self.bus.subscribe(topics.CAMERA_FORWARD, self._on_frame)

    # ------------------------------------------------------------------ model
    def _load_model(self, initial: bool = False) -> None:
        from services.gaze_encoder.checkpoint import CheckpointError
        from services.gaze_encoder.inference import GazeEncoder

        path = Path(self.settings.model)
        self._model_file.mark()
        try:
            encoder = GazeEncoder(path, self.settings.device)
        except (CheckpointError, OSError, ValueError, RuntimeError) as exc:
            self.model_error = str(exc)
            if self.encoder is None:
                self.state = "degraded"
                self.log.error("no usable gaze model, publishing nothing until %s is fixed: %s", path, exc)
            else:
                self.log.error("new checkpoint rejected, keeping %s: %s", self.encoder.name, exc)
            return
        self.encoder, self.model_error, self.state = encoder, "", "running"
        self.log.info("%s gaze model %s on %s", "loaded" if initial else "reloaded", encoder.name, encoder.device)

    def _check_reload(self) -> None:
        if self._model_file.changed():
            self._load_model()

    # ------------------------------------------------------------------ input (Zenoh thread: keep short)
    def _on_frame(self, header: ImageHeader, data: bytes) -> None:
        self.counts["received"] += 1
        with self._cond:
            if self._pending is not None:
                self.counts["dropped_stale"] += 1
            self._pending = (header, data)
            self._cond.notify()

    # ------------------------------------------------------------------ worker
    def run(self, stop: threading.Event) -> None:
        next_reload = time.monotonic() + self.settings.reload_check_s
        while not stop.is_set():
            with self._cond:
                if self._pending is None:
                    self._cond.wait(0.1)
                frame, self._pending = self._pending, None
            if frame is not None:
                try:
                    self._process(*frame)
                except Exception:  # a model bug must not end the service
                    self.counts["errors"] += 1
                    self.log.exception("encoding failed")
            if time.monotonic() >= next_reload:
                self._check_reload()
                next_reload = time.monotonic() + self.settings.reload_check_s

    def _process(self, header: ImageHeader, data: bytes) -> None:
        from services.gaze_encoder.inference import normalise_depth

        encoder = self.encoder
        if encoder is None:
            self.counts["no_model"] += 1
            return
        start = time.perf_counter()
        try:
            image = decode_image(data, "rgb")
        except ValueError as exc:
            self.counts["bad_frames"] += 1
            self.bus.count_drop(self._camera_key, f"frame seq {header.seq}: {exc}")
            return
        enc = encoder.encode(image)
        s: GazeEncoderSettings = self.settings
        telemetry = self._telemetry.fresh()
        depth = telemetry.depth_m if telemetry is not None else None
        if depth is None:
            self.counts["no_depth"] += 1
        self._features.put(GazeFeatures(
            stamp_ns=header.stamp_ns, image_seq=header.seq, frame_stamp_ns=header.stamp_ns,
            features=enc.features.astype(float).tolist(), depth_m=float(depth or 0.0),
            depth_norm=normalise_depth(depth if depth is not None else s.depth_min_m, s.depth_min_m, s.depth_max_m),
            depth_valid=depth is not None, model=encoder.name))
        if s.publish_map:
            self._maps.put(GazeMap(
                stamp_ns=header.stamp_ns, image_seq=header.seq, frame_stamp_ns=header.stamp_ns,
                size=enc.gaze_map.shape[0], values=np.round(enc.gaze_map.reshape(-1).astype(float), 6).tolist(),
                peak_u=enc.point[0], peak_v=enc.point[1]))
        self.counts["processed"] += 1
        self._latencies.append((time.perf_counter() - start) * 1000.0)
        self._done.append(time.monotonic())

    def stats_detail(self) -> dict[str, Any]:
        if not hasattr(self, "counts"):
            return {}
        lat = np.asarray(self._latencies) if self._latencies else np.zeros(0)
        done = list(self._done)
        fps = (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 and done[-1] > done[0] else 0.0
        return {
            **{k: int(v) for k, v in self.counts.items()},
            "fps": round(fps, 2),
            "latency_p50_ms": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
            "latency_p99_ms": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
            "model": self.encoder.name if self.encoder else None,
            "model_error": self.model_error,
        }


if __name__ == "__main__":
    sys.exit(run_service(GazeEncoderService))
