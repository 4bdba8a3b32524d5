"""The gaze streams and camera frames of a Trepang recording (MCAP), for the gaze commands.

Read with the ``mcap`` package directly, in file order (the recorder writes in arrival
order), by the stream a channel's key ends with (``.../gaze/sample``). A message that does
not validate is counted in :attr:`GazeRecording.bad`, never raised. Camera frames are kept
as JPEG bytes (``foxglove.CompressedImage`` JSON, ``data`` in base64) and decoded on use.
A file whose recorder was killed ends inside a record: what came before is kept.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from shared.schemas import Fixation, GazeMap, GazeSample, ImageHeader

STREAMS = ("gaze/sample", "gaze/fixation", "gaze/map", "camera/forward")


class RecordingError(RuntimeError):
    """The file cannot be read as a recording; the message says why."""


@dataclass
class Frame:
    stamp_ns: int
    seq: int
    jpeg: bytes


@dataclass
class GazeRecording:
    path: Path
    samples: list[GazeSample] = field(default_factory=list)
    fixations: list[Fixation] = field(default_factory=list)
    maps: dict[int, GazeMap] = field(default_factory=dict)   # by frame stamp
    frames: list[Frame] = field(default_factory=list)
    bad: int = 0
    truncated: bool = False


def _stream(topic: str) -> str | None:
    return next((s for s in STREAMS if topic.endswith("/" + s)), None)


def read_recording(path: Path | str, frames: bool = True) -> GazeRecording:
    """The gaze samples, fixations, maps (and, with ``frames``, the forward camera's frames) of ``path``."""
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file (a Trepang recording, .mcap)")
    out = GazeRecording(path)
    with open(path, "rb") as handle:
        try:
            for _schema, channel, message in make_reader(handle).iter_messages():
                stream = _stream(channel.topic)
                if stream is None or (stream == "camera/forward" and not frames):
                    continue
                _take(out, stream, message.data)
        except (ValidationError, ValueError, KeyError) as exc:
            raise RecordingError(f"{path}: {exc}") from exc
        except Exception as exc:   # mcap raises its own types for a cut-off file
            if not (out.samples or out.frames):
                raise RecordingError(f"{path} is not a readable MCAP recording: {exc}") from exc
            out.truncated = True
    return out


def _take(out: GazeRecording, stream: str, data: bytes) -> None:
    try:
        if stream == "gaze/sample":
            out.samples.append(GazeSample.model_validate_json(data))
        elif stream == "gaze/fixation":
            fixation = Fixation.model_validate_json(data)
            if fixation.phase == "closed":   # an onset is the same fixation, announced early
                out.fixations.append(fixation)
        elif stream == "gaze/map":
            m = GazeMap.model_validate_json(data)
            out.maps[m.frame_stamp_ns] = m
        else:
            image = json.loads(data)
            header = ImageHeader.model_validate_json(image["trepang_header"])
            out.frames.append(Frame(header.stamp_ns, header.seq, base64.b64decode(image["data"])))
    except (ValidationError, ValueError, KeyError, TypeError):
        out.bad += 1
