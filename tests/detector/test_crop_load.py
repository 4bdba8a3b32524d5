"""Crop requests under camera load: the shipped model in a real detector process, 640x480 frames
at 30 Hz (more than it can keep up with on one thread, so a frame is always pending), and paper
001's 300x300 crops requested meanwhile. Each reply must come within a bound made of the
inference times measured in the same run, not a wall time: the machine may be loaded."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from services.detector.data import VOCDataset
from services.detector.inference import DEFAULT_MODEL
from shared import topics
from shared.schemas import BoundingBox, DetectRequest, ImageHeader
from tests.detector.test_service import Watch, _env
from tests.helpers import wait_until

CAMERA_HZ = 30.0
CROPS = 12
CROP_SIDE = 300          # paper 001: a 300x300 crop around the fixation
# A crop waits for the inference in progress, then takes its own: two inferences. The third
# covers the request's trip through the bus and the thread hand-overs on a loaded machine.
REPLY_BOUND_INFERENCES = 3.0


@pytest.fixture(scope="module")
def camera_frames(tmp_path_factory):
    from shared.cli import main as trepang

    root = tmp_path_factory.mktemp("crop_load") / "sim"
    assert trepang(["sim", "dataset", "--out", str(root), "--images", "6", "--seed", "4243",
                    "--split", "0,0,1"]) == 0
    ds = VOCDataset(root, "all")
    frames = []
    for i in range(len(ds)):
        s = ds[i]
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        frames.append((s, jpeg.tobytes()))
    return frames


def crop_around(sample, index: int) -> tuple[BoundingBox, bytes]:
    """A 300x300 crop centred on one labelled organism (or the frame's centre), kept inside the frame."""
    h, w = sample.image.shape[:2]
    if len(sample.boxes):
        b = sample.boxes[index % len(sample.boxes)]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    else:
        cx, cy = w / 2, h / 2
    x0 = int(np.clip(cx - CROP_SIDE / 2, 0, w - CROP_SIDE))
    y0 = int(np.clip(cy - CROP_SIDE / 2, 0, h - CROP_SIDE))
    crop = sample.image[y0:y0 + CROP_SIDE, x0:x0 + CROP_SIDE]
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    return BoundingBox(x_min=x0, y_min=y0, x_max=x0 + CROP_SIDE, y_max=y0 + CROP_SIDE, label="crop"), jpeg.tobytes()


class Camera(threading.Thread):
    """Publishes the frames round and round at a fixed rate until stopped."""

    def __init__(self, pub, frames, hz):
        super().__init__(daemon=True)
        self.pub, self.frames, self.hz = pub, frames, hz
        self.stop = threading.Event()
        self.sent = 0

    def run(self):
        t0 = time.monotonic()
        while not self.stop.is_set():
            s, jpeg = self.frames[self.sent % len(self.frames)]
            h, w = s.image.shape[:2]
            self.pub.put_image(ImageHeader(width=w, height=h), jpeg)
            self.sent += 1
            self.stop.wait(max(0.0, t0 + self.sent / self.hz - time.monotonic()))


def test_crops_are_answered_after_at_most_the_inference_in_progress_while_frames_stream(spawn, make_bus, camera_frames):
    proc = spawn(["services.detector.service"], env=_env(DEFAULT_MODEL), name="detector_load")
    bus = make_bus("gaze_tasking")
    watch = Watch(bus)
    camera = Camera(bus.publisher(topics.CAMERA_FORWARD), camera_frames, CAMERA_HZ)
    wait_until(lambda: bus.alive("detector"), 60, message="the detector's health token")
    camera.start()
    try:
        wait_until(lambda: len(watch.detections) >= 5, 60, message="the detector keeping up with some frames")
        replies = []
        for i in range(CROPS):
            sample = camera_frames[i % len(camera_frames)][0]
            box, jpeg = crop_around(sample, i)
            seq = max(d.image_seq for d in watch.detections)
            start = time.monotonic()
            reply = bus.request(topics.DETECT_CROP, DetectRequest(image_seq=seq, crop=box), blob=jpeg, timeout_s=10)
            replies.append((time.monotonic() - start, reply))
            assert (reply.width, reply.height) == (CROP_SIDE, CROP_SIDE) and reply.crop == box
            time.sleep(0.1)
        processed_during = len(watch.detections)
        time.sleep(0.5)
    finally:
        camera.stop.set()
        camera.join(5)
    frame_ms = np.array([d.latency_ms for d in watch.detections])
    crop_ms = np.array([r.latency_ms for _, r in replies])
    reply_ms = np.array([t * 1000.0 for t, _ in replies])
    inference_ms = max(frame_ms.max(), crop_ms.max())
    # the camera outran the detector: frames were pending all along (the old worker served a crop
    # only when none was) and the newest won (drop-oldest)
    assert camera.sent / CAMERA_HZ > 1.0
    stats = wait_until(lambda: [s for s in watch.stats.values() if s.detail.get("crops", 0) >= CROPS], 10,
                       message="the crops in the detector's stats")[0]
    assert stats.detail["dropped_stale"] > 0
    assert stats.detail.get("bad_crops", 0) == 0
    assert processed_during > 5, "frames must keep being detected while crops are served"
    slow = [(round(r), round(inference_ms)) for r in reply_ms if r > REPLY_BOUND_INFERENCES * inference_ms]
    assert not slow, (f"crop replies over {REPLY_BOUND_INFERENCES} inferences (reply ms, inference ms): {slow}; "
                      f"replies {np.round(reply_ms)}, frame inference p50 {np.median(frame_ms):.0f} ms")
    assert proc.poll() is None
