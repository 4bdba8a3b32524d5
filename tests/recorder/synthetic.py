"""A synthetic demonstration: well-formed camera, telemetry, pilot, gaze and capture messages.

For the recorder's tests and benchmark, and for trying ``trepang export`` without
a vehicle: a scripted operator repeats the paper-000 task (search, approach,
land, capture) every ``episode_s`` seconds. No bus here; :func:`run` calls the
``publish`` / ``publish_image`` callbacks it is given at the requested rates.

Script of one episode of length L: the first 30 % *searching* (yawing, the
organism not in view, gaze wandering), 30-70 % *approaching* (the organism in
view and detected, gaze on it, surge forward), the last 30 % *landing* (heave
down, depth increasing), then a capture event.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from shared import topics as t
from shared.jpeg import encode_jpeg
from shared.schemas import (BoundingBox, CaptureEvent, Command, Detections, GazeSample, ImageHeader, LinkState,
                            Telemetry)

SEARCH_END = 0.3
APPROACH_END = 0.7


@dataclass
class Rates:
    camera_hz: float = 30.0
    gaze_hz: float = 90.0
    telemetry_hz: float = 50.0
    pilot_hz: float = 25.0
    detections_hz: float = 10.0
    width: int = 640
    height: int = 480
    jpeg_quality: int = 80
    variants: int = 8          # distinct camera frames, cycled
    sensor_noise: float = 0.0  # per-frame noise (grey levels, std): makes frames as incompressible as real ones


def phase_at(t_s: float, episode_s: float) -> tuple[int, str, float]:
    """(episode number, phase name, fraction of the episode) at ``t_s`` seconds."""
    k = int(t_s // episode_s)
    f = (t_s - k * episode_s) / episode_s
    return k, ("searching" if f < SEARCH_END else "approaching" if f < APPROACH_END else "landing"), f


class Scene:
    """Pre-rendered JPEG frames of a sandy seabed with a sea cucumber at a moving position."""

    def __init__(self, rates: Rates, variants: int | None = None, seed: int = 0) -> None:
        variants = variants or rates.variants
        rng = np.random.default_rng(seed)
        h, w = rates.height, rates.width
        base = np.zeros((h, w, 3), np.uint8)
        base[:] = (60, 120, 110)
        noise = cv2.GaussianBlur(rng.integers(0, 60, (h, w), dtype=np.uint8), (0, 0), 3)
        base = cv2.add(base, cv2.merge([noise, noise, noise]))
        self.frames: list[bytes] = []
        self.boxes: list[tuple[float, float, float, float]] = []
        for i in range(variants):
            img = base.copy()
            cx, cy = int(w * (0.3 + 0.4 * i / variants)), int(h * (0.4 + 0.2 * math.sin(i)))
            ax, ay = w // 10, h // 16
            cv2.ellipse(img, (cx, cy), (ax, ay), 15.0 * i, 0, 360, (30, 40, 90), -1)
            cv2.putText(img, f"frame variant {i}", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
            if rates.sensor_noise > 0:
                noise = rng.normal(0, rates.sensor_noise, img.shape)
                img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
            self.frames.append(encode_jpeg(img, rates.jpeg_quality))
            self.boxes.append((cx - ax, cy - ay, cx + ax, cy + ay))


Publish = Callable[[t.Topic, object], None]
PublishImage = Callable[[t.Topic, ImageHeader, bytes], None]


def run(publish: Publish, publish_image: PublishImage, duration_s: float, episode_s: float = 3.0,
        rates: Rates | None = None, stop: threading.Event | None = None,
        extra: Callable[[float], None] | None = None) -> dict[str, int]:
    """Publish the scripted demonstration for ``duration_s`` seconds; returns counts per stream.

    One thread, one schedule: each stream has its next due time; the loop sleeps
    until the earliest. ``extra(t_s)`` is called at 10 Hz (tests inject garbage there).
    """
    rates = rates or Rates()
    stop = stop or threading.Event()
    scene = Scene(rates)
    hz = {"camera": rates.camera_hz, "gaze": rates.gaze_hz, "telemetry": rates.telemetry_hz,
          "pilot": rates.pilot_hz, "detections": rates.detections_hz, "extra": 10.0 if extra is not None else 0.0}
    periods = {name: 1.0 / rate for name, rate in hz.items() if rate > 0}
    start = time.monotonic()
    due = {name: start for name in periods}
    counts = {name: 0 for name in hz} | {"capture": 0}
    captured = -1
    frame_seq = 0
    while not stop.is_set():
        name = min(due, key=due.get)
        when = due[name]
        if when - start >= duration_s:
            break
        delay = when - time.monotonic()
        if delay > 0 and stop.wait(delay):
            break
        t_s = when - start
        k, phase, f = phase_at(t_s, episode_s)
        variant = (frame_seq // 4) % len(scene.frames)
        if k > captured and k > 0:
            # the previous episode ended with a capture
            publish(t.CAPTURE, CaptureEvent(label="sea_cucumber", object_id=k - 1, by="synthetic"))
            counts["capture"] += 1
            captured = k
        if name == "camera":
            header = ImageHeader(width=rates.width, height=rates.height, frame_id="camera_forward")
            publish_image(t.CAMERA_FORWARD, header, scene.frames[variant])
            frame_seq += 1
        elif name == "gaze":
            if phase == "searching":
                u, v = 0.5 + 0.3 * math.sin(7 * t_s), 0.5 + 0.2 * math.cos(5 * t_s)
            else:
                x0, y0, x1, y1 = scene.boxes[variant]
                u, v = (x0 + x1) / 2 / rates.width, (y0 + y1) / 2 / rates.height
            publish(t.GAZE_SAMPLE, GazeSample(u=u, v=v, valid=True, confidence=0.9))
        elif name == "telemetry":
            depth = 2.0 + (0.8 * (f - APPROACH_END) / (1 - APPROACH_END) if phase == "landing" else 0.0)
            publish(t.TELEMETRY, Telemetry(link=LinkState.up, armed=True, ardusub_mode="MANUAL", depth_m=depth,
                                           depth_source="pressure", heading_deg=(30 * t_s) % 360, battery_v=15.8))
        elif name == "pilot":
            if phase == "searching":
                cmd = Command(yaw=0.4)
            elif phase == "approaching":
                cmd = Command(surge=0.5, sway=0.05)
            else:
                cmd = Command(heave=-0.5, pump=f > 0.9)
            publish(t.CMD_PILOT, cmd)
        elif name == "detections":
            boxes = []
            if phase != "searching":
                x0, y0, x1, y1 = scene.boxes[variant]
                boxes = [BoundingBox(x_min=x0, y_min=y0, x_max=x1, y_max=y1, label="sea_cucumber", score=0.9)]
            publish(t.DETECTIONS, Detections(image_seq=frame_seq, image_stamp_ns=time.time_ns(), width=rates.width,
                                             height=rates.height, boxes=boxes))
        elif name == "extra":
            assert extra is not None
            extra(t_s)
        counts[name] += 1
        due[name] = when + periods[name]
    return counts
