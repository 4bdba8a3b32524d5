"""Paper 000's discretisation of the joystick (sec. II.B, Fig. 4): per axis a 5-component
Gaussian mixture fitted on the training demonstrations; the manoeuvre model classifies the
4-axis command into the 5^4 = 625 combinations of the axes' clusters.

The mixtures are scikit-learn's :class:`~sklearn.mixture.GaussianMixture` (EM, seeded). Each
axis' components are sorted by their mean, so class ``k`` of an axis is its ``k``-th lowest
command, and a class index is the axes' cluster indices in base 5, surge first
(surge, sway, heave, yaw: the stack's axis order). The command a class stands for is its
clusters' means. An axis the demonstrations hardly move (the scripted pilot never sways)
still gets five components, most of them on one value: EM with ``reg_covar`` keeps them finite.

Saved as plain numbers (:meth:`AxisClusters.to_dict`): means, variances and weights per axis,
enough to classify and to decode without scikit-learn at run time.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

AXES = ("surge", "sway", "heave", "yaw")
CLUSTERS = 5


@dataclass(frozen=True)
class AxisClusters:
    """One axis' 1-D mixture: components sorted by mean."""

    means: np.ndarray       # (k,)
    variances: np.ndarray   # (k,)
    weights: np.ndarray     # (k,)

    def classify(self, values: np.ndarray) -> np.ndarray:
        """The most probable component of each value (the mixture's posterior arg-max)."""
        x = np.asarray(values, np.float64).reshape(-1, 1)
        log_p = np.log(self.weights) - 0.5 * np.log(2 * np.pi * self.variances) \
            - (x - self.means) ** 2 / (2 * self.variances)
        return np.argmax(log_p, axis=1)

    def to_dict(self) -> dict:
        return {"means": self.means.tolist(), "variances": self.variances.tolist(), "weights": self.weights.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "AxisClusters":
        return cls(np.asarray(d["means"], float), np.asarray(d["variances"], float), np.asarray(d["weights"], float))


def fit_axis(values: np.ndarray, clusters: int = CLUSTERS, seed: int = 0) -> AxisClusters:
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    x = np.asarray(values, np.float64).reshape(-1, 1)
    if len(x) < clusters:
        raise ValueError(f"{len(x)} commands cannot make {clusters} clusters: record more demonstrations")
    with warnings.catch_warnings():
        # An axis with fewer distinct values than clusters (a pilot that never sways) is expected
        # and handled by reg_covar; scikit-learn's warning about it would only alarm the user.
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm = GaussianMixture(clusters, covariance_type="diag", reg_covar=1e-4, random_state=seed, n_init=2).fit(x)
    order = np.argsort(gmm.means_[:, 0])
    return AxisClusters(gmm.means_[order, 0], gmm.covariances_[order, 0], gmm.weights_[order])


@dataclass(frozen=True)
class CommandClasses:
    """The 625-class table of the manoeuvre model: four axes' clusters."""

    axes: tuple[AxisClusters, ...]

    @property
    def count(self) -> int:
        return int(np.prod([len(a.means) for a in self.axes]))

    @classmethod
    def fit(cls, actions: np.ndarray, clusters: int = CLUSTERS, seed: int = 0) -> "CommandClasses":
        """Fit on the training demonstrations' commands, N x 4 (surge, sway, heave, yaw)."""
        actions = np.asarray(actions, np.float64)
        if actions.ndim != 2 or actions.shape[1] != len(AXES):
            raise ValueError(f"commands must be N x {len(AXES)} ({', '.join(AXES)}), not {actions.shape}")
        return cls(tuple(fit_axis(actions[:, i], clusters, seed) for i in range(len(AXES))))

    def axis_classes(self, actions: np.ndarray) -> np.ndarray:
        """N x 4 cluster index per axis."""
        actions = np.asarray(actions, np.float64).reshape(-1, len(AXES))
        return np.stack([a.classify(actions[:, i]) for i, a in enumerate(self.axes)], axis=1)

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """N commands -> N class indices in [0, count)."""
        return self.join(self.axis_classes(actions))

    def join(self, axis_classes: np.ndarray) -> np.ndarray:
        index = np.zeros(len(axis_classes), np.int64)
        for i, a in enumerate(self.axes):
            index = index * len(a.means) + axis_classes[:, i]
        return index

    def split(self, classes: np.ndarray) -> np.ndarray:
        """N class indices -> N x 4 cluster index per axis."""
        rest = np.asarray(classes, np.int64).reshape(-1).copy()
        out = np.zeros((len(rest), len(self.axes)), np.int64)
        for i in range(len(self.axes) - 1, -1, -1):
            k = len(self.axes[i].means)
            out[:, i], rest = rest % k, rest // k
        return out

    def decode(self, classes: np.ndarray) -> np.ndarray:
        """N class indices -> N x 4 commands (the clusters' means), clipped to [-1, 1]."""
        per_axis = self.split(classes)
        commands = np.stack([a.means[per_axis[:, i]] for i, a in enumerate(self.axes)], axis=1)
        return np.clip(commands, -1.0, 1.0)

    def table(self) -> list[dict]:
        """Every class with its command: the class <-> command table."""
        commands = self.decode(np.arange(self.count))
        return [{"class": int(c), **{name: round(float(v), 4) for name, v in zip(AXES, commands[c])}}
                for c in range(self.count)]

    def to_dict(self) -> dict:
        return {"axes": list(AXES), "clusters": [a.to_dict() for a in self.axes]}

    @classmethod
    def from_dict(cls, d: dict) -> "CommandClasses":
        if list(d.get("axes", [])) != list(AXES):
            raise ValueError(f"class table axes {d.get('axes')} are not {list(AXES)}")
        return cls(tuple(AxisClusters.from_dict(a) for a in d["clusters"]))


def plot_clusters(actions: np.ndarray, classes: CommandClasses, path) -> None:
    """Fig. 4: each axis' commands coloured by cluster, with the mixture's components."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    actions = np.asarray(actions, float)
    per_axis = classes.axis_classes(actions)
    fig, axs = plt.subplots(1, len(AXES), figsize=(4 * len(AXES), 3.2))
    grid = np.linspace(-1, 1, 400)
    for i, (ax, name, clusters) in enumerate(zip(axs, AXES, classes.axes)):
        for k in range(len(clusters.means)):
            sel = per_axis[:, i] == k
            jitter = np.random.default_rng(k).uniform(0, 1, sel.sum())
            ax.scatter(actions[sel, i], jitter, s=3, alpha=0.4, label=f"{k}: {clusters.means[k]:+.2f}")
            density = clusters.weights[k] * np.exp(-(grid - clusters.means[k]) ** 2 / (2 * clusters.variances[k])) \
                / np.sqrt(2 * np.pi * clusters.variances[k])
            ax.plot(grid, density / max(1e-9, density.max()) * 0.9 + 1.05, lw=1)
        ax.set_title(f"{name} ({len(actions)} commands)")
        ax.set_xlim(-1.05, 1.05)
        ax.set_yticks([])
        ax.set_xlabel("stick")
        ax.legend(fontsize=6, loc="lower left")
    fig.suptitle("Joystick commands discretised by a 5-component GMM per axis (paper 000 Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
