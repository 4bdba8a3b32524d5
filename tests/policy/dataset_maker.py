"""A tiny exported demonstration dataset for the policy: `trepang export`'s layout with
actions, phases, depth, camera frames (a bright blob on a dark seabed) and the gaze encoder's
features already made (a noisy code of the blob's position), so a tiny policy can learn that
the blob left of centre means yaw left and a blob low in the picture means land."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shared import dataset as ds
from shared.jpeg import encode_jpeg
from tests.gaze_encoder.dataset_maker import HEIGHT, WIDTH, blob_frame

FEATURES = 16


def pilot(u: float, v: float) -> tuple[np.ndarray, int]:
    """The demonstrator: yaw towards the blob, surge when centred, descend once it is low."""
    yaw = 0.0 if abs(u - 0.5) < 0.08 else 0.3 * np.sign(u - 0.5)
    landing = v > 0.7
    surge = 0.3 if landing else (0.5 if abs(u - 0.5) < 0.15 else 0.0)
    heave = -0.4 if landing else 0.0
    return np.array([surge, 0.0, heave, yaw], np.float32), ds.PHASE_INDEX["landing" if landing else "approaching"]


def make_policy_dataset(root: Path, episodes: int = 6, frames: int = 40, test_episodes: int = 2, seed: int = 0,
                        search_frames: int = 4, features: int = FEATURES) -> Path:
    """``features``: the size of the stored features (16; 512 is the shipped gaze encoder's)."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    code = rng.normal(size=(2, features)).astype(np.float32)
    rows = []
    for e in range(episodes):
        u0 = rng.uniform(0.15, 0.85)
        t = np.linspace(0, 1, frames)
        uv = np.stack([u0 + (0.5 - u0) * np.minimum(1, 2 * t), 0.3 + 0.6 * t], 1).astype(np.float32)
        acts, phases = zip(*(pilot(u, v) for u, v in uv))
        phase = np.array(phases, np.int64)
        phase[:search_frames] = ds.PHASE_INDEX["searching"]
        table = ds.data_path(root, e)
        table.parent.mkdir(parents=True, exist_ok=True)
        stamps = (np.arange(frames) // 2 * 66_000_000 + e * 10**10).reshape(-1, 1)   # two ticks a camera frame
        np.savez_compressed(table, **{
            "index": np.arange(e * frames, (e + 1) * frames), "episode_index": np.full(frames, e),
            "frame_index": np.arange(frames), "phase": phase,
            "observation.depth": (3.0 + 0.5 * t).reshape(-1, 1).astype(np.float32),
            "observation.image_stamp_ns": stamps,
            "action": np.stack(acts), "action.pump": (phase == 2).astype(np.float32)[:, None]})
        feats = ((uv[:, :1] - 0.5) * code[0] + (uv[:, 1:] - 0.5) * code[1]
                 + rng.normal(0, 0.02, (frames, features))).astype(np.float32)
        fpath = ds.features_path(root, ds.GAZE_FEATURES_KEY, e)
        fpath.parent.mkdir(parents=True, exist_ok=True)
        np.savez(fpath, features=feats, frame_index=np.arange(frames))
        for i, (u, v) in enumerate(uv):
            path = ds.image_path(root, e, i)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_jpeg(blob_frame(u, v, rng)))
        rows.append({"episode_index": e, "length": frames, "split": "test" if e >= episodes - test_episodes else "train"})
    (root / "features" / ds.GAZE_FEATURES_KEY / "info.json").write_text(json.dumps(
        {"key": ds.GAZE_FEATURES_KEY, "model": "synthetic", "kind": "a", "checkpoint_sha256": "0" * 64,
         "size": features, "episodes": episodes}))
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    n_train = episodes - test_episodes
    (meta / "info.json").write_text(json.dumps({
        "format": ds.FORMAT, "format_version": ds.FORMAT_VERSION, "fps": 10,
        "splits": {"train": f"0:{n_train}", "test": f"{n_train}:{episodes}"},
        "features": {"observation.image": {"dtype": "image", "shape": [HEIGHT, WIDTH, 3]},
                     "action": {"dtype": "float32", "shape": [4], "names": ds.ACTION_NAMES},
                     "phase": {"dtype": "int64", "shape": [1], "names": list(ds.PHASES)}}}))
    (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return root
