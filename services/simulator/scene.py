"""The seabed scene: a net cage (paper 002's URPC field trial) with organisms and distractors.

Paper 002 (sec. V): the URPC organisers "constructed a 15m x 15m (length x width) net cage
in the offshore pasture field and laid a great number of sea organisms such as sea
cucumbers, sea urchins and scallops". We build that scene from a seed:

* a flat seabed at ``floor_depth_m`` (uniform in 4-8 m when not given) inside a square
  cage of ``cage_size_m`` (15 m); the origin of the NED frame is the cage centre at the
  surface, so x north, y east, z depth;
* organisms at real sizes — sea cucumber 10-25 cm long (about a third as wide), sea
  urchin 5-10 cm across the spines, scallop 6-12 cm — with random heading, a random
  buried fraction (0-60 % hidden in the sand, URPC images show many half-buried) and
  clustered placement (organisms are laid in patches, not uniformly);
* distractors that confuse a detector the way paper 002 says the habitat does ("the
  shape and color features of sea organism are very genetic to their environment such
  as sea grass and rock"): rocks, empty shells, sea-grass tufts, some lying over
  organisms (occlusion).

The same seed gives the same scene: everything here draws from one generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LABELS = ("sea_cucumber", "sea_urchin", "scallop")
# (min length, max length) in m, width / length, height / length
ORGANISM_SIZES = {
    "sea_cucumber": ((0.10, 0.25), 0.35, 0.30),
    "sea_urchin": ((0.05, 0.10), 1.0, 0.50),
    "scallop": ((0.06, 0.12), 0.90, 0.25),
}


@dataclass
class SceneConfig:
    cage_size_m: float = 15.0
    floor_depth_m: float | None = None       # None: uniform in 4..8 m
    organism_density_per_m2: float = 0.35
    class_weights: tuple[float, float, float] = (0.45, 0.30, 0.25)
    size_scale: float = 1.0                  # domain randomisation of organism size
    rock_density_per_m2: float = 0.8
    shell_density_per_m2: float = 1.5
    grass_density_per_m2: float = 0.5
    max_buried: float = 0.6
    patches: int = 12                        # organisms cluster around this many patch centres


@dataclass
class Organisms:
    """Structure-of-arrays of the organisms (fast vectorised capture and projection)."""

    label_index: np.ndarray   # int
    position: np.ndarray      # (n, 2) north, east on the floor, m
    yaw: np.ndarray           # rad
    length: np.ndarray        # m
    width: np.ndarray         # m
    height: np.ndarray        # m
    buried: np.ndarray        # fraction hidden in the sand
    occluded: np.ndarray      # fraction covered by distractors (set when the texture is drawn)
    object_id: np.ndarray     # int, stable ids
    alive: np.ndarray         # bool, False once captured

    @property
    def labels(self) -> list[str]:
        return [LABELS[i] for i in self.label_index]

    def __len__(self) -> int:
        return len(self.label_index)


@dataclass
class Distractors:
    kind: np.ndarray          # 0 rock, 1 shell, 2 grass
    position: np.ndarray      # (n, 2)
    size: np.ndarray          # m
    yaw: np.ndarray


@dataclass
class Scene:
    config: SceneConfig
    floor_depth_m: float
    organisms: Organisms
    distractors: Distractors
    sand_color: np.ndarray    # BGR albedo 0..1
    seed: int

    @property
    def half_size(self) -> float:
        return self.config.cage_size_m / 2.0

    def remaining(self) -> int:
        return int(self.organisms.alive.sum())


def _clustered_points(rng: np.random.Generator, n: int, half: float, patches: int) -> np.ndarray:
    if n == 0:
        return np.zeros((0, 2))
    margin = 0.3
    centres = rng.uniform(-half + 1.0, half - 1.0, size=(max(1, patches), 2))
    which = rng.integers(0, len(centres), size=n)
    spread = rng.uniform(0.4, 1.5, size=len(centres))
    pts = centres[which] + rng.standard_normal((n, 2)) * spread[which, None]
    # a third scattered uniformly, so no part of the cage is empty
    scattered = rng.random(n) < 0.33
    pts[scattered] = rng.uniform(-half + margin, half - margin, size=(int(scattered.sum()), 2))
    return np.clip(pts, -half + margin, half - margin)


def generate_scene(seed: int, config: SceneConfig | None = None, rng: np.random.Generator | None = None) -> Scene:
    config = config or SceneConfig()
    rng = rng or np.random.default_rng(np.random.SeedSequence([seed, 1]))
    half = config.cage_size_m / 2.0
    floor = config.floor_depth_m if config.floor_depth_m is not None else float(rng.uniform(4.0, 8.0))
    area = config.cage_size_m ** 2
    n = int(rng.poisson(config.organism_density_per_m2 * area))
    weights = np.asarray(config.class_weights, float)
    label_index = rng.choice(len(LABELS), size=n, p=weights / weights.sum())
    length = np.empty(n)
    width = np.empty(n)
    height = np.empty(n)
    for i, label in enumerate(LABELS):
        mask = label_index == i
        (lo, hi), w_ratio, h_ratio = ORGANISM_SIZES[label]
        length[mask] = rng.uniform(lo, hi, size=int(mask.sum())) * config.size_scale
        width[mask] = length[mask] * w_ratio * rng.uniform(0.85, 1.15, size=int(mask.sum()))
        height[mask] = length[mask] * h_ratio
    organisms = Organisms(
        label_index=label_index.astype(int),
        position=_clustered_points(rng, n, half, config.patches),
        yaw=rng.uniform(-np.pi, np.pi, size=n),
        length=length, width=width, height=height,
        buried=rng.uniform(0.0, config.max_buried, size=n) * (rng.random(n) < 0.6),
        occluded=np.zeros(n),
        object_id=np.arange(1, n + 1),
        alive=np.ones(n, dtype=bool),
    )
    counts = [int(rng.poisson(d * area)) for d in
              (config.rock_density_per_m2, config.shell_density_per_m2, config.grass_density_per_m2)]
    kind = np.concatenate([np.full(c, k) for k, c in enumerate(counts)]).astype(int)
    total = len(kind)
    size = np.where(kind == 0, rng.uniform(0.05, 0.45, total),
                    np.where(kind == 1, rng.uniform(0.02, 0.06, total), rng.uniform(0.15, 0.45, total)))
    distractors = Distractors(kind=kind, position=rng.uniform(-half, half, size=(total, 2)), size=size,
                              yaw=rng.uniform(-np.pi, np.pi, total))
    sand = np.array([0.45, 0.55, 0.60]) * rng.uniform(0.8, 1.1) + rng.uniform(-0.05, 0.05, 3)
    return Scene(config=config, floor_depth_m=floor, organisms=organisms, distractors=distractors,
                 sand_color=np.clip(sand, 0.1, 0.9), seed=seed)
