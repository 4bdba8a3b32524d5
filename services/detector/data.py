"""PASCAL VOC data: the URPC dataset's format and the simulator's export.

A VOC folder holds ``JPEGImages/<id>.jpg``, ``Annotations/<id>.xml`` and
``ImageSets/Main/{train,val,test}.txt``. Box corners in VOC files are 1-based
and inclusive (``xmin=1`` is the first pixel column); we convert them to the
0-based, end-exclusive pixel boxes used everywhere in Trepang
(``x_min = xmin - 1``, ``x_max = xmax``), so a box's area is
``(xmax - xmin + 1) * (ymax - ymin + 1)`` pixels as in the VOC devkit.

Annotation names go through :func:`services.detector.classes.map_name`, so a real
URPC folder (``holothurian``, ``echinus`` ...) and the simulator's export read
the same way. Objects of classes we do not detect are skipped and counted in
:attr:`VOCDataset.skipped`.

Augmentation (training only), all with numpy/OpenCV:

* brightness, contrast and gamma jitter (paper 000: "randomly shifting the
  brightness, contrast and gamma online for each image");
* random crop and resize (paper 001: "randomly cropping or resizing the images"):
  a crop of 55-100 % of each side, resized back to the frame's size, so objects
  appear larger; boxes whose centre leaves the crop are dropped, the rest clipped;
* horizontal flip (vertical flip optional: the forward camera has a seabed below).
"""

from __future__ import annotations

import collections
import random
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from services.detector.classes import DEFAULT_CLASSES, map_name


class DatasetError(ValueError):
    """A VOC folder or annotation that cannot be read, with the file named."""


@dataclass
class Annotation:
    image_id: str
    width: int
    height: int
    boxes: np.ndarray            # float32 [N, 4], x_min y_min x_max y_max, 0-based end-exclusive
    labels: np.ndarray           # int64 [N], index into the class list
    difficult: np.ndarray        # bool [N]
    # int64 [N]: the organism's identity where the annotation has one (the simulator writes
    # <object_id>; the same organism keeps it from frame to frame of a sequence), else -1
    object_ids: np.ndarray | None = None


def parse_voc_xml(path: Path, classes: tuple[str, ...] | list[str],
                  skipped: collections.Counter | None = None) -> Annotation:
    """One VOC annotation file. Raises :class:`DatasetError` naming the file on bad XML."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DatasetError(f"{path}: cannot parse VOC annotation: {exc}") from exc
    image_id = Path(root.findtext("filename") or path.stem).stem
    size = root.find("size")
    try:
        width = int(float(size.findtext("width"))) if size is not None else 0
        height = int(float(size.findtext("height"))) if size is not None else 0
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: bad <size>: {exc}") from exc
    boxes, labels, difficult, object_ids = [], [], [], []
    for obj in root.iter("object"):
        name = obj.findtext("name") or ""
        label = map_name(name, classes)
        if label is None:
            if skipped is not None:
                skipped[name.strip().lower()] += 1
            continue
        bnd = obj.find("bndbox")
        try:
            xmin, ymin, xmax, ymax = (float(bnd.findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax"))
        except (AttributeError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: object {name!r} has a bad <bndbox>: {exc}") from exc
        if not all(np.isfinite([xmin, ymin, xmax, ymax])) or xmax < xmin or ymax < ymin:
            raise DatasetError(f"{path}: object {name!r} has an empty or reversed box "
                               f"({xmin}, {ymin}, {xmax}, {ymax})")
        boxes.append([xmin - 1.0, ymin - 1.0, xmax, ymax])
        labels.append(list(classes).index(label))
        difficult.append((obj.findtext("difficult") or "0").strip() == "1")
        try:
            object_ids.append(int(obj.findtext("object_id") or -1))
        except ValueError:
            object_ids.append(-1)      # an identity we cannot read is no identity, not an error
    return Annotation(image_id, width, height,
                      np.asarray(boxes, np.float32).reshape(-1, 4),
                      np.asarray(labels, np.int64), np.asarray(difficult, bool), np.asarray(object_ids, np.int64))


def write_voc_xml(path: Path, image_id: str, width: int, height: int,
                  objects: list[tuple[str, float, float, float, float]]) -> None:
    """Write one VOC annotation; ``objects`` are (name, x_min, y_min, x_max, y_max) in
    Trepang's 0-based end-exclusive pixels (written back 1-based inclusive)."""
    root = ET.Element("annotation")
    ET.SubElement(root, "folder").text = "JPEGImages"
    ET.SubElement(root, "filename").text = f"{image_id}.jpg"
    size = ET.SubElement(root, "size")
    for tag, value in (("width", width), ("height", height), ("depth", 3)):
        ET.SubElement(size, tag).text = str(value)
    for name, x0, y0, x1, y1 in objects:
        obj = ET.SubElement(root, "object")
        ET.SubElement(obj, "name").text = name
        ET.SubElement(obj, "difficult").text = "0"
        bnd = ET.SubElement(obj, "bndbox")
        for tag, value in (("xmin", x0 + 1), ("ymin", y0 + 1), ("xmax", x1), ("ymax", y1)):
            ET.SubElement(bnd, tag).text = str(int(round(value)))
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path)


def split_ids(root: Path, split: str) -> list[str]:
    """Image ids of ``ImageSets/Main/<split>.txt`` (every annotation if split is 'all')."""
    root = Path(root)
    if split == "all":
        return sorted(p.stem for p in (root / "Annotations").glob("*.xml"))
    path = root / "ImageSets" / "Main" / f"{split}.txt"
    if not path.exists():
        raise DatasetError(f"{root} has no split {split!r} ({path} is missing); "
                           "expected a PASCAL VOC folder (JPEGImages/, Annotations/, ImageSets/Main/)")
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]


def load_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: cannot read the image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def decode_jpeg_rgb(data: bytes) -> np.ndarray:
    """Decode JPEG/PNG bytes to RGB; :class:`ValueError` if they are not an image."""
    if not data:
        raise ValueError("empty image payload")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"undecodable image payload ({len(data)} bytes)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclass
class AugmentConfig:
    brightness: float = 0.25     # additive shift, fraction of full scale
    contrast: float = 0.3        # multiplicative factor range 1 +- contrast
    gamma: float = 0.3           # gamma in [1 - g, 1 + g]
    crop_prob: float = 0.5
    crop_min: float = 0.55       # smallest crop side as a fraction of the frame side
    hflip: bool = True
    vflip: bool = False


def photometric(image: np.ndarray, cfg: AugmentConfig, rng: random.Random) -> np.ndarray:
    """Brightness, contrast and gamma jitter (paper 000)."""
    x = image.astype(np.float32) / 255.0
    gamma = rng.uniform(1.0 - cfg.gamma, 1.0 + cfg.gamma)
    x = np.power(x, gamma)
    contrast = rng.uniform(1.0 - cfg.contrast, 1.0 + cfg.contrast)
    mean = x.mean()
    x = (x - mean) * contrast + mean + rng.uniform(-cfg.brightness, cfg.brightness)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def random_crop_resize(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray, cfg: AugmentConfig,
                       rng: random.Random) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop a random window and resize it back to the frame size (paper 001)."""
    h, w = image.shape[:2]
    cw = int(w * rng.uniform(cfg.crop_min, 1.0))
    ch = int(h * rng.uniform(cfg.crop_min, 1.0))
    x0, y0 = rng.randint(0, w - cw), rng.randint(0, h - ch)
    crop = cv2.resize(image[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    if len(boxes) == 0:
        return crop, boxes, labels
    centers = (boxes[:, :2] + boxes[:, 2:]) / 2
    keep = (centers[:, 0] >= x0) & (centers[:, 0] < x0 + cw) & (centers[:, 1] >= y0) & (centers[:, 1] < y0 + ch)
    b = boxes[keep].copy()
    b[:, [0, 2]] = np.clip(b[:, [0, 2]] - x0, 0, cw) * (w / cw)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]] - y0, 0, ch) * (h / ch)
    ok = (b[:, 2] - b[:, 0] >= 2) & (b[:, 3] - b[:, 1] >= 2)
    return crop, b[ok], labels[keep][ok]


def augment(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray, cfg: AugmentConfig,
            rng: random.Random, colour: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop-resize, flips and (unless ``colour`` is False: the caller jitters the
    smaller, network-sized image itself) the photometric jitter."""
    if rng.random() < cfg.crop_prob:
        image, boxes, labels = random_crop_resize(image, boxes, labels, cfg, rng)
    h, w = image.shape[:2]
    boxes = boxes.copy()
    if cfg.hflip and rng.random() < 0.5:
        image = image[:, ::-1]
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    if cfg.vflip and rng.random() < 0.5:
        image = image[::-1]
        boxes[:, [1, 3]] = h - boxes[:, [3, 1]]
    image = np.ascontiguousarray(image)
    if colour:
        image = photometric(image, cfg, rng)
    return image, boxes, labels


@dataclass
class Sample:
    image: np.ndarray            # RGB uint8 HxWx3
    boxes: np.ndarray
    labels: np.ndarray
    difficult: np.ndarray
    image_id: str = ""


@dataclass
class VOCDataset:
    """Images and boxes of one split of a VOC folder. Annotations are parsed once
    (at construction, so a bad file fails fast and by name); images are read lazily."""

    root: Path
    split: str = "train"
    classes: tuple[str, ...] = DEFAULT_CLASSES
    augment_cfg: AugmentConfig | None = None
    seed: int = 0
    skipped: collections.Counter = field(default_factory=collections.Counter)
    colour_jitter: bool = True     # False: the training pipeline jitters after downscaling
    # With augmentation: train on the difficult boxes too (as positives) instead of leaving them out.
    # Left out they are not ignored but background for a heatmap model, which then learns to stay
    # silent on small and faint organisms: what `map50_all` scores.
    train_difficult: bool = False

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.classes = tuple(self.classes)
        self.ids = split_ids(self.root, self.split)
        if not self.ids:
            raise DatasetError(f"{self.root}: split {self.split!r} is empty")
        self.annotations = []
        for image_id in self.ids:
            path = self.root / "Annotations" / f"{image_id}.xml"
            if not path.exists():
                raise DatasetError(f"{path} is missing (listed in split {self.split!r})")
            ann = parse_voc_xml(path, self.classes, self.skipped)
            ann.image_id = image_id
            self.annotations.append(ann)
        self._rng = random.Random(self.seed)

    def __len__(self) -> int:
        return len(self.ids)

    def image_path(self, index: int) -> Path:
        base = self.root / "JPEGImages" / self.ids[index]
        for ext in (".jpg", ".jpeg", ".png", ".JPG"):
            if base.with_suffix(ext).exists():
                return base.with_suffix(ext)
        raise DatasetError(f"{base}.jpg is missing")

    def __getitem__(self, index: int) -> Sample:
        ann = self.annotations[index]
        image = load_rgb(self.image_path(index))
        boxes, labels, difficult = ann.boxes, ann.labels, ann.difficult
        if self.augment_cfg is not None:
            # Difficult objects are not trained on (VOC convention) unless train_difficult; dropping
            # them first keeps the augmentation's box bookkeeping simple.
            keep = np.ones(len(difficult), bool) if self.train_difficult else ~difficult
            image, boxes, labels = augment(image, boxes[keep], labels[keep], self.augment_cfg, self._rng,
                                           self.colour_jitter)
            difficult = np.zeros(len(boxes), bool)
        return Sample(image, boxes.astype(np.float32), labels.astype(np.int64), difficult, ann.image_id)

    def reseed(self, seed: int) -> None:
        """Seed the augmentation stream (per epoch and per DataLoader worker)."""
        self._rng = random.Random(seed)

    def class_counts(self) -> dict[str, int]:
        counts = collections.Counter()
        for ann in self.annotations:
            for label in ann.labels:
                counts[self.classes[int(label)]] += 1
        return {name: counts.get(name, 0) for name in self.classes}
