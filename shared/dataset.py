"""The demonstration dataset format (version 2) and its loader.

Layout (LeRobot's v2 dataset layout where it fits; see ``docs/recorder.md``)::

    meta/info.json        format, format_version, fps, features, splits, path templates
    meta/episodes.jsonl   one line per episode: index, length, split, success, phase counts, source
    meta/tasks.jsonl      task texts by task_index
    meta/stats.json       mean / std / min / max of every numeric feature
    data/chunk-000/episode_000000.npz         the frames of one episode, one array per feature
    images/observation.image/episode_000000/frame_000000.jpg   the camera frame of each frame
    gaze/chunk-000/episode_000000.npz         the raw gaze samples (90 Hz) of the episode, if any
    features/<key>/info.json                  what made a derived per-frame feature (model, size)
    features/<key>/chunk-000/episode_000000.npz   ``features`` (frames x size), ``frame_index``

Differences from LeRobot, on purpose: frame tables are ``.npz`` (NumPy) rather
than Parquet (no Arrow dependency in the stack), and images are the recorded
JPEG bytes as they came from the camera (no re-encoding, no video).

Versions: 2 stores ``action`` in the stack's axis order, surge, sway, heave, yaw (as
:class:`shared.schemas.Command` and the controllers); version 1 stored it in the paper's
joystick order, surge, sway, yaw, heave. ``meta/info.json`` names the order on disk
(``features.action.names``) and :func:`load_episode` returns both in the current order.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "trepang-demonstrations"
FORMAT_VERSION = 2
LEROBOT_LAYOUT = "v2.1"
CHUNK_SIZE = 1000

PHASES = ("searching", "approaching", "landing")
PHASE_INDEX = {name: i for i, name in enumerate(PHASES)}

DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.npz"
IMAGE_PATH = "images/{image_key}/episode_{episode_index:06d}/frame_{frame_index:06d}.jpg"
GAZE_PATH = "gaze/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.npz"
# Derived per-frame features, added to a dataset after export by a model that ran over its
# frames (the gaze encoder's bottleneck: `trepang encoder features`), one row per frame.
FEATURES_PATH = "features/{key}/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.npz"
GAZE_FEATURES_KEY = "observation.gaze_features"

IMAGE_KEY = "observation.image"
# The stack's axis order (shared.schemas.Command, the controllers). Paper 000 II.B numbers the
# joystick J1 longitudinal, J2 lateral, J3 yaw, J4 up/down: version 1 datasets kept that order.
ACTION_NAMES = ["surge", "sway", "heave", "yaw"]
ACTION_NAMES_V1 = ["surge", "sway", "yaw", "heave"]


class DatasetError(RuntimeError):
    pass


def data_path(root: Path, episode_index: int) -> Path:
    return Path(root) / DATA_PATH.format(episode_chunk=episode_index // CHUNK_SIZE, episode_index=episode_index)


def image_path(root: Path, episode_index: int, frame_index: int, image_key: str = IMAGE_KEY) -> Path:
    return Path(root) / IMAGE_PATH.format(image_key=image_key, episode_index=episode_index, frame_index=frame_index)


def gaze_path(root: Path, episode_index: int) -> Path:
    return Path(root) / GAZE_PATH.format(episode_chunk=episode_index // CHUNK_SIZE, episode_index=episode_index)


def features_path(root: Path, key: str, episode_index: int) -> Path:
    return Path(root) / FEATURES_PATH.format(key=key, episode_chunk=episode_index // CHUNK_SIZE,
                                             episode_index=episode_index)


def read_features_info(root: Path | str, key: str) -> dict[str, Any]:
    path = Path(root) / "features" / key / "info.json"
    if not path.exists():
        raise DatasetError(f"{root} has no {key} features: make them with `trepang encoder features --data {root}`")
    return json.loads(path.read_text())


def load_features(root: Path | str, key: str, episode: dict[str, np.ndarray], episode_index: int) -> np.ndarray:
    """The derived features of ``episode`` (as :func:`load_episode` returns it), one row per
    frame in the episode's order; DatasetError when missing or not matching its frames."""
    path = features_path(Path(root), key, episode_index)
    if not path.exists():
        raise DatasetError(f"episode {episode_index} has no {key} features ({path}): run "
                           f"`trepang encoder features --data {root}` again")
    with np.load(path) as data:
        features, frames = data["features"], data["frame_index"]
    if not np.array_equal(frames, episode["frame_index"]):
        raise DatasetError(f"{path} does not match episode {episode_index}'s frames: the dataset was exported "
                           "again after the features were made; make them again")
    return features


def read_info(root: Path | str) -> dict[str, Any]:
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise DatasetError(f"{root} is not a Trepang dataset (no meta/info.json)")
    info = json.loads(path.read_text())
    if info.get("format") != FORMAT:
        raise DatasetError(f"{path}: format {info.get('format')!r} is not {FORMAT!r}")
    if int(info.get("format_version", 0)) > FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {info['format_version']} is newer than {FORMAT_VERSION}; "
                           "upgrade Trepang")
    return info


def read_episodes(root: Path | str) -> list[dict[str, Any]]:
    path = Path(root) / "meta" / "episodes.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def split_range(info: dict[str, Any], split: str) -> range:
    """Episode indices of a split ("train", "test"): LeRobot's "start:end" strings."""
    spec = info["splits"].get(split)
    if not spec:
        return range(0)
    start, end = (int(x) for x in spec.split(":"))
    return range(start, end)


def action_columns(info: dict[str, Any]) -> list[int] | None:
    """The on-disk ``action`` columns in :data:`ACTION_NAMES` order, from the dataset's own
    description (version 1 datasets: the paper's order); None when they already are."""
    names = info.get("features", {}).get("action", {}).get("names")
    if names is None:
        names = ACTION_NAMES_V1 if int(info.get("format_version", 1)) < 2 else ACTION_NAMES
    names = list(names)
    if names == ACTION_NAMES:
        return None
    if sorted(names) != sorted(ACTION_NAMES):
        raise DatasetError(f"action axes {names} are not {ACTION_NAMES} in some order")
    return [names.index(name) for name in ACTION_NAMES]


def load_episode(root: Path | str, episode_index: int, info: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Every feature of one episode as arrays (frames along axis 0), plus ``image_paths``;
    ``action`` in :data:`ACTION_NAMES` order whatever the dataset's version. ``info`` is the
    dataset's meta/info.json (read when not given)."""
    root = Path(root)
    columns = action_columns(info if info is not None else read_info(root))
    path = data_path(root, episode_index)
    if not path.exists():
        raise DatasetError(f"episode {episode_index} has no data file {path}")
    with np.load(path) as data:
        episode = {key: data[key] for key in data.files}
    if columns is not None and "action" in episode:
        episode["action"] = episode["action"][:, columns]
    episode["image_paths"] = np.array([str(image_path(root, episode_index, int(i)))
                                       for i in episode["frame_index"]])
    return episode


def load_gaze(root: Path | str, episode_index: int) -> dict[str, np.ndarray] | None:
    path = gaze_path(Path(root), episode_index)
    if not path.exists():
        return None
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def iter_frames(root: Path | str, split: str = "train", decode_images: bool = False):
    """Every frame of a split in order, as a dict of its features (one row of each array),
    with ``observation.image`` as the JPEG bytes, or an RGB ``uint8`` array (H, W, 3) when
    ``decode_images``. For quick training loops and inspection; a training pipeline that
    needs speed should load whole episodes with :func:`load_episode`."""
    info = read_info(root)
    for episode_index in split_range(info, split):
        episode = load_episode(root, episode_index, info)
        paths = episode.pop("image_paths")
        for i in range(len(paths)):
            frame = {key: value[i] for key, value in episode.items()}
            data = Path(paths[i]).read_bytes()
            if decode_images:
                frame[IMAGE_KEY] = _decode_rgb(data, paths[i])
            else:
                frame[IMAGE_KEY] = data
            yield frame


def _decode_rgb(data: bytes, path) -> np.ndarray:
    from shared.jpeg import decode_image   # cv2 only when images are decoded

    try:
        return decode_image(data, order="rgb")
    except ValueError as exc:
        raise DatasetError(f"{path} is not a readable image") from exc
