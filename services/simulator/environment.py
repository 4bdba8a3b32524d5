"""Disturbances: water current and impulsive pushes (the rod pushes of paper 000).

* **Current** — a constant NED velocity plus a slow first-order Gauss-Markov random walk
  (Fossen 2021, sec. 8.3: ``V_c_dot + mu V_c = w``), horizontal only: a net cage in a
  sheltered bay has tidal drift, not vertical flow.
* **Pushes** — paper 000 (sec. III) disturbs the ROV "with a rigid rod manually ... at random
  directions" in 10 % of its demonstrations. We model a push as a force pulse of
  ``push_force_n`` newtons lasting ``push_duration_s`` in a random, mostly horizontal
  direction, applied at a random point of the frame (so it also yaws the vehicle),
  arriving as a Poisson process of rate ``push_rate_per_min``. The paper gives no force;
  40 N over 0.3 s (12 N s, about 0.4 m/s of velocity change) is a firm shove by hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class CurrentConfig:
    mean_ned: tuple[float, float, float] = (0.04, 0.02, 0.0)   # m/s
    walk_sigma: float = 0.01      # m/s / sqrt(s), random-walk intensity
    walk_time_constant_s: float = 60.0
    max_speed: float = 0.25


@dataclass
class PushConfig:
    rate_per_min: float = 2.0
    force_n: float = 40.0
    duration_s: float = 0.3
    vertical_fraction: float = 0.25   # share of the push along the vertical


class Current:
    def __init__(self, config: CurrentConfig, rng: np.random.Generator, enabled: bool = True) -> None:
        self.config = config
        self.rng = rng
        self.enabled = enabled
        self.walk = np.zeros(3)

    def velocity(self) -> np.ndarray:
        if not self.enabled:
            return np.zeros(3)
        return np.array(self.config.mean_ned) + self.walk

    def step(self, h: float) -> None:
        if not self.enabled:
            return
        c = self.config
        noise = self.rng.standard_normal(2) * c.walk_sigma * math.sqrt(h)
        self.walk[:2] += -self.walk[:2] * (h / c.walk_time_constant_s) + noise
        speed = float(np.linalg.norm(self.walk[:2]))
        if speed > c.max_speed:
            self.walk[:2] *= c.max_speed / speed


class Pushes:
    """Poisson pushes; ``push(...)`` adds one at once (tests, scripted disturbances)."""

    def __init__(self, config: PushConfig, rng: np.random.Generator, enabled: bool = True) -> None:
        self.config = config
        self.rng = rng
        self.enabled = enabled
        self._active: list[tuple[float, np.ndarray]] = []   # (end time, NED wrench)
        self.count = 0

    def push(self, now_s: float, force_ned: np.ndarray, duration_s: float | None = None,
             moment_ned: np.ndarray | None = None) -> None:
        wrench = np.concatenate([np.asarray(force_ned, float), np.zeros(3) if moment_ned is None
                                 else np.asarray(moment_ned, float)])
        self._active.append((now_s + (duration_s or self.config.duration_s), wrench))
        self.count += 1

    def step(self, now_s: float, h: float) -> np.ndarray:
        c = self.config
        if self.enabled and c.rate_per_min > 0 and self.rng.random() < c.rate_per_min / 60.0 * h:
            azimuth = self.rng.uniform(0, 2 * math.pi)
            vertical = self.rng.uniform(-1, 1) * c.vertical_fraction
            direction = np.array([math.cos(azimuth), math.sin(azimuth), vertical])
            direction /= np.linalg.norm(direction)
            lever = self.rng.uniform(-0.2, 0.2)   # m off the CG: a rod seldom hits the centre
            force = c.force_n * direction
            self.push(now_s, force, moment_ned=np.array([0.0, 0.0, lever * c.force_n * 0.5]))
        self._active = [(end, w) for end, w in self._active if end > now_s]
        total = np.zeros(6)
        for _, w in self._active:
            total += w
        return total
