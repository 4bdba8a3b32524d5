"""What happens when in one recording, for labelling its phases by hand (``trepang record label``).

A human demonstration has no scripted pilot or servo that says its phase: whoever labels it reads
this timeline to see where the approach and the landing begin. Times are counted from the
recording's first message on the recorder's arrival clock (MCAP ``log_time``), the clock of the
labels file the export reads (:func:`services.recorder.export.load_labels`).

What it lists: the capture events; the runs of pilot heave down (``cmd/pilot`` heave below the
export's descent threshold, gaps under a second joined, as the export's landing heuristic sees
them); the runs of ``gaze/target`` (the box being approached) by their reason; the runs of
detections with a box; the fuzzy servo's phase changes; and the number of gaze fixations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from services.recorder import codec
from services.recorder.export import DESCENT_GAP_S, DESCENT_HEAVE
from services.recorder.reader import RecordingReadError, iter_messages, order_parts, recording_metadata
from shared.schemas import CaptureEvent, Command, Detections, SelectedTarget, ServoState

RUN_GAP_NS = int(DESCENT_GAP_S * 1e9)   # messages closer than this belong to one run


@dataclass
class Timeline:
    """One recording's events, times in ns on the recorder's clock."""

    name: str                                   # the recording's name in a labels file (its first part)
    paths: list[Path]
    start_ns: int = 0
    end_ns: int = 0
    messages: int = 0
    undecodable: int = 0
    captures: list[tuple[int, str]] = field(default_factory=list)              # time, label
    heave_down_t: list[int] = field(default_factory=list)
    target_t: dict[str, list[int]] = field(default_factory=dict)              # reason -> times
    detection_t: list[int] = field(default_factory=list)
    servo_changes: list[tuple[int, str]] = field(default_factory=list)         # time, new phase
    fixations: int = 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def seconds(self, t_ns: int) -> float:
        """A time as the labels file counts it: seconds from the recording's first message."""
        return (t_ns - self.start_ns) / 1e9


def runs(times: list[int], gap_ns: int = RUN_GAP_NS) -> list[tuple[int, int]]:
    """Sorted times joined into (first, last) runs wherever consecutive ones are under ``gap_ns`` apart."""
    found: list[tuple[int, int]] = []
    for t in times:
        if found and t - found[-1][1] < gap_ns:
            found[-1] = (found[-1][0], t)
        else:
            found.append((t, t))
    return found


def one_recording(paths: Iterable[Path | str]) -> list[Path]:
    """The files in part order; refused when they are parts of different recordings."""
    ordered = order_parts(paths)
    ids = {recording_metadata(p).get("recording_id") or str(p) for p in ordered}
    if len(ordered) > 1 and len(ids) > 1:
        raise RecordingReadError("these files are not parts of one recording: label one recording at a time")
    return ordered


def read_timeline(paths: Iterable[Path | str]) -> Timeline:
    """One pass over a recording's parts, with the recorder's reader."""
    ordered = one_recording(paths)
    timeline = Timeline(name=ordered[0].name, paths=ordered)
    vehicle = recording_metadata(ordered[0]).get("vehicle") or ""
    first = None
    for message in iter_messages(ordered):
        first = message.log_time if first is None else first
        timeline.end_ns = message.log_time
        timeline.messages += 1
        parts = message.key.split("/")
        if message.kind == codec.KIND_RAW or len(parts) < 4:
            continue
        vehicle = vehicle or parts[1]
        if parts[1] == vehicle:
            _note(timeline, "/".join(parts[2:4]), message.log_time, message.data)
    timeline.start_ns = first or 0
    return timeline


def _note(timeline: Timeline, stream: str, t: int, data: bytes) -> None:
    """One message's part of the timeline (an undecodable one is counted, not fatal)."""
    try:
        if stream == "cmd/pilot" and Command.model_validate_json(data).heave < DESCENT_HEAVE:
            timeline.heave_down_t.append(t)
        elif stream == "capture/event":
            timeline.captures.append((t, CaptureEvent.model_validate_json(data).label))
        elif stream == "gaze/target":
            reason = SelectedTarget.model_validate_json(data).reason or "target"
            timeline.target_t.setdefault(reason, []).append(t)
        elif stream == "detector/detections" and Detections.model_validate_json(data).boxes:
            timeline.detection_t.append(t)
        elif stream == "servo/state":
            phase = ServoState.model_validate_json(data).phase
            if not timeline.servo_changes or timeline.servo_changes[-1][1] != phase:
                timeline.servo_changes.append((t, phase))
        elif stream == "gaze/fixation":
            timeline.fixations += b'"phase":"onset"' not in data   # onsets announce the same fixations
    except ValueError:
        timeline.undecodable += 1


def events(timeline: Timeline) -> list[tuple[float, str]]:
    """Every event as (seconds from the start, what), in time order."""
    found = [(timeline.seconds(t), f"capture/event: {label} captured") for t, label in timeline.captures]
    found += [(timeline.seconds(t), f"servo/state: {phase}") for t, phase in timeline.servo_changes]
    found += _run_events(timeline, timeline.heave_down_t, f"cmd/pilot: heave down (below {DESCENT_HEAVE:g})")
    found += _run_events(timeline, timeline.detection_t, "detector/detections: a box")
    for reason, times in timeline.target_t.items():
        found += _run_events(timeline, times, f"gaze/target: {reason}")
    return sorted(found)


def _run_events(timeline: Timeline, times: list[int], what: str) -> list[tuple[float, str]]:
    return [(timeline.seconds(a), f"{what} until {timeline.seconds(b):.3f} s") for a, b in runs(times)]


def format_timeline(timeline: Timeline) -> str:
    """The timeline as ``trepang record label`` prints it."""
    files = ", ".join(p.name for p in timeline.paths)
    lines = [f"recording: {timeline.name}" + (f" (parts {files})" if len(timeline.paths) > 1 else ""),
             f"duration:  {timeline.duration_s:.3f} s, {timeline.messages} messages, "
             f"{timeline.fixations} gaze fixations"
             + (f", {timeline.undecodable} undecodable" if timeline.undecodable else ""),
             "times in seconds from the recording's first message (the labels file's clock)", "",
             f"{0.0:9.3f}  start"]
    lines += [f"{t:9.3f}  {what}" for t, what in events(timeline)]
    lines.append(f"{timeline.duration_s:9.3f}  end")
    return "\n".join(lines)
