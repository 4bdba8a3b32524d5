"""Export of recordings to demonstration datasets for behaviour cloning (paper 000, section II.B).

Paper 000 extracts, from the rosbags of its demonstrations, the images **I**, the
vehicle depth *h*, the operator's eye gaze **e** = (u, v) and the 4-axis joystick
command **J** = (J1, J2, J3, J4) = (longitudinal, lateral, yaw, ascend/descend),
aligns them "temporally with a reference frequency of 33 Hz", and segments each
demonstration by hand into searching, approaching and landing. This module does
the same from Trepang recordings:

Streams used (of one vehicle): ``camera/forward`` (or ``down``) -> ``observation.image``;
``vehicle/telemetry.depth_m`` -> ``observation.depth``; ``gaze/sample`` ->
``observation.gaze`` (+ ``observation.gaze_valid``); ``gaze/map`` -> ``observation.gaze_map``
(+ ``observation.gaze_map_valid``); ``cmd/pilot`` ->
``action`` = [surge, sway, heave, yaw] (the stack's axis order, as ``Command``: the paper's
J1, J2, J4, J3) and ``action.pump``; with gaze, ``gaze/target`` (the organism the pilot or the
servo approaches) -> ``annotation.approach_target`` (+ ``_valid``), the box centre in
normalised image coordinates, for evaluating gaze models against what was approached (it is
not an observation: a policy must not read it).

Alignment (interpretation of "aligned temporally with a reference frequency of
33 Hz"): frames are ticks every 1/fps s on one clock, the recorder's arrival
stamp (MCAP ``log_time``; sources may stamp on different clocks, arrival is one
clock). Each stream contributes its latest sample at or before the tick
(zero-order hold) if it is younger than that stream's maximum age; a tick
without a fresh image, depth or pilot command is not a usable state-action pair
and is skipped (counted per reason in ``episodes.jsonl``); stale or invalid gaze
gives ``observation.gaze_valid = 0``. The gaze map is not held like the other streams: the
gaze tracker made one map per camera frame (paper 000's filter over the gaze of that frame's
time, stamped with the frame's own stamp), so a frame row takes the map of exactly the image it
uses, matched by the image's source stamp; a frame whose image has no map, or an empty one (a
blink, tracking lost), gets zeros and ``observation.gaze_map_valid = 0``. The raw 90 Hz gaze
samples of each episode are exported too, to refilter with other settings.

Episodes (the paper's demonstrations, "successful" when the target is captured):
from a labels file if given (``--labels``; the paper segmented by hand);
otherwise each ``capture/event`` ends an episode that began at the previous
one (or the recording start); the part after the last capture is incomplete
and dropped unless ``keep_incomplete``; a recording with no capture at all is
one episode, marked ``success: false``.

Phase labels, by priority: (1) the labels file's ``approaching_s`` / ``landing_s``;
(2) the fuzzy servo's ``servo/state`` phases when the recording has them (idle,
search -> searching; approach, align -> approaching; absorb, confirm -> landing);
(3) a heuristic: *approaching* from the first moment a target is known
(``gaze/target`` or a detection with a box; a bare fixation is not: operators
fixate while they search too), *landing* from
the start of the final descent (the last run of pilot heave < -0.1, gaps under
1 s allowed, that lasts until less than 3 s before the episode's end). A
recording with no target information at all is labelled approaching before
the landing. Each episode records which source labelled it (``phase_source``).

Split: by episode (never frames of one episode in both), ``test_fraction`` of
them (the paper's 3:1 gives 0.25) chosen with a seeded permutation; train
episodes are numbered first, so ``splits`` are LeRobot's ``"start:end"`` ranges.
"""

from __future__ import annotations

import json
import shutil
from bisect import bisect_left
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from services.recorder import codec
from shared import dataset as ds
from services.recorder.reader import RecordingReadError, iter_file, order_parts, recording_metadata
from shared.schemas import (Command, CaptureEvent, Detections, GazeMap, GazeSample, SelectedTarget, ServoState,
                            Telemetry)

SERVO_PHASE = {"idle": 0, "search": 0, "approach": 1, "align": 1, "absorb": 2, "confirm": 2}
DESCENT_HEAVE = -0.1
DESCENT_GAP_S = 1.0
LANDING_END_WINDOW_S = 3.0


class ExportError(RuntimeError):
    pass


@dataclass
class ExportOptions:
    fps: float = 33.0
    test_fraction: float = 0.25
    seed: int = 0
    camera: str = "forward"
    labels: Path | None = None
    phases: tuple[str, ...] = ds.PHASES
    max_image_age_s: float = 0.25
    max_depth_age_s: float = 1.0
    max_action_age_s: float = 0.5
    max_gaze_age_s: float = 0.1
    max_target_age_s: float = 0.5
    keep_incomplete: bool = False
    min_episode_s: float = 1.0
    task: str = "capture the target organism"
    vehicle: str | None = None
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000], not {self.fps}")
        if not 0 <= self.test_fraction < 1:
            raise ValueError(f"test fraction must be in [0, 1), not {self.test_fraction}")
        unknown = [p for p in self.phases if p not in ds.PHASES]
        if unknown:
            raise ValueError(f"unknown phase(s) {unknown}; known: {', '.join(ds.PHASES)}")


@dataclass
class Streams:
    """What pass 1 gathers from one recording (everything but the image bytes)."""

    name: str
    paths: list[Path]
    vehicle: str = ""
    start_ns: int = 0
    end_ns: int = 0
    image_key: str = ""
    image_t: list[int] = field(default_factory=list)
    image_stamp: list[int] = field(default_factory=list)
    image_size: tuple[int, int] | None = None
    depth_t: list[int] = field(default_factory=list)
    depth_v: list[float] = field(default_factory=list)
    action_t: list[int] = field(default_factory=list)
    action_v: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    gaze_t: list[int] = field(default_factory=list)
    gaze_v: list[tuple[float, float, float, float]] = field(default_factory=list)
    gaze_maps: dict[int, np.ndarray | None] = field(default_factory=dict)   # frame stamp -> map (float16)
    gaze_map_size: int = 0
    capture_t: list[int] = field(default_factory=list)
    capture_label: list[str] = field(default_factory=list)
    servo_t: list[int] = field(default_factory=list)
    servo_phase: list[int] = field(default_factory=list)
    target_t: list[int] = field(default_factory=list)
    approach_t: list[int] = field(default_factory=list)
    approach_px: list[tuple[float, float]] = field(default_factory=list)   # gaze/target box centre, pixels
    bad: int = 0
    truncated: bool = False


@dataclass
class Episode:
    streams: Streams
    start_ns: int
    end_ns: int
    success: bool
    label: dict[str, Any] | None = None
    index: int = -1
    split: str = "train"


def _area(key: str) -> tuple[str, str]:
    parts = key.split("/")
    return parts[1] if len(parts) > 1 else "", "/".join(parts[2:4])


def gather(paths: list[Path], options: ExportOptions) -> Streams:
    """Pass 1 over one recording's parts."""
    meta = recording_metadata(paths[0])
    vehicle = options.vehicle or meta.get("vehicle") or ""
    streams = Streams(name=paths[0].name, paths=paths, vehicle=vehicle)
    image_stream = f"camera/{options.camera}"
    first = None
    messages = (m for p in paths for m in iter_file(p))
    for message in tqdm(messages, desc=f"reading {paths[0].name}", unit=" msg", disable=not options.progress,
                        leave=False):
        first = message.log_time if first is None else first
        streams.end_ns = message.log_time
        if message.kind == codec.KIND_RAW:
            continue
        vid, stream = _area(message.key)
        if not streams.vehicle:
            streams.vehicle = vid
        if vid != streams.vehicle:
            continue
        t = message.log_time
        try:
            if stream == image_stream and message.kind == codec.KIND_IMAGE:
                header, _ = codec.decode_image(message.data)
                streams.image_key = message.key
                streams.image_t.append(t)
                streams.image_stamp.append(header.stamp_ns)
                streams.image_size = streams.image_size or (header.height, header.width)
            elif stream == "vehicle/telemetry":
                tele = Telemetry.model_validate_json(message.data)
                if tele.depth_m is not None:
                    streams.depth_t.append(t)
                    streams.depth_v.append(tele.depth_m)
            elif stream == "cmd/pilot":
                cmd = Command.model_validate_json(message.data)
                streams.action_t.append(t)
                streams.action_v.append((cmd.surge, cmd.sway, cmd.heave, cmd.yaw, 1.0 if cmd.pump else 0.0))
            elif stream == "gaze/sample":
                g = GazeSample.model_validate_json(message.data)
                streams.gaze_t.append(t)
                streams.gaze_v.append((g.u, g.v, 1.0 if g.valid else 0.0, g.confidence))
            elif stream == "gaze/map":
                _gather_map(streams, GazeMap.model_validate_json(message.data))
            elif stream == "capture/event":
                streams.capture_t.append(t)
                streams.capture_label.append(CaptureEvent.model_validate_json(message.data).label)
            elif stream == "servo/state":
                streams.servo_t.append(t)
                streams.servo_phase.append(SERVO_PHASE[ServoState.model_validate_json(message.data).phase])
            elif stream == "gaze/target":
                box = SelectedTarget.model_validate_json(message.data).box
                streams.target_t.append(t)
                streams.approach_t.append(t)
                streams.approach_px.append(((box.x_min + box.x_max) / 2, (box.y_min + box.y_max) / 2))
            elif stream == "detector/detections":
                if Detections.model_validate_json(message.data).boxes:
                    streams.target_t.append(t)
        except (ValueError, KeyError):
            streams.bad += 1
    streams.start_ns = first or 0
    streams.target_t.sort()
    return streams


def _gather_map(streams: Streams, m: GazeMap) -> None:
    """One frame's map, kept as float16 (a 10-minute recording's maps in tens of MB);
    a map of another size than the first one's is counted bad (one feature shape per dataset)."""
    if streams.gaze_map_size and m.size != streams.gaze_map_size:
        raise ValueError(f"gaze map of size {m.size} after maps of {streams.gaze_map_size}")
    streams.gaze_map_size = m.size
    if m.values and len(m.values) != m.size * m.size:
        raise ValueError(f"gaze map of {len(m.values)} values for size {m.size}")
    streams.gaze_maps[m.frame_stamp_ns] = (np.asarray(m.values, dtype=np.float16).reshape(m.size, m.size)
                                           if m.values else None)


# --------------------------------------------------------------------------- episodes

def load_labels(path: Path) -> dict[str, list[dict[str, Any]]]:
    """``{"version": 1, "episodes": [{"file", "start_s", "end_s", "approaching_s", "landing_s",
    "success", "task"}]}``; times in seconds from the recording's first message."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ExportError(f"cannot read the labels file {path}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ExportError(f"{path}: expected {{\"version\": 1, \"episodes\": [...]}}")
    if int(data.get("version", 1)) > 1:
        raise ExportError(f"{path}: labels version {data['version']} is newer than 1")
    by_file: dict[str, list[dict[str, Any]]] = {}
    for i, entry in enumerate(data["episodes"]):
        try:
            start, end = float(entry["start_s"]), float(entry["end_s"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ExportError(f"{path}: episode {i} needs numeric start_s and end_s") from exc
        if not end > start >= 0:
            raise ExportError(f"{path}: episode {i}: need 0 <= start_s < end_s, got {start}, {end}")
        for name in ("approaching_s", "landing_s"):
            value = entry.get(name)
            if value is not None and not (isinstance(value, (int, float)) and start <= value <= end):
                raise ExportError(f"{path}: episode {i}: {name} must lie between start_s and end_s")
        by_file.setdefault(str(entry.get("file", "*")), []).append(entry)
    return by_file


def segment(streams: Streams, options: ExportOptions,
            labels: dict[str, list[dict[str, Any]]] | None) -> list[Episode]:
    if labels is not None:
        entries = labels.get(streams.name, []) + labels.get("*", [])
        return [Episode(streams, streams.start_ns + int(float(e["start_s"]) * 1e9),
                        streams.start_ns + int(float(e["end_s"]) * 1e9), bool(e.get("success", True)), e)
                for e in entries]
    episodes = []
    begin = streams.start_ns
    for t in streams.capture_t:
        if t > begin:
            episodes.append(Episode(streams, begin, t, True))
        begin = t
    if not streams.capture_t:
        episodes.append(Episode(streams, streams.start_ns, streams.end_ns, False))
    elif options.keep_incomplete and streams.end_ns > begin:
        episodes.append(Episode(streams, begin, streams.end_ns, False))
    return [e for e in episodes if (e.end_ns - e.start_ns) / 1e9 >= options.min_episode_s]


def _latest(times: list[int], ticks: np.ndarray, max_age_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of the latest sample at or before each tick, and whether it is fresh enough."""
    if not times:
        return np.full(len(ticks), -1), np.zeros(len(ticks), dtype=bool)
    arr = np.asarray(times, dtype=np.int64)
    idx = np.searchsorted(arr, ticks, side="right") - 1
    ok = idx >= 0
    age = ticks - arr[np.clip(idx, 0, None)]
    ok &= age <= int(max_age_s * 1e9)
    return idx, ok


def phases_for(episode: Episode, ticks: np.ndarray, heave: np.ndarray, options: ExportOptions
               ) -> tuple[np.ndarray, str]:
    """Phase index of each tick (0 searching, 1 approaching, 2 landing) and the label source."""
    s = episode.streams
    phase = np.zeros(len(ticks), dtype=np.int64)
    if episode.label is not None:
        base = s.start_ns
        approach = episode.label.get("approaching_s")
        landing = episode.label.get("landing_s")
        if approach is None:
            phase[:] = 1
        else:
            phase[ticks >= base + int(float(approach) * 1e9)] = 1
        if landing is not None:
            phase[ticks >= base + int(float(landing) * 1e9)] = 2
        return phase, "labels"
    lo, hi = bisect_left(s.servo_t, episode.start_ns), bisect_left(s.servo_t, episode.end_ns + 1)
    if hi > lo:
        idx, ok = _latest(s.servo_t, ticks, max_age_s=1e9)
        values = np.asarray(s.servo_phase, dtype=np.int64)
        phase[ok] = values[idx[ok]]
        return phase, "servo_state"
    if s.target_t:
        first = bisect_left(s.target_t, episode.start_ns)
        onset = s.target_t[first] if first < len(s.target_t) and s.target_t[first] <= episode.end_ns else None
    else:
        onset = episode.start_ns  # no target information at all: nothing tells searching apart
    if onset is None:
        return phase, "heuristic"
    phase[ticks >= onset] = 1
    descending = (heave < DESCENT_HEAVE) & (ticks >= onset)
    where = np.flatnonzero(descending)
    if len(where):
        gap = max(1, int(round(DESCENT_GAP_S * options.fps)))
        last = where[-1]
        if (episode.end_ns - ticks[last]) / 1e9 <= LANDING_END_WINDOW_S:
            start = last
            for i in range(len(where) - 2, -1, -1):
                if start - where[i] > gap:
                    break
                start = where[i]
            phase[start:] = 2
    return phase, "heuristic"


# --------------------------------------------------------------------------- the export

def _group_recordings(paths: Iterable[Path | str]) -> list[list[Path]]:
    ordered = order_parts(paths)
    groups: dict[str, list[Path]] = {}
    for position, path in enumerate(ordered):
        rec_id = recording_metadata(path).get("recording_id") or f"~{position}"
        groups.setdefault(rec_id, []).append(path)
    return list(groups.values())


def _frames(episode: Episode, options: ExportOptions) -> dict[str, Any]:
    s = episode.streams
    step = 1e9 / options.fps
    count = int((episode.end_ns - episode.start_ns) / step) + 1
    ticks = episode.start_ns + (np.arange(count) * step).astype(np.int64)
    img_idx, img_ok = _latest(s.image_t, ticks, options.max_image_age_s)
    dep_idx, dep_ok = _latest(s.depth_t, ticks, options.max_depth_age_s)
    act_idx, act_ok = _latest(s.action_t, ticks, options.max_action_age_s)
    gaze_idx, gaze_ok = _latest(s.gaze_t, ticks, options.max_gaze_age_s)
    actions = np.asarray(s.action_v, dtype=np.float32).reshape(-1, 5)
    heave = np.where(act_ok, actions[np.clip(act_idx, 0, None), ds.ACTION_NAMES.index("heave")]
                     if len(actions) else 0.0, 0.0)
    phase, source = phases_for(episode, ticks, heave, options)
    wanted = np.isin(phase, [ds.PHASE_INDEX[p] for p in options.phases])
    keep = img_ok & dep_ok & act_ok & wanted
    skipped = {"no_image": int((~img_ok).sum()), "no_depth": int((~dep_ok).sum()),
               "no_action": int((~act_ok).sum()), "phase_not_exported": int((img_ok & dep_ok & act_ok & ~wanted).sum())}
    sel = np.flatnonzero(keep)
    out: dict[str, Any] = {"ticks": ticks[sel], "image_index": img_idx[sel], "phase": phase[sel],
                           "source": source, "skipped": skipped}
    out["depth"] = np.asarray(s.depth_v, dtype=np.float32)[dep_idx[sel]].reshape(-1, 1) if len(sel) else \
        np.zeros((0, 1), np.float32)
    out["action"] = actions[act_idx[sel], :4] if len(sel) else np.zeros((0, 4), np.float32)
    out["pump"] = actions[act_idx[sel], 4:5] if len(sel) else np.zeros((0, 1), np.float32)
    out["image_stamp"] = np.asarray(s.image_stamp, dtype=np.int64)[img_idx[sel]] if len(sel) else \
        np.zeros(0, np.int64)
    if s.gaze_t:
        gaze = np.asarray(s.gaze_v, dtype=np.float32)
        g = gaze[np.clip(gaze_idx[sel], 0, None)]
        valid = gaze_ok[sel] & (g[:, 2] > 0.5) if len(sel) else np.zeros(0, bool)
        out["gaze"] = np.where(valid[:, None], g[:, :2], 0.0).astype(np.float32)
        out["gaze_valid"] = valid.astype(np.float32).reshape(-1, 1)
        lo, hi = bisect_left(s.gaze_t, episode.start_ns), bisect_left(s.gaze_t, episode.end_ns + 1)
        out["gaze_raw"] = {"log_time_ns": np.asarray(s.gaze_t[lo:hi], dtype=np.int64),
                           "uv": gaze[lo:hi, :2], "valid": gaze[lo:hi, 2] > 0.5, "confidence": gaze[lo:hi, 3]}
        out["approach_target"], out["approach_target_valid"] = _approach_targets(s, ticks[sel], options)
    if s.gaze_map_size:
        out["gaze_map"], out["gaze_map_valid"] = _frame_maps(s, out["image_stamp"])
    return out


def _approach_targets(s: Streams, ticks: np.ndarray, options: ExportOptions) -> tuple[np.ndarray, np.ndarray]:
    """The latest ``gaze/target`` box centre at each tick, normalised by the image size; zeros
    and valid 0 where none is younger than ``max_target_age_s``."""
    idx, ok = _latest(s.approach_t, ticks, options.max_target_age_s)
    if not s.approach_px or not s.image_size:
        return np.zeros((len(ticks), 2), np.float32), np.zeros((len(ticks), 1), np.float32)
    h, w = s.image_size
    uv = np.asarray(s.approach_px, dtype=np.float32)[np.clip(idx, 0, None)] / np.array([w, h], np.float32)
    return np.where(ok[:, None], uv, 0.0).astype(np.float32), ok.astype(np.float32).reshape(-1, 1)


def _frame_maps(s: Streams, image_stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each frame row's gaze map, by its image's stamp (zeros and valid 0 where none)."""
    size = s.gaze_map_size
    maps = np.zeros((len(image_stamps), size, size), np.float32)
    valid = np.zeros((len(image_stamps), 1), np.float32)
    for row, stamp in enumerate(image_stamps):
        m = s.gaze_maps.get(int(stamp))
        if m is not None:
            maps[row], valid[row] = m, 1.0
    return maps, valid


def _features(image_size: tuple[int, int], has_gaze: bool, map_size: int = 0) -> dict[str, Any]:
    h, w = image_size
    features: dict[str, Any] = {
        ds.IMAGE_KEY: {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"],
                       "encoding": "jpeg", "info": "the recorded camera frame, bytes as received"},
        "observation.depth": {"dtype": "float32", "shape": [1], "names": ["depth_m"],
                              "info": "vehicle depth below the surface, m (paper 000: h)"},
    }
    if has_gaze:
        features["observation.gaze"] = {"dtype": "float32", "shape": [2], "names": ["u", "v"],
                                        "info": "operator gaze, normalised image coordinates (0 when invalid)"}
        features["observation.gaze_valid"] = {"dtype": "float32", "shape": [1], "names": ["valid"]}
        features["annotation.approach_target"] = {
            "dtype": "float32", "shape": [2], "names": ["u", "v"],
            "info": "centre of the organism's box the pilot or servo approached (gaze/target), normalised "
                    "image coordinates, 0 when none; for evaluation, not an observation"}
        features["annotation.approach_target_valid"] = {"dtype": "float32", "shape": [1], "names": ["valid"]}
    if map_size:
        features["observation.gaze_map"] = {
            "dtype": "float32", "shape": [map_size, map_size], "names": ["row", "column"],
            "info": "paper 000's gaze map of the frame's image (sums to 1; row 0 at the image top; zeros when invalid)"}
        features["observation.gaze_map_valid"] = {"dtype": "float32", "shape": [1], "names": ["valid"]}
    features.update({
        "action": {"dtype": "float32", "shape": [4], "names": ds.ACTION_NAMES,
                   "info": "pilot joystick command in [-1, 1], axes as named (paper 000: J1, J2, J4, J3)"},
        "action.pump": {"dtype": "float32", "shape": [1], "names": ["pump"]},
        "phase": {"dtype": "int64", "shape": [1], "names": list(ds.PHASES)},
        "observation.stamp_ns": {"dtype": "int64", "shape": [1], "names": None,
                                 "info": "frame time on the recorder clock (MCAP log_time), ns"},
        "observation.image_stamp_ns": {"dtype": "int64", "shape": [1], "names": None,
                                       "info": "source stamp of the camera frame used, ns"},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
    })
    return features


def export(paths: Iterable[Path | str], out: Path | str, options: ExportOptions | None = None) -> dict[str, Any]:
    """Write the dataset; returns its meta/info.json content.

    Pass 1 reads everything but the images and aligns the frames; the episodes are split and
    written (frame tables, raw gaze); pass 2 copies the camera frames the frames use."""
    options = options or ExportOptions()
    out = Path(out)
    paths = _check_inputs(paths, out, options)
    episodes, frames, all_streams = _collect_episodes(paths, options)
    if not episodes:
        raise _nothing_to_export(all_streams, options)
    image_size = next(s.image_size for s in all_streams if s.image_size)
    has_gaze = any("gaze" in f for f in frames)
    map_size = _map_size(all_streams)
    order, test = _split_episodes(len(episodes), options)
    (out / "meta").mkdir(parents=True, exist_ok=True)
    written = _write_episodes(out, episodes, frames, order, test, has_gaze, map_size, options)
    _copy_images(out, all_streams, written.image_jobs, options)
    info = _info(options, all_streams, written.total_frames, len(episodes), len(test),
                 _features(image_size, has_gaze, map_size), has_gaze)
    _write_meta(out, info, written.episode_rows, _stats(written.numeric), options)
    return info


def _map_size(all_streams: list[Streams]) -> int:
    """The gaze maps' side (0: no recording has maps); one size for the whole dataset."""
    sizes = {s.gaze_map_size for s in all_streams if s.gaze_map_size}
    if len(sizes) > 1:
        raise ExportError(f"the recordings hold gaze maps of different sizes {sorted(sizes)}: export them apart")
    return sizes.pop() if sizes else 0


@dataclass
class _Written:
    """What writing the episodes leaves for the images and the metadata."""

    numeric: dict[str, list[np.ndarray]] = field(default_factory=dict)   # per feature, for stats.json
    episode_rows: list[dict[str, Any]] = field(default_factory=list)     # episodes.jsonl
    image_jobs: dict[int, dict[int, list[tuple[int, int]]]] = field(default_factory=dict)
    total_frames: int = 0


def _check_inputs(paths: Iterable[Path | str], out: Path, options: ExportOptions) -> list[Path]:
    """The recordings as paths; the output folder emptied (``overwrite``) or refused if not empty."""
    if out.exists() and any(out.iterdir()):
        if not options.overwrite:
            raise ExportError(f"{out} exists and is not empty; choose another directory or pass --overwrite")
        shutil.rmtree(out)
    paths = [Path(p) for p in paths]
    if not paths:
        raise ExportError("no recordings given")
    return paths


def _collect_episodes(paths: list[Path], options: ExportOptions
                      ) -> tuple[list[Episode], list[dict[str, Any]], list[Streams]]:
    """Pass 1: every recording's streams, its episodes and their aligned frames (episodes
    without a usable frame are left out)."""
    try:
        groups = _group_recordings(paths)
    except RecordingReadError as exc:
        raise ExportError(str(exc)) from exc
    labels = load_labels(options.labels) if options.labels else None
    episodes: list[Episode] = []
    frames: list[dict[str, Any]] = []
    all_streams: list[Streams] = []
    for group in groups:
        streams = gather(group, options)
        all_streams.append(streams)
        if not streams.image_t:
            continue
        for episode in segment(streams, options, labels):
            f = _frames(episode, options)
            if len(f["ticks"]):
                episodes.append(episode)
                frames.append(f)
    return episodes, frames, all_streams


def _nothing_to_export(all_streams: list[Streams], options: ExportOptions) -> ExportError:
    """The error that says, per recording, which stream was missing."""
    reasons = []
    for s in all_streams:
        missing = [n for n, v in (("camera/" + options.camera, s.image_t), ("vehicle/telemetry depth", s.depth_t),
                                  ("cmd/pilot", s.action_t)) if not v]
        reasons.append(f"{s.name}: " + (f"no {', '.join(missing)}" if missing else "no complete frames in any episode"))
    return ExportError("nothing to export: " + "; ".join(reasons))


def _split_episodes(n: int, options: ExportOptions) -> tuple[list[int], set[int]]:
    """The episodes' output order (train first, for LeRobot "start:end" splits) and the test set:
    ``test_fraction`` of them by a seeded permutation, at least one when there are two or more."""
    n_test = int(round(n * options.test_fraction))
    if options.test_fraction > 0 and n >= 2:
        n_test = min(max(n_test, 1), n - 1)
    else:
        n_test = 0
    perm = np.random.default_rng(options.seed).permutation(n)
    test = set(int(i) for i in perm[:n_test])
    order = [i for i in range(n) if i not in test] + [i for i in range(n) if i in test]
    return order, test


def _write_episodes(out: Path, episodes: list[Episode], frames: list[dict[str, Any]], order: list[int],
                    test: set[int], has_gaze: bool, map_size: int, options: ExportOptions) -> _Written:
    """Each episode's frame table and raw gaze, numbered in ``order``; the images it needs are
    noted for pass 2."""
    written = _Written()
    for new_index, old in enumerate(order):
        episode, f = episodes[old], frames[old]
        episode.index, episode.split = new_index, "test" if old in test else "train"
        arrays = _episode_arrays(f, new_index, written.total_frames, has_gaze, map_size)
        written.total_frames += len(f["ticks"])
        path = ds.data_path(out, new_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **arrays)   # gaze maps are mostly zeros
        if "gaze_raw" in f:
            gpath = ds.gaze_path(out, new_index)
            gpath.parent.mkdir(parents=True, exist_ok=True)
            np.savez(gpath, **f["gaze_raw"])
        for name in ("observation.depth", "observation.gaze", "action", "action.pump"):
            if name in arrays:
                written.numeric.setdefault(name, []).append(arrays[name])
        jobs = written.image_jobs.setdefault(id(episode.streams), {})
        for frame_index, image_index in enumerate(f["image_index"]):
            jobs.setdefault(int(image_index), []).append((new_index, frame_index))
        written.episode_rows.append(_episode_row(episode, f, options))
    return written


def _episode_arrays(f: dict[str, Any], episode_index: int, first_index: int, has_gaze: bool,
                    map_size: int = 0) -> dict[str, np.ndarray]:
    """One episode's frame table, one array per feature (LeRobot's bookkeeping columns included)."""
    length = len(f["ticks"])
    arrays = {
        "index": np.arange(first_index, first_index + length, dtype=np.int64),
        "episode_index": np.full(length, episode_index, dtype=np.int64),
        "frame_index": np.arange(length, dtype=np.int64),
        "timestamp": ((f["ticks"] - f["ticks"][0]) / 1e9).astype(np.float32),
        "task_index": np.zeros(length, dtype=np.int64),
        "observation.depth": f["depth"],
        "action": f["action"].astype(np.float32),
        "action.pump": f["pump"].astype(np.float32),
        "phase": f["phase"].astype(np.int64),
        "observation.stamp_ns": f["ticks"].astype(np.int64),
        "observation.image_stamp_ns": f["image_stamp"],
        "next.done": np.arange(length) == length - 1,
    }
    if has_gaze:
        arrays["observation.gaze"] = f.get("gaze", np.zeros((length, 2), np.float32))
        arrays["observation.gaze_valid"] = f.get("gaze_valid", np.zeros((length, 1), np.float32))
        arrays["annotation.approach_target"] = f.get("approach_target", np.zeros((length, 2), np.float32))
        arrays["annotation.approach_target_valid"] = f.get("approach_target_valid", np.zeros((length, 1), np.float32))
    if map_size:
        arrays["observation.gaze_map"] = f.get("gaze_map", np.zeros((length, map_size, map_size), np.float32))
        arrays["observation.gaze_map_valid"] = f.get("gaze_map_valid", np.zeros((length, 1), np.float32))
    return arrays


def _episode_row(episode: Episode, f: dict[str, Any], options: ExportOptions) -> dict[str, Any]:
    """The episode's line in meta/episodes.jsonl."""
    s = episode.streams
    return {
        "episode_index": episode.index, "tasks": [options.task], "length": len(f["ticks"]), "split": episode.split,
        "success": episode.success, "source": [str(p) for p in s.paths], "vehicle": s.vehicle,
        "start_ns": int(episode.start_ns), "end_ns": int(episode.end_ns),
        "start_s": round((episode.start_ns - s.start_ns) / 1e9, 3),
        "end_s": round((episode.end_ns - s.start_ns) / 1e9, 3),
        "phase_source": f["source"],
        "phase_frames": {name: int((f["phase"] == i).sum()) for i, name in enumerate(ds.PHASES)},
        "skipped_ticks": f["skipped"],
        "gaze_samples": int(len(f["gaze_raw"]["log_time_ns"])) if "gaze_raw" in f else 0,
    }


def _copy_images(out: Path, all_streams: list[Streams], image_jobs: dict[int, dict[int, list[tuple[int, int]]]],
                 options: ExportOptions) -> None:
    """Pass 2: the camera frames the dataset's frames use, bytes as recorded."""
    for streams in all_streams:
        jobs = image_jobs.get(id(streams))
        if not jobs:
            continue
        image_index = -1
        for path in streams.paths:
            for message in tqdm(iter_file(path, topics=[streams.image_key]), desc=f"images {path.name}",
                                unit=" frame", disable=not options.progress, leave=False):
                if message.kind != codec.KIND_IMAGE:
                    continue
                image_index += 1
                targets = jobs.get(image_index)
                if not targets:
                    continue
                _, jpeg = codec.decode_image(message.data)
                for episode_index, frame_index in targets:
                    target = ds.image_path(out, episode_index, frame_index)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    target.write_bytes(jpeg)


def _stats(numeric: dict[str, list[np.ndarray]]) -> dict[str, Any]:
    """meta/stats.json: mean, std, min, max and count of each numeric feature, per component."""
    stats = {}
    for name, parts in numeric.items():
        values = np.concatenate(parts).astype(np.float64)
        stats[name] = {"mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
                       "min": values.min(0).tolist(), "max": values.max(0).tolist(), "count": [len(values)]}
    return stats


def _info(options: ExportOptions, all_streams: list[Streams], total_frames: int, n: int, n_test: int,
          features: dict[str, Any], has_gaze: bool) -> dict[str, Any]:
    """meta/info.json."""
    n_train = n - n_test
    return {
        "format": ds.FORMAT,
        "format_version": ds.FORMAT_VERSION,
        "codebase_version": ds.LEROBOT_LAYOUT,
        "robot_type": "bluerov2",
        "fps": options.fps,
        "total_episodes": n,
        "total_frames": total_frames,
        "total_tasks": 1,
        "total_chunks": (n - 1) // ds.CHUNK_SIZE + 1,
        "chunks_size": ds.CHUNK_SIZE,
        "splits": {"train": f"0:{n_train}", **({"test": f"{n_train}:{n}"} if n_test else {})},
        "data_path": ds.DATA_PATH,
        "image_path": ds.IMAGE_PATH,
        "gaze_path": ds.GAZE_PATH if has_gaze else None,
        "features": features,
        "phases": {str(i): name for i, name in enumerate(ds.PHASES)},
        "exported_phases": list(options.phases),
        "clock": "recorder arrival time (MCAP log_time); frames every 1/fps s, latest sample of each stream",
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "sources": [{"name": s.name, "files": [str(p) for p in s.paths], "vehicle": s.vehicle,
                     "captures": len(s.capture_t), "undecodable_messages": s.bad} for s in all_streams],
        "options": {"max_image_age_s": options.max_image_age_s, "max_depth_age_s": options.max_depth_age_s,
                    "max_action_age_s": options.max_action_age_s, "max_gaze_age_s": options.max_gaze_age_s,
                    "test_fraction": options.test_fraction, "seed": options.seed, "camera": options.camera,
                    "keep_incomplete": options.keep_incomplete, "labels": str(options.labels or "")},
    }


def _write_meta(out: Path, info: dict[str, Any], episode_rows: list[dict[str, Any]], stats: dict[str, Any],
                options: ExportOptions) -> None:
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (out / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in episode_rows))
    (out / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": options.task}) + "\n")
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
