"""The detector service on a real bus: real router, real processes, real JPEG frames."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest
import torch

from services.detector.data import VOCDataset
from services.detector.metrics import box_iou
from services.detector.sharing import FrameSharing
from shared import topics
from shared.bus import BusError
from shared.schemas import BoundingBox, DetectRequest, ImageHeader
from tests.helpers import wait_until


def test_frame_sharing_assigns_each_seq_to_exactly_one_member():
    a, b, c = FrameSharing("det-a"), FrameSharing("det-b"), FrameSharing("det-c")
    for s in (a, b, c):
        for other in ("det-a", "det-b", "det-c"):
            s.set_alive(other, True)
    owners = [[s.me for s in (a, b, c) if s.owns(seq)] for seq in range(30)]
    assert all(len(o) == 1 for o in owners)
    assert {o[0] for o in owners} == {"det-a", "det-b", "det-c"}
    # b dies: a and c split everything between them
    for s in (a, c):
        s.set_alive("det-b", False)
    assert all(a.owns(seq) != c.owns(seq) for seq in range(30))
    # a degraded instance (no usable model) is out of the share
    c.set_state("det-a", False)
    assert all(c.owns(seq) for seq in range(10))
    a.set_self_ready(False)
    assert not any(a.owns(seq) for seq in range(10))


def _env(model, **extra):
    env = {"TREPANG_DETECTOR_MODEL": str(model), "TREPANG_DETECTOR_THREADS": "1",
           "TREPANG_DETECTOR_SCORE_THRESHOLD": "0.3", "TREPANG_DETECTOR_RELOAD_CHECK_S": "0.3",
           "OMP_NUM_THREADS": "1"}
    env.update({k: str(v) for k, v in extra.items()})
    return env


class Watch:
    """Detections and detector stats as a test sees them on the bus."""

    def __init__(self, bus):
        self.detections, self.stats = [], {}
        self._lock = threading.Lock()
        bus.subscribe(topics.DETECTIONS, self._on_det)
        bus.subscribe(topics.STATS, self._on_stats, "detector", "*")

    def _on_det(self, msg):
        with self._lock:
            self.detections.append(msg)

    def _on_stats(self, msg):
        self.stats[msg.instance] = msg


def _frames(voc_root, n):
    ds = VOCDataset(voc_root, "test")
    out = []
    for i in range(n):
        s = ds[i % len(ds)]
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
        out.append((s, jpeg.tobytes()))
    return out


def _publish(pub, frames, hz, stamps=None):
    for i, (s, jpeg) in enumerate(frames):
        h, w = s.image.shape[:2]
        pub.put_image(ImageHeader(width=w, height=h, stamp_ns=1_000_000 + i if stamps is None else stamps[i]), jpeg)
        time.sleep(1.0 / hz)


def test_service_end_to_end_frames_crops_and_corrupt_jpeg(spawn, make_bus, tiny_model, tiny_voc):
    proc = spawn(["services.detector.service"], env=_env(tiny_model), name="detector")
    bus = make_bus("camera")
    watch = Watch(bus)
    pub = bus.publisher(topics.CAMERA_FORWARD)
    wait_until(lambda: bus.alive("detector"), 60, message="the detector's health token")
    frames = _frames(tiny_voc, 6)
    # garbage in place of the JPEG: dropped and counted, the service goes on
    pub.put_image(ImageHeader(width=160, height=128, stamp_ns=5), b"\xff\xd8 this is not a jpeg")
    time.sleep(0.3)
    _publish(pub, frames, hz=4)
    got = wait_until(lambda: len(watch.detections) >= 6 and watch.detections, 30,
                     message="detections of 6 frames")
    assert proc.poll() is None
    by_seq = {d.image_seq: d for d in got}
    assert 0 not in by_seq                         # the corrupt frame had seq 0
    assert set(by_seq) == set(range(1, 7))
    hits = 0
    for i, (s, _) in enumerate(frames):
        d = by_seq[i + 1]
        assert d.image_stamp_ns == 1_000_000 + i and (d.width, d.height) == (160, 128)
        assert d.latency_ms > 0 and d.detector.startswith("detector-") and d.model.startswith("centernet")
        boxes = np.array([[b.x_min, b.y_min, b.x_max, b.y_max] for b in d.boxes]).reshape(-1, 4)
        iou = box_iou(s.boxes, boxes)
        hits += int((iou.max(1) > 0.5).sum()) if boxes.size else 0
    assert hits >= 0.8 * sum(len(s.boxes) for s, _ in frames)
    stats = wait_until(lambda: [st for st in watch.stats.values() if st.detail.get("processed", 0) >= 6], 5,
                       message="detector stats")[0]
    assert stats.detail["bad_frames"] == 1
    assert sum(stats.dropped.values()) >= 1 and stats.state == "running"
    # crop request (paper 001): a crop around the first object; boxes come back in frame pixels
    s, _ = frames[0]
    x0, y0, x1, y1 = s.boxes[0]
    cx0, cy0 = int(max(0, x0 - 20)), int(max(0, y0 - 20))
    crop = s.image[cy0:int(min(128, y1 + 20)), cx0:int(min(160, x1 + 20))]
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    req = DetectRequest(image_seq=1, crop=BoundingBox(x_min=cx0, y_min=cy0, x_max=cx0 + crop.shape[1],
                                                       y_max=cy0 + crop.shape[0], label="crop"))
    reply = bus.request(topics.DETECT_CROP, req, blob=jpeg.tobytes(), timeout_s=10)
    assert reply.crop is not None and reply.crop.x_min == cx0 and reply.image_seq == 1
    assert (reply.width, reply.height) == (crop.shape[1], crop.shape[0])
    boxes = np.array([[b.x_min, b.y_min, b.x_max, b.y_max] for b in reply.boxes]).reshape(-1, 4)
    assert boxes.size and box_iou(s.boxes[:1], boxes).max() > 0.5
    # a crop may ask for weaker boxes than frames get (gaze tasking cross-checks them with the gaze)
    weak = bus.request(topics.DETECT_CROP, req.model_copy(update={"min_score": 0.0}), blob=jpeg.tobytes(),
                       timeout_s=10)
    assert len(weak.boxes) > len(reply.boxes) and min(b.score for b in weak.boxes) < min(b.score for b in reply.boxes)
    # the same crop enlarged twice (gaze tasking's far organisms): the boxes still in frame pixels
    big = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    ok, big_jpeg = cv2.imencode(".jpg", cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    enlarged = bus.request(topics.DETECT_CROP, req.model_copy(update={"scale": 2.0}), blob=big_jpeg.tobytes(),
                           timeout_s=10)
    assert (enlarged.width, enlarged.height) == (crop.shape[1], crop.shape[0])
    # (the tiny test model sees the enlarged object less well: no IoU test, but the boxes must lie
    # inside the crop in frame pixels, one of them on the object; unscaled they would lie outside)
    inside = [b for b in enlarged.boxes if b.x_min >= cx0 - 2 and b.y_min >= cy0 - 2
              and b.x_max <= cx0 + crop.shape[1] + 2 and b.y_max <= cy0 + crop.shape[0] + 2]
    assert enlarged.boxes and len(inside) == len(enlarged.boxes), enlarged.boxes
    assert any(x0 <= (b.x_min + b.x_max) / 2 <= x1 and y0 <= (b.y_min + b.y_max) / 2 <= y1 for b in inside)
    with pytest.raises(BusError, match="enlarged 2 times"):
        bus.request(topics.DETECT_CROP, req.model_copy(update={"scale": 2.0}), blob=jpeg.tobytes(), timeout_s=10)
    with pytest.raises(BusError, match="undecodable|bad crop"):
        bus.request(topics.DETECT_CROP, req, blob=b"garbage", timeout_s=10)
    # refused at once, with the reason: no JPEG, an empty box, a box outside the 160x128 frame, a
    # JPEG that is not the box's size
    bad = [(req, b"", "without the JPEG"),
           (_crop_request(1, 30, 20, 30, 60), jpeg.tobytes(), "empty crop box"),
           (_crop_request(1, -5, 0, crop.shape[1] - 5, crop.shape[0]), jpeg.tobytes(), "outside the frame"),
           (_crop_request(1, 170 - crop.shape[1], 0, 170, crop.shape[0]), jpeg.tobytes(), "outside the 160x128"),
           (_crop_request(1, 0, 0, crop.shape[1] + 9, crop.shape[0]), jpeg.tobytes(), "but its box is")]
    for bad_req, blob, reason in bad:
        with pytest.raises(BusError, match=reason):
            bus.request(topics.DETECT_CROP, bad_req, blob=blob, timeout_s=10)
    wait_until(lambda: any(st.detail.get("bad_crops") == 2 + len(bad) for st in watch.stats.values()), 10,
               message=f"{2 + len(bad)} bad crops counted")
    assert proc.poll() is None


def _crop_request(image_seq, x0, y0, x1, y1):
    return DetectRequest(image_seq=image_seq, crop=BoundingBox(x_min=x0, y_min=y0, x_max=x1, y_max=y1, label="crop"))


def test_wrong_classes_checkpoint_is_a_clear_error_and_the_service_keeps_running(
        spawn, make_bus, tiny_model, tiny_voc, tmp_path):
    wrong = tmp_path / "model.pt"
    ckpt = torch.load(tiny_model, weights_only=True)
    ckpt["classes"] = ckpt["model"]["classes"] = ["starfish", "sea_urchin", "scallop"]
    torch.save(ckpt, wrong)
    proc = spawn(["services.detector.service"], env=_env(wrong), name="detector_wrong")
    bus = make_bus("camera")
    watch = Watch(bus)
    pub = bus.publisher(topics.CAMERA_FORWARD)
    st = wait_until(lambda: [s for s in watch.stats.values() if s.state == "degraded"], 60,
                    message="a degraded detector")[0]
    assert "starfish" in st.detail["model_error"] and "expected" in st.detail["model_error"]
    req = DetectRequest(crop=BoundingBox(x_min=0, y_min=0, x_max=160, y_max=128, label="crop"))
    with pytest.raises(BusError, match="no usable model"):
        bus.request(topics.DETECT_CROP, req, blob=_frames(tiny_voc, 1)[0][1], timeout_s=10)
    _publish(pub, _frames(tiny_voc, 2), hz=5)
    time.sleep(0.5)
    assert not watch.detections and proc.poll() is None
    # a good checkpoint in its place is picked up without a restart
    wrong.write_bytes(tiny_model.read_bytes())
    wait_until(lambda: any(s.state == "running" and s.detail.get("model") for s in watch.stats.values()), 30,
               message="the detector to load the fixed checkpoint")
    _publish(pub, _frames(tiny_voc, 2), hz=5)
    wait_until(lambda: watch.detections, 15, message="detections after the reload")


@pytest.mark.parametrize("processes", [2, 4])
def test_processes_share_the_stream_no_frame_twice_none_lost(spawn, make_bus, tiny_model, tiny_voc, processes):
    """2 and 4 identical detectors on one camera stream (1 is the end-to-end test above)."""
    for n in range(processes):
        spawn(["services.detector.service"], env=_env(tiny_model), name=f"detector_{n}")
    bus = make_bus("camera")
    watch = Watch(bus)
    pub = bus.publisher(topics.CAMERA_FORWARD)
    wait_until(lambda: len(watch.stats) == processes
               and all(s.detail.get("members") == processes for s in watch.stats.values()),
               90, message=f"{processes} detectors that see each other")
    count = 5 * processes
    frames = _frames(tiny_voc, count)
    _publish(pub, frames, hz=6)
    try:
        wait_until(lambda: len(watch.detections) >= count, 30, message=f"{count} detections")
    except AssertionError as exc:
        seen = sorted(d.image_seq for d in watch.detections)
        detail = {i: {k: s.detail.get(k) for k in ("received", "processed", "not_mine", "dropped_stale", "members")}
                  for i, s in watch.stats.items()}
        raise AssertionError(f"{exc}; detections of seqs {seen}; detector stats {detail}") from None
    time.sleep(0.5)
    seqs = [d.image_seq for d in watch.detections]
    assert sorted(seqs) == list(range(count)), "a frame was processed twice or not at all"
    by_instance = {}
    for d in watch.detections:
        by_instance.setdefault(d.detector, set()).add(d.image_seq)
    assert len(by_instance) == processes
    assert all(len(v) == 5 for v in by_instance.values())     # seq modulo n of the sorted members
