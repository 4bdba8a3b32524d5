"""A contact sheet of the ``difficult`` criterion: organisms just either side of the line.

The simulator's export marks a box ``difficult`` (VOC: not trained on, ignored by ``map50``,
scored by ``map50_all``) when it is under 10 px on its shorter side, or when its rendered
contrast against the seabed without it is under ``min_contrast_levels`` grey levels (10 by
default; services/simulator/dataset.py, ``difficult_flags``). The criterion is fixed: chosen by
looking at crops (docs/detector.md), never tuned to a score. This sheet lets a reader judge it:

* row 1: difficult by size alone: 7-9 px on the shorter side, contrast above the line;
* row 2: easy, just above the size line (10-12 px);
* row 3: difficult by contrast alone: at least 11 px, contrast up to 3 levels under the line;
* row 4: easy, contrast up to 3 levels over the line, at least 10 px.

Each cell is the box with some context, enlarged with nearest-neighbour scaling (every cell
shows the frame's own pixels), the box drawn just outside itself (red: difficult, green: easy)
and labelled with its size in frame pixels and its contrast in grey levels. Sizes are the VOC
file's (whole pixels); the exporter judged the unrounded box, so a 10 px box in the file may
be difficult (it was 9.5-10 px) and is shown only on the easy side when it is easy.

Reads a VOC folder written by ``trepang sim dataset``: the XML boxes and flags, and the
per-box contrast from ``dataset.json`` (in the same order as the XML objects).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.detector.classes import DEFAULT_CLASSES
from services.detector.data import DatasetError, parse_voc_xml

MIN_EASY_SIDE_PX = 10        # the exporter's size line (services/simulator/dataset.py)
BAND_LEVELS = 3.0            # how far from the contrast line "just" reaches
SIZE_BELOW = (7, 9)          # shorter sides shown as "just under" the size line
SIZE_ABOVE = (10, 12)        # ... and as "just over" it
CELL_PX = 96
LABEL_PX = 28
TITLE_PX = 210
MAX_PER_IMAGE = 2            # examples from one frame per row, for variety


@dataclass(frozen=True)
class BoxExample:
    image_id: str
    box: tuple[float, float, float, float]     # 0-based end-exclusive frame pixels
    side_px: float                             # the shorter side
    contrast: float                            # grey levels (dataset.json)
    difficult: bool                            # the VOC file's flag
    label: str


@dataclass(frozen=True)
class SheetRow:
    title: str
    examples: list[BoxExample]


def load_examples(data: Path) -> tuple[list[BoxExample], float]:
    """Every box of a simulator VOC folder with its contrast and flag; and the contrast line."""
    data = Path(data)
    try:
        meta = json.loads((data / "dataset.json").read_text())
        records = meta["records"]
        line = float(meta.get("min_contrast_levels", 10.0))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{data}/dataset.json: not a simulator export with per-box contrast ({exc})") from exc
    classes = list(meta.get("classes") or DEFAULT_CLASSES)
    out = []
    for rec in records:
        ann = parse_voc_xml(data / "Annotations" / f"{rec['id']}.xml", classes)
        contrast = rec.get("contrast") or []
        if len(contrast) != len(ann.boxes):
            raise DatasetError(f"{rec['id']}: {len(ann.boxes)} boxes in the XML but {len(contrast)} contrast values")
        for box, label, hard, c in zip(ann.boxes, ann.labels, ann.difficult, contrast):
            side = float(min(box[2] - box[0], box[3] - box[1]))
            out.append(BoxExample(rec["id"], tuple(float(v) for v in box), side, float(c), bool(hard),
                                  classes[int(label)]))
    return out, line


def sheet_rows(examples: list[BoxExample], line: float, per_row: int = 8) -> list[SheetRow]:
    """The four rows (module docstring), each the ``per_row`` examples nearest its line."""
    lo, hi = line - BAND_LEVELS, line + BAND_LEVELS
    rows = [
        (f"difficult: {SIZE_BELOW[0]}-{SIZE_BELOW[1]} px side (contrast >= {line:g})",
         lambda e: e.difficult and SIZE_BELOW[0] <= e.side_px <= SIZE_BELOW[1] and e.contrast >= line,
         lambda e: MIN_EASY_SIDE_PX - e.side_px),
        (f"easy: {SIZE_ABOVE[0]}-{SIZE_ABOVE[1]} px side",
         lambda e: not e.difficult and SIZE_ABOVE[0] <= e.side_px <= SIZE_ABOVE[1],
         lambda e: e.side_px - MIN_EASY_SIDE_PX),
        (f"difficult: contrast {lo:g}-{line:g} (side >= {MIN_EASY_SIDE_PX + 1} px)",
         lambda e: e.difficult and lo <= e.contrast < line and e.side_px >= MIN_EASY_SIDE_PX + 1,
         lambda e: line - e.contrast),
        (f"easy: contrast {line:g}-{hi:g}",
         lambda e: not e.difficult and line <= e.contrast <= hi and e.side_px >= MIN_EASY_SIDE_PX,
         lambda e: e.contrast - line),
    ]
    out = []
    for title, keep, distance in rows:
        picked, per_image = [], {}
        for e in sorted(filter(keep, examples), key=lambda e: (distance(e), e.image_id, e.box)):
            if per_image.get(e.image_id, 0) < MAX_PER_IMAGE:
                picked.append(e)
                per_image[e.image_id] = per_image.get(e.image_id, 0) + 1
            if len(picked) == per_row:
                break
        out.append(SheetRow(title, picked))
    return out


def _cell(image: np.ndarray, e: BoxExample) -> np.ndarray:
    """The box and its surroundings (3x its larger side, at least 32 px), enlarged to CELL_PX."""
    x0, y0, x1, y1 = e.box
    h, w = image.shape[:2]
    half = max(16.0, 1.5 * max(x1 - x0, y1 - y0))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    wx0, wy0 = int(max(0, np.floor(cx - half))), int(max(0, np.floor(cy - half)))
    wx1, wy1 = int(min(w, np.ceil(cx + half))), int(min(h, np.ceil(cy + half)))
    scale = CELL_PX / max(wx1 - wx0, wy1 - wy0)
    crop = cv2.resize(image[wy0:wy1, wx0:wx1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    cell = np.zeros((CELL_PX, CELL_PX, 3), np.uint8)
    cell[:crop.shape[0], :crop.shape[1]] = crop[:CELL_PX, :CELL_PX]
    colour = (0, 0, 230) if e.difficult else (0, 200, 0)
    p0 = (int((x0 - wx0) * scale) - 2, int((y0 - wy0) * scale) - 2)
    p1 = (int((x1 - wx0) * scale) + 1, int((y1 - wy0) * scale) + 1)
    cv2.rectangle(cell, p0, p1, colour, 1)
    return cell


def _text(canvas: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.38, colour=(20, 20, 20)) -> None:
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def render_sheet(data: Path, rows: list[SheetRow], line: float) -> np.ndarray:
    """The sheet as a BGR image."""
    per_row = max([len(r.examples) for r in rows] + [1])
    header = 34
    gap = 4
    width = TITLE_PX + per_row * (CELL_PX + gap)
    height = header + len(rows) * (CELL_PX + LABEL_PX + gap)
    canvas = np.full((height, width, 3), 245, np.uint8)
    _text(canvas, f"difficult (red) / easy (green): under {MIN_EASY_SIDE_PX} px on the shorter side or contrast "
                  f"under {line:g} grey levels is difficult. Label: w x h px, contrast.", (6, 14))
    _text(canvas, f"{Path(data).name}: nearest-neighbour enlargement of the frame's pixels, box drawn just "
                  "outside itself", (6, 28), colour=(90, 90, 90))
    frames: dict[str, np.ndarray] = {}
    for r, row in enumerate(rows):
        top = header + r * (CELL_PX + LABEL_PX + gap)
        for k, part in enumerate(_wrap(row.title, 30)):
            _text(canvas, part, (6, top + 18 + 16 * k), 0.42)
        if not row.examples:
            _text(canvas, "(no box in this band in this set)", (TITLE_PX, top + 40))
        for c, e in enumerate(row.examples):
            if e.image_id not in frames:
                frames[e.image_id] = cv2.imread(str(Path(data) / "JPEGImages" / f"{e.image_id}.jpg"), cv2.IMREAD_COLOR)
            left = TITLE_PX + c * (CELL_PX + gap)
            canvas[top:top + CELL_PX, left:left + CELL_PX] = _cell(frames[e.image_id], e)
            bw, bh = e.box[2] - e.box[0], e.box[3] - e.box[1]
            _text(canvas, f"{bw:.0f}x{bh:.0f} px  c {e.contrast:.1f}", (left, top + CELL_PX + 11), 0.34)
            _text(canvas, e.label.replace("sea_", ""), (left, top + CELL_PX + 23), 0.32, (90, 90, 90))
    return canvas


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return lines + ([cur] if cur else [])


def write_sheet(data: Path, out: Path, per_row: int = 8, quality: int = 88) -> tuple[Path, list[SheetRow]]:
    """Pick the examples of a simulator VOC folder and write the sheet as a JPEG."""
    examples, line = load_examples(data)
    rows = sheet_rows(examples, line, per_row)
    image = render_sheet(data, rows, line)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), image, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"cannot write {out}")
    return out, rows
