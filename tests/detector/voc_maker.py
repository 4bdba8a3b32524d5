"""Tiny PASCAL VOC folders for the detector's tests: drawn organisms on a textured seabed.

Sea cucumbers are elongated dark-brown ellipses with bumps, urchins dark
spiky discs, scallops pale fans with ribs. Sizes span the paper's small,
medium and large bins. Everything is deterministic in ``seed``.
"""

from __future__ import annotations

import random
from pathlib import Path

import cv2
import numpy as np

from services.detector.data import write_voc_xml


def _seabed(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    base = np.array([70, 105, 95], np.float32) + rng.normal(0, 8, 3)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h // 8, w // 8)).astype(np.float32), (0, 0), 1.5)
    noise = cv2.resize(noise, (w, h))[..., None] * 18
    fine = rng.normal(0, 6, (h, w, 1)).astype(np.float32)
    return np.clip(base + noise + fine, 0, 255).astype(np.uint8)


def _draw(img: np.ndarray, kind: str, cx: int, cy: int, size: int, rng: random.Random) -> tuple[int, int, int, int]:
    if kind == "sea_cucumber":
        a, b = size // 2, max(3, size // 5)
        angle = rng.uniform(-30, 30)
        cv2.ellipse(img, (cx, cy), (a, b), angle, 0, 360, (60, 40, 25), -1)
        for _ in range(6):
            t = rng.uniform(-0.8, 0.8)
            px = int(cx + t * a * np.cos(np.radians(angle)))
            py = int(cy + t * a * np.sin(np.radians(angle)))
            cv2.circle(img, (px, py), max(1, b // 3), (90, 60, 35), -1)
        rad = np.radians(angle)
        hw = abs(a * np.cos(rad)) + abs(b * np.sin(rad))
        hh = abs(a * np.sin(rad)) + abs(b * np.cos(rad))
        return int(cx - hw), int(cy - hh), int(cx + hw) + 1, int(cy + hh) + 1
    if kind == "sea_urchin":
        r = size // 2
        core = max(2, int(r * 0.6))
        for k in range(16):
            ang = 2 * np.pi * k / 16
            cv2.line(img, (cx, cy), (int(cx + r * np.cos(ang)), int(cy + r * np.sin(ang))), (30, 20, 45), 1)
        cv2.circle(img, (cx, cy), core, (40, 25, 60), -1)
        return cx - r, cy - r, cx + r + 1, cy + r + 1
    r = size // 2
    cv2.ellipse(img, (cx, cy), (r, int(r * 0.8)), 0, 180, 360, (225, 205, 170), -1)
    cv2.rectangle(img, (cx - r // 3, cy), (cx + r // 3, cy + max(1, r // 4)), (215, 195, 160), -1)
    for k in range(1, 6):
        ang = np.pi + np.pi * k / 6
        cv2.line(img, (cx, cy), (int(cx + r * np.cos(ang)), int(cy + 0.8 * r * np.sin(ang))), (170, 150, 120), 1)
    return cx - r, cy - int(r * 0.8), cx + r + 1, cy + max(1, r // 4) + 1


CLASSES = ("sea_cucumber", "sea_urchin", "scallop")


def make_voc(root: Path, n_images: int = 12, seed: int = 0, size: tuple[int, int] = (640, 480),
             splits: dict[str, float] | None = None, names: dict[str, str] | None = None,
             min_obj: int = 18, max_obj: int = 90, max_objects: int = 5) -> Path:
    """Write a VOC folder with ``n_images`` images; ``names`` renames classes in the XML
    (e.g. URPC's holothurian); ``splits`` fractions of train/val/test (default all in each)."""
    root = Path(root)
    rng = random.Random(seed)
    nrng = np.random.default_rng(seed)
    w, h = size
    ids = []
    for i in range(n_images):
        image_id = f"{seed:03d}_{i:05d}"
        img = _seabed(nrng, w, h)
        objects = []
        placed: list[tuple[int, int, int]] = []
        for _ in range(rng.randint(1, max_objects)):
            kind = rng.choice(CLASSES)
            top = min(max_obj, min(w, h) // 3)
            s = int(np.exp(rng.uniform(np.log(min(min_obj, top)), np.log(top))))
            for _try in range(20):
                cx, cy = rng.randint(s, w - s), rng.randint(s, h - s)
                if all((cx - px) ** 2 + (cy - py) ** 2 > ((s + ps) * 0.75) ** 2 for px, py, ps in placed):
                    break
            else:
                continue
            placed.append((cx, cy, s))
            x0, y0, x1, y1 = _draw(img, kind, cx, cy, s, rng)
            objects.append(((names or {}).get(kind, kind), max(0, x0), max(0, y0), min(w, x1), min(h, y1)))
        (root / "JPEGImages").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "JPEGImages" / f"{image_id}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        write_voc_xml(root / "Annotations" / f"{image_id}.xml", image_id, w, h, objects)
        ids.append(image_id)
    main = root / "ImageSets" / "Main"
    main.mkdir(parents=True, exist_ok=True)
    if splits is None:
        for split in ("train", "val", "test"):
            (main / f"{split}.txt").write_text("\n".join(ids) + "\n")
    else:
        start = 0
        for split, frac in splits.items():
            n = int(round(frac * len(ids)))
            (main / f"{split}.txt").write_text("\n".join(ids[start:start + n]) + "\n")
            start += n
    return root
