"""Hand-made phase labels: one recording's entry in the labels file the export reads.

The export (:func:`services.recorder.export.load_labels`) takes per-episode ``start_s``, ``end_s``,
``approaching_s``, ``landing_s`` and ``success`` from a labels file, in seconds from the
recording's first message. ``trepang record label`` writes such an entry for a human
demonstration, where no scripted pilot or servo says its phase. The entry is checked against
the recording before anything is written, and the file is replaced atomically (a temporary file
renamed over it), so an export never reads half a file and a refused label leaves it as it was.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.recorder.export import load_labels
from services.recorder.timeline import Timeline
from shared.settings import write_atomic

LABELS_VERSION = 1
DEFAULT_NAME = "labels.json"
TOUCH_S = 0.05   # episodes sharing less than this (one ending at a capture, the next starting there) do not overlap


class LabelError(ValueError):
    """A label that does not fit the recording; the message says which time and why."""


@dataclass(frozen=True)
class PhaseLabel:
    """One episode's boundaries and phase onsets, seconds from the recording's first message."""

    start_s: float
    end_s: float
    approaching_s: float
    landing_s: float
    success: bool

    def entry(self, file: str) -> dict[str, Any]:
        """The labels file's row for this episode of recording ``file``."""
        return {"file": file, "start_s": round(self.start_s, 3), "end_s": round(self.end_s, 3),
                "approaching_s": round(self.approaching_s, 3), "landing_s": round(self.landing_s, 3),
                "success": self.success}


def default_path(recording: Path) -> Path:
    """``labels.json`` beside the recording (where ``trepang gaze demos`` writes its own)."""
    return recording.parent / DEFAULT_NAME


def make_label(timeline: Timeline, approaching_s: float, landing_s: float,
               start_s: float | None = None, end_s: float | None = None) -> PhaseLabel:
    """The label, checked against the recording. The episode runs from ``start_s`` (default the
    recording's start) to ``end_s`` (default the first capture after the landing onset, else the
    recording's end); it is a success when a capture event lies inside it."""
    for name, value in (("--approach", approaching_s), ("--landing", landing_s), ("--start", start_s),
                        ("--end", end_s)):
        if value is not None and not math.isfinite(value):
            raise LabelError(f"{name} must be a number of seconds, not {value}")
    start = 0.0 if start_s is None else start_s
    end = _default_end(timeline, landing_s) if end_s is None else end_s
    _check_order(timeline.duration_s, start, approaching_s, landing_s, end)
    captured = any(start <= timeline.seconds(t) <= end for t, _label in timeline.captures)
    return PhaseLabel(start, end, approaching_s, landing_s, captured)


def _default_end(timeline: Timeline, landing_s: float) -> float:
    after = [timeline.seconds(t) for t, _label in timeline.captures if timeline.seconds(t) > landing_s]
    return min(after) if after else timeline.duration_s


def _check_order(duration_s: float, start: float, approach: float, landing: float, end: float) -> None:
    """0 <= start <= approach < landing < end <= duration, with the rule broken in words."""
    if duration_s <= 0:
        raise LabelError("the recording holds no time span to label (no messages, or a single one)")
    for name, value in (("--start", start), ("--approach", approach), ("--landing", landing), ("--end", end)):
        if value < 0:
            raise LabelError(f"{name} {value:g} s is before the recording's start (0 s)")
        if value > duration_s:
            raise LabelError(f"{name} {value:g} s is beyond the recording's end ({duration_s:.3f} s)")
    if approach < start:
        raise LabelError(f"--approach {approach:g} s is before the episode's start (--start {start:g} s)")
    if landing <= approach:
        raise LabelError(f"--landing {landing:g} s must come after --approach {approach:g} s")
    if end <= landing:
        raise LabelError(f"the episode's end ({end:g} s) must come after --landing {landing:g} s")


def read_entries(path: Path) -> list[dict[str, Any]]:
    """The labels file's episodes as written (none when it does not exist); a file the export
    would refuse is refused here too (ExportError), rather than overwritten."""
    if not path.exists():
        return []
    try:
        load_labels(path)
    except (TypeError, ValueError) as exc:   # a version or an entry of the wrong type
        raise LabelError(f"{path} is not a labels file the export reads ({exc})") from exc
    return list(json.loads(path.read_text())["episodes"])


def entries_for(path: Path, file: str) -> list[dict[str, Any]]:
    """The entries a labels file holds for recording ``file``."""
    return [e for e in read_entries(path) if str(e.get("file", "*")) == file]


def write_label(path: Path, file: str, label: PhaseLabel) -> int:
    """Put the label into the labels file, replacing the entries of the same recording whose
    span overlaps it (other recordings and other episodes stay); returns how many it replaced."""
    kept, replaced = [], 0
    for entry in read_entries(path):
        if str(entry.get("file", "*")) == file and _overlaps(entry, label):
            replaced += 1
        else:
            kept.append(entry)
    kept.append(label.entry(file))
    kept.sort(key=lambda e: (str(e.get("file", "*")), float(e["start_s"])))
    write_atomic(path, json.dumps({"version": LABELS_VERSION, "episodes": kept}, indent=1) + "\n")
    return replaced


def _overlaps(entry: dict[str, Any], label: PhaseLabel) -> bool:
    shared_s = min(float(entry["end_s"]), label.end_s) - max(float(entry["start_s"]), label.start_s)
    return shared_s > TOUCH_S
