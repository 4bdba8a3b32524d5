"""Paper 000's manoeuvre and decision datasets (sec. II.B) from an exported dataset.

Per episode of a ``trepang export`` folder (docs/recorder.md): the frames of the phases the
policy learns (``approaching`` and ``landing``; paper 000 "kept the latter two" of search,
approach and land), each with

* its input: the gaze encoder's bottleneck (``features/observation.gaze_features``, made by
  ``trepang encoder features``) or, for the spatial-softmax baseline, the camera image; and
  the depth normalised to [-1, 1] over the training demonstrations' range (:class:`DepthRange`);
* its targets: the command class (:class:`~services.policy.discretise.CommandClasses`, fitted
  on the training split) and the decision, 0 servo (approaching) / 1 land (landing).

A *run* is a stretch of consecutive kept frames of one episode (a pilot that backs off and
searches again makes two). Training cuts each run into windows of ``sequence`` steps from a
random offset each epoch; the steps outside a run are padding, masked out of the losses
(:func:`windows`), so no window spans two runs or two episodes. Evaluation feeds each run
whole, as the paper did ("the entire sequence of a demonstration was fed into the network").

The decision classes are unbalanced (a landing is short): each epoch keeps every step of the
rarer class and as many randomly drawn steps of the other (paper 000's random
down-sampling, :func:`balanced_decision_mask`); the others are masked out of the decision loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.policy.discretise import CommandClasses
from shared import dataset as ds

POLICY_PHASES = ("approaching", "landing")
LAND = ds.PHASE_INDEX["landing"]


@dataclass(frozen=True)
class DepthRange:
    """Depth mapped linearly onto [-1, 1] (paper 000 sec. II.B), clipped outside."""

    min_m: float
    max_m: float

    def normalise(self, depth_m) -> np.ndarray:
        span = max(self.max_m - self.min_m, 1e-6)
        return np.clip(2.0 * (np.asarray(depth_m, np.float64) - self.min_m) / span - 1.0, -1.0, 1.0)

    @classmethod
    def of(cls, depths: np.ndarray, margin_m: float = 0.5) -> "DepthRange":
        return cls(float(np.min(depths)) - margin_m, float(np.max(depths)) + margin_m)


@dataclass
class Run:
    episode: int
    split: str
    frames: np.ndarray              # frame_index of the episode
    depth_m: np.ndarray             # (T,)
    action: np.ndarray              # (T, 4) surge, sway, heave, yaw
    phase: np.ndarray               # (T,)
    features: np.ndarray | None     # (T, 512) gaze-encoder bottleneck
    image_paths: list[str] = field(default_factory=list)
    image_stamps: np.ndarray | None = None

    @property
    def decision(self) -> np.ndarray:
        return (self.phase == LAND).astype(np.int64)

    def __len__(self) -> int:
        return len(self.frames)


def consecutive_runs(keep: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each stretch of True in ``keep``."""
    edges = np.diff(np.concatenate([[0], keep.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def load_runs(root: Path | str, features: bool = True, phases: tuple[str, ...] = POLICY_PHASES) -> list[Run]:
    """Every run of the kept phases, in episode order; ``features``: with the gaze encoder's."""
    root = Path(root)
    info = ds.read_info(root)
    if "action" not in info.get("features", {}):
        raise ds.DatasetError(f"{root} has no action feature: export the demonstrations with `trepang export`")
    if features:
        ds.read_features_info(root, ds.GAZE_FEATURES_KEY)
    wanted = [ds.PHASE_INDEX[p] for p in phases]
    runs: list[Run] = []
    for row in ds.read_episodes(root):
        index = int(row["episode_index"])
        episode = ds.load_episode(root, index, info)
        feats = ds.load_features(root, ds.GAZE_FEATURES_KEY, episode, index) if features else None
        phase = episode["phase"].reshape(-1).astype(np.int64)
        stamps = episode.get("observation.image_stamp_ns")
        for start, end in consecutive_runs(np.isin(phase, wanted)):
            sl = slice(start, end)
            runs.append(Run(episode=index, split=str(row.get("split", "train")), frames=episode["frame_index"][sl],
                            depth_m=episode["observation.depth"].reshape(-1)[sl].astype(np.float64),
                            action=episode["action"][sl].astype(np.float64), phase=phase[sl],
                            features=None if feats is None else feats[sl],
                            image_paths=list(episode["image_paths"][sl]),
                            image_stamps=None if stamps is None else np.asarray(stamps).reshape(-1)[sl]))
    if not runs:
        raise ds.DatasetError(f"{root} has no {' or '.join(phases)} frames: are the phases labelled "
                              "(`trepang record label`, or demonstrations flown by `trepang gaze demos`)?")
    return runs


def load_datasets(roots: list[Path | str], features: bool = True) -> tuple[list[Run], float, dict]:
    """The runs of several exported datasets (demonstrations recorded apart: calm ones, pushed
    ones, a pilot's own), each keeping its own train / test split; (runs, their common fps, the
    features' model). Datasets at different rates, or whose features another gaze model made,
    cannot be mixed: the LSTM's steps and inputs would mean different things."""
    runs: list[Run] = []
    rates, models = set(), {}
    for root in roots:
        rates.add(float(ds.read_info(root).get("fps", 33.0)))
        runs += load_runs(root, features)
        if features:
            info = ds.read_features_info(root, ds.GAZE_FEATURES_KEY)
            models[str(root)] = {k: info.get(k) for k in ("model", "kind", "checkpoint_sha256", "size")}
    if len(rates) > 1:
        raise ds.DatasetError(f"the datasets are at different rates {sorted(rates)}: export them at one --fps")
    if len({m["checkpoint_sha256"] for m in models.values()}) > 1:
        raise ds.DatasetError("the datasets' features come from different gaze models: run `trepang encoder "
                              "features` on each with the same --model")
    return runs, rates.pop(), next(iter(models.values()), {})


def split_runs(runs: list[Run]) -> tuple[list[Run], list[Run]]:
    train = [r for r in runs if r.split != "test"]
    test = [r for r in runs if r.split == "test"]
    if not train:
        raise ds.DatasetError("no training runs: export with training episodes")
    return train, test


def windows(lengths: list[int], sequence: int, offset: int) -> list[tuple[int, int, int]]:
    """(run, start, end) windows of at most ``sequence`` steps covering each run once: the
    first ends at ``offset`` (when > 0), then every ``sequence`` steps; a window shorter than
    ``sequence`` is padded (and masked) by :func:`pad_windows`."""
    out = []
    for r, n in enumerate(lengths):
        cuts = [0] + list(range(offset % sequence or sequence, n, sequence)) + [n]
        out += [(r, a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    return out


def pad_windows(arrays: list[np.ndarray], spans: list[tuple[int, int, int]], sequence: int) -> tuple[np.ndarray, np.ndarray]:
    """Stack the windows of per-run arrays into B x sequence x ... with the mask of real steps."""
    first = arrays[spans[0][0]]
    out = np.zeros((len(spans), sequence) + first.shape[1:], first.dtype)
    mask = np.zeros((len(spans), sequence), bool)
    for i, (r, a, b) in enumerate(spans):
        out[i, :b - a] = arrays[r][a:b]
        mask[i, :b - a] = True
    return out, mask


def balanced_decision_mask(decisions: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    """Per run, which steps count in the decision loss: all of the rarer class, as many of the
    other drawn at random (paper 000's random down-sampling)."""
    flat = np.concatenate(decisions)
    counts = np.bincount(flat, minlength=2)
    keep = np.ones(len(flat), bool)
    if counts.min() > 0:
        major = int(np.argmax(counts))
        idx = np.flatnonzero(flat == major)
        drop = rng.choice(idx, size=len(idx) - int(counts.min()), replace=False)
        keep[drop] = False
    return np.split(keep, np.cumsum([len(d) for d in decisions])[:-1])


def policy_inputs(run: Run, depth: DepthRange) -> np.ndarray:
    """The gaze policy's T x 513 input: features, then the normalised depth (paper 000's 512 + 1)."""
    if run.features is None:
        raise ValueError("the run was loaded without features")
    return np.concatenate([run.features, depth.normalise(run.depth_m)[:, None]], axis=1).astype(np.float32)


def fit_targets(train: list[Run], clusters: int = 5, seed: int = 0) -> CommandClasses:
    return CommandClasses.fit(np.concatenate([r.action for r in train]), clusters, seed)


def load_images(run: Run, size: int) -> np.ndarray:
    """The run's camera frames resized to size x size, T x 3 x S x S uint8 (a frame that repeats
    the previous camera image is decoded once)."""
    import cv2

    from shared.jpeg import decode_image

    out = np.zeros((len(run), 3, size, size), np.uint8)
    last_stamp, last = None, None
    for i, path in enumerate(run.image_paths):
        stamp = None if run.image_stamps is None else int(run.image_stamps[i])
        if last is None or stamp is None or stamp != last_stamp:
            try:
                image = decode_image(Path(path).read_bytes(), order="rgb")
            except (OSError, ValueError) as exc:
                raise ds.DatasetError(f"frame {path}: {exc}") from exc
            last = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
        out[i], last_stamp = last, stamp
    return out
