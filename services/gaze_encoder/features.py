"""``trepang encoder features``: the gaze encoder's bottleneck for every frame of a dataset.

The learned policy (paper 000 sec. II.B-C) reads the frozen encoder's 512-d features, not the
images: they are computed once per dataset and model and stored beside the export
(``features/observation.gaze_features/``, :data:`shared.dataset.FEATURES_PATH`), one row per
frame, with ``info.json`` naming the model. A frame that repeats the previous one's camera
image (the export's 33 Hz ticks hold the camera's 15 Hz frames) reuses its features: the
encoder runs once per camera frame. Each episode's file is written atomically, so an
interrupted run leaves whole files only and a new run starts again from the first episode.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from services.gaze_encoder.inference import GazeEncoder
from shared import dataset as ds
from shared.jpeg import decode_image


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def distinct_images(episode: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(indices of the frames whose camera image differs from the previous frame's, for each
    frame the index into those): frames holding the same camera frame share its features."""
    stamps = episode.get("observation.image_stamp_ns")
    n = len(episode["frame_index"])
    if stamps is None:
        return np.arange(n), np.arange(n)
    stamps = np.asarray(stamps).reshape(-1)
    new = np.ones(n, bool)
    new[1:] = stamps[1:] != stamps[:-1]
    return np.flatnonzero(new), np.cumsum(new) - 1


def episode_features(encoder: GazeEncoder, episode: dict[str, np.ndarray], batch_size: int = 32) -> np.ndarray:
    firsts, owner = distinct_images(episode)
    paths = episode["image_paths"]
    rows = []
    for start in range(0, len(firsts), batch_size):
        chunk = firsts[start:start + batch_size]
        images = []
        for i in chunk:
            try:
                images.append(decode_image(Path(paths[i]).read_bytes(), order="rgb"))
            except (OSError, ValueError) as exc:
                raise ds.DatasetError(f"frame {paths[i]}: {exc}") from exc
        rows.append(encoder.encode_batch(images)[0])
    features = np.concatenate(rows) if rows else np.zeros((0, 512), np.float32)
    return features[owner].astype(np.float32)


def write_features(root: Path, model: Path, device: str = "auto", batch_size: int = 32,
                   progress: bool = True) -> dict:
    """Encode every frame of the dataset at ``root``; returns the features' info."""
    root = Path(root)
    info = ds.read_info(root)
    episodes = ds.read_episodes(root)
    encoder = GazeEncoder(model, device)
    key = ds.GAZE_FEATURES_KEY
    meta = {"key": key, "model": encoder.name, "kind": encoder.kind, "checkpoint_sha256": file_sha256(Path(model)),
            "size": None, "episodes": len(episodes), "made": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    from tqdm import tqdm

    for row in tqdm(episodes, desc="encoder features", unit="episode", disable=not progress):
        index = int(row["episode_index"])
        episode = ds.load_episode(root, index, info)
        features = episode_features(encoder, episode, batch_size)
        meta["size"] = int(features.shape[1])
        path = ds.features_path(root, key, index)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, features=features, frame_index=episode["frame_index"])
        tmp.replace(path)
    info_path = root / "features" / key / "info.json"
    info_path.parent.mkdir(parents=True, exist_ok=True)
    info_path.write_text(json.dumps(meta, indent=2) + "\n")
    return meta
