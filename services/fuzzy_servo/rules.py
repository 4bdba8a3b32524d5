"""Rule sets: the antecedent sets and rule consequents of the IT2 fuzzy servo, as a file.

A rule set is a versioned JSON document (:class:`RuleSet`, written atomically)
holding, per input, its universe and its Gaussian sets with uncertain mean
(centre, spread of the mean, sigma: eq. 10-11), and the singleton consequent of
every grid rule for every output (the ``a_i`` of eq. 13). ``trepang servo tune``
writes one; the service and ``trepang servo eval`` load one; the shipped
default is ``rules/default.json`` (the tuned set) beside the hand-written fixed
set :func:`fixed_rules`.

The inputs (paper 002, Fig. 12 and eq. 8) are the normalised image errors of the
selected target relative to the desired point of the image grid:

* ``e_x`` — horizontal pixel error / half the image width, + target right of
  the desired point: the orientation error ``e_theta`` of eq. 8, seen in the image;
* ``e_y`` — vertical pixel error / half the image height, + target below the
  desired point. For a camera looking forward and down at the seabed, a target
  far ahead sits high in the image and slides down toward the desired point as
  the vehicle closes in: ``e_y`` is the image form of the distance error ``e_d``.

Outputs: ``surge, sway, heave, yaw`` in [-1, 1] (Command axes). Five sets per
input give the 25 rules of the benchmark.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.fuzzy_servo.it2fls import IT2FLS
from shared.settings import VersionedSettings

OUTPUTS = ("surge", "sway", "heave", "yaw")
SETS = ("NB", "NS", "ZE", "PS", "PB")
DEFAULT_PATH = Path(__file__).with_name("rules") / "default.json"


class InputSets(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str
    universe: tuple[float, float] = (-1.0, 1.0)
    labels: list[str]
    centers: list[float]
    spreads: list[float] = Field(description="m2 - m1 of each set's uncertain mean (eq. 10)")
    sigmas: list[float] = Field(description="fixed standard deviation of each set (eq. 10)")

    @model_validator(mode="after")
    def _same_lengths(self) -> "InputSets":
        n = len(self.centers)
        if not (len(self.labels) == len(self.spreads) == len(self.sigmas) == n) or n == 0:
            raise ValueError(f"input {self.name}: labels, centers, spreads and sigmas must have one entry per set")
        return self


class RuleSet(VersionedSettings):
    """An IT2 fuzzy servo rule base as stored on disk."""

    VERSION: ClassVar[int] = 1
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str = "fixed"
    inputs: list[InputSets]
    outputs: list[str] = Field(default_factory=lambda: list(OUTPUTS))
    consequents: list[list[float]] = Field(description="one row per grid rule (last input fastest), one column per output")
    provenance: dict = Field(default_factory=dict, description="how it was made: method, seed, episodes, fitness")

    @model_validator(mode="after")
    def _shape(self) -> "RuleSet":
        n_rules = int(np.prod([len(i.centers) for i in self.inputs]))
        if len(self.consequents) != n_rules or any(len(r) != len(self.outputs) for r in self.consequents):
            raise ValueError(f"consequents must be {n_rules} rows of {len(self.outputs)} values")
        if any(not -1.0 <= v <= 1.0 for r in self.consequents for v in r):
            raise ValueError("consequents must lie in [-1, 1] (they are thruster commands)")
        return self

    def build(self) -> IT2FLS:
        return IT2FLS([i.centers for i in self.inputs], [i.spreads for i in self.inputs],
                      [i.sigmas for i in self.inputs], np.array(self.consequents),
                      universe=[tuple(i.universe) for i in self.inputs])

    def with_consequents(self, consequents: np.ndarray, name: str, **provenance) -> "RuleSet":
        a = np.clip(np.asarray(consequents, float), -1.0, 1.0)
        return RuleSet(name=name, inputs=self.inputs, outputs=self.outputs,
                       consequents=[[round(float(v), 6) for v in row] for row in a],
                       provenance={"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **provenance})

    def consequent_array(self) -> np.ndarray:
        return np.array(self.consequents, dtype=float)

    @classmethod
    def default(cls) -> "RuleSet":
        """The shipped tuned rule set if present, else the fixed hand-written one."""
        if DEFAULT_PATH.exists():
            return cls.load(DEFAULT_PATH)
        return fixed_rules()

    @classmethod
    def load_or_default(cls, path: Path | None) -> "RuleSet":
        if path is None:
            return cls.default()
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"rule set {path} does not exist (make one with `trepang servo tune`)")
        try:
            return cls.load(path)
        except Exception as exc:
            raise ValueError(f"rule set {path} is not a valid rule set: {exc}") from exc


def standard_inputs(spread: float = 0.12, sigma: float = 0.22) -> list[InputSets]:
    centers = [-1.0, -0.5, 0.0, 0.5, 1.0]
    return [InputSets(name=name, labels=list(SETS), centers=centers, spreads=[spread] * 5, sigmas=[sigma] * 5)
            for name in ("e_x", "e_y")]


# The template's shape per output, as a function of the rule's set centres (cx, cy).
# Gains scale each output column; PSO (eq. 15-16) searches these four gains, one per DOF.
TEMPLATE_GAINS = np.array([0.8, 0.35, 0.8, 0.45])


def template_consequents(gains: np.ndarray | None = None) -> np.ndarray:
    """Hand-written rules ("fixed rules", paper Fig. 17): turn and slide toward the
    target, advance while it is above the desired point and back off when it is
    below, advance less while it is far off to the side, and come down as the
    target slides toward the desired point (the pipe must reach the seabed).

    ``gains`` (4,) scales the surge, sway, heave and yaw columns."""
    g = TEMPLATE_GAINS if gains is None else np.asarray(gains, float)
    centers = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    cx, cy = np.meshgrid(centers, centers, indexing="ij")
    cx, cy = cx.ravel(), cy.ravel()
    # concave in |e_y|: a target just above the desired point still gets a real push
    # (a small surge stalls against the current)
    surge = np.where(cy < 0, np.sqrt(np.maximum(-cy, 0.0)), -0.6 * cy) * (1.0 - 0.6 * np.abs(cx))
    sway = cx * np.clip(0.5 + cy, 0.0, 1.0)
    # heave: descent authority (the depth error of eq. 8 decides the direction, see
    # controller.CaptureController): full when the target is ahead and low enough
    # in the image that descending (which lifts it in the image) keeps it in view
    heave = -(1.0 - 0.7 * np.abs(cx)) * np.clip(1.25 + cy, 0.2, 1.0)
    yaw = cx * (1.0 - 0.3 * np.clip(cy, 0.0, 1.0))
    return np.clip(np.column_stack((surge, sway, heave, yaw)) * g, -1.0, 1.0)


def fixed_rules() -> RuleSet:
    return RuleSet(name="fixed", inputs=standard_inputs(), consequents=template_consequents().round(6).tolist(),
                   provenance={"method": "hand-written template (rules.template_consequents)"})
