"""A simulated ROV pilot's eyes watching the camera picture, as a 90 Hz screen eye tracker sees them.

Feed it what the picture shows (``observe``: the organisms' boxes, and the one the vehicle is
approaching) and ask for the samples up to a time (``advance``). The eye alternates fixations and
saccades: while approaching it mostly fixates the attended organism (near the box centre, a fresh
scatter inside the box each fixation) and follows it as it moves; while searching it scans the
picture (centre-biased, visible organisms drawing the eye); now and then it glances elsewhere (the
HUD corners, the picture's edges, the screen beside the picture). Fixations carry drift, tremor and
microsaccades; saccades follow the main sequence with a smooth velocity profile; blinks and
tracking losses make invalid samples; the tracker adds a per-session calibration offset and noise.
Every sample comes with its OperatorTruth. Figures and sources: docs/gaze_tracker.md (the simulated operator).

Deterministic: the same seed and the same sequence of observe/advance calls give the same samples
(how an advance is split into calls does not matter).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from services.gaze_tracker.operator_model import (ViewingGeometry, amplitude_prior, fixation_duration_ms,
                                                  minimum_jerk, saccade_duration_ms)
from services.gaze_tracker.samples import RawSample

COORD_MIN, COORD_MAX = -0.5, 1.5  # what GazeSample and GazeTruth accept
HUD_CORNERS = {"hud_top_left": (0.06, 0.06), "hud_top_right": (0.94, 0.06),
               "hud_bottom_left": (0.06, 0.94), "hud_bottom_right": (0.94, 0.94)}


@dataclass
class SceneTarget:
    """An organism in the picture: normalised box centre and size."""

    object_id: int
    label: str
    u: float
    v: float
    w: float
    h: float

    @property
    def visible(self) -> bool:
        return 0.0 <= self.u <= 1.0 and 0.0 <= self.v <= 1.0


@dataclass
class OperatorScene:
    """What the picture shows at ``t_ns``; ``attending_id`` is the organism being approached."""

    t_ns: int
    targets: list[SceneTarget]
    attending_id: int | None = None


@dataclass
class OperatorTruth:
    """What the eye really did at a sample: looking_at organism|scan|elsewhere|saccade|blink|lost,
    the true point (no calibration offset, no tracker noise), the organism's id and label."""

    looking_at: str
    u: float
    v: float
    object_id: int | None = None
    label: str = ""


@dataclass
class OperatorSettings:
    seed: int = 0
    rate_hz: float = 90.0
    geometry: ViewingGeometry = field(default_factory=ViewingGeometry)
    # Fixation durations: log-normal, median 270 ms (mean ~300 ms), clipped.
    fixation_median_ms: float = 270.0
    fixation_sigma_log: float = 0.45
    fixation_min_ms: float = 80.0
    fixation_max_ms: float = 1500.0
    # Where the next fixation goes (probabilities of the available choices, renormalised).
    approach_on_target: float = 0.85
    approach_other_organism: float = 0.04
    search_on_organism: float = 0.35
    elsewhere: float = 0.06
    box_scatter: float = 0.18  # sd of a fixation's offset from the box centre, in box sizes
    centre_bias_sd: tuple[float, float] = (0.22, 0.20)  # scan points around the picture centre
    amplitude_shape: float = 2.0  # gamma prior on saccade amplitude
    amplitude_scale_deg: float = 1.5
    scan_candidates: int = 40
    # Saccades: the main sequence.
    main_sequence_slope_ms_per_deg: float = 2.2
    main_sequence_intercept_ms: float = 21.0
    # Fixational eye movements and target following.
    drift_diffusion_arcmin2_s: float = 40.0
    tremor_arcmin: float = 0.5
    microsaccade_rate_hz: float = 1.2
    microsaccade_median_deg: float = 0.3
    pursuit_time_constant_s: float = 0.08
    # The tracker.
    precision_rms_deg: float = 0.3  # RMS of sample-to-sample distances
    calibration_offset_sigma_deg: float = 0.5  # per axis, drawn once per seed
    calibration_offset_max_deg: float = 1.0  # a worse validation would be recalibrated
    blink_rate_per_min: float = 17.0
    blink_min_ms: float = 100.0
    blink_max_ms: float = 300.0
    loss_rate_per_min: float = 0.5
    loss_median_s: float = 0.6
    loss_max_s: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 2000.0):
            raise ValueError(f"rate_hz must be 1..2000, got {self.rate_hz!r}")
        for name in ("approach_on_target", "approach_other_organism", "search_on_organism", "elsewhere"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a probability (0..1), got {getattr(self, name)!r}")
        if self.approach_on_target + self.approach_other_organism + self.elsewhere > 1.0:
            raise ValueError("approach_on_target + approach_other_organism + elsewhere must not exceed 1")
        if self.search_on_organism + self.elsewhere > 1.0:
            raise ValueError("search_on_organism + elsewhere must not exceed 1")
        if not 0 < self.fixation_min_ms <= self.fixation_median_ms <= self.fixation_max_ms:
            raise ValueError("fixation durations need 0 < min <= median <= max")
        if not 0 < self.blink_min_ms <= self.blink_max_ms:
            raise ValueError("blink durations need 0 < min <= max")
        for name in ("blink_rate_per_min", "loss_rate_per_min", "precision_rms_deg", "calibration_offset_sigma_deg",
                     "calibration_offset_max_deg",
                     "drift_diffusion_arcmin2_s", "tremor_arcmin", "microsaccade_rate_hz", "box_scatter"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {getattr(self, name)!r}")
        if self.scan_candidates < 1 or self.pursuit_time_constant_s <= 0 or self.loss_median_s <= 0:
            raise ValueError("scan_candidates, pursuit_time_constant_s and loss_median_s must be positive")


@dataclass
class _Fixation:
    looking_at: str  # organism | scan | elsewhere
    point: tuple[float, float]  # where it lands (for an organism: at planning time)
    object_id: int | None = None
    label: str = ""
    offset: tuple[float, float] = (0.0, 0.0)  # organism: from the box centre, in box sizes
    end_ns: int = 0


@dataclass
class _Saccade:
    start: np.ndarray
    end: np.ndarray
    start_ns: int
    duration_ns: int
    destination: _Fixation


class SimulatedOperator:
    def __init__(self, settings: OperatorSettings | None = None) -> None:
        self.settings = s = settings or OperatorSettings()
        self._rng = np.random.default_rng(s.seed)
        self._geometry = s.geometry
        self._per_deg = np.array(s.geometry.units_per_deg)
        # Drawn first, so it depends on the seed alone: the session's calibration error.
        offset_deg = self._rng.normal(0.0, s.calibration_offset_sigma_deg, 2)
        offset_deg *= min(1.0, s.calibration_offset_max_deg / max(float(np.hypot(*offset_deg)), 1e-12))
        self.calibration_offset_deg = offset_deg
        self.calibration_offset = offset_deg * self._per_deg
        self._noise_sd = s.precision_rms_deg / 2.0 * self._per_deg  # RMS-S2S of white noise is 2 sd
        self._period_ns = 1e9 / s.rate_hz
        self._scene: OperatorScene | None = None
        self._t0: int | None = None
        self._k = 0
        self._eye = np.array([0.5, 0.5])  # where the fixation holds the eye (follows the target)
        self._drift = np.zeros(2)
        self._fixation = _Fixation("scan", (0.5, 0.5))
        self._saccade: _Saccade | None = None
        self._blink_end_ns = self._loss_end_ns = -1
        self._next_blink_ns = self._next_loss_ns = 0
        self._last_measured = (0.5, 0.5)

    # -- the interface ---------------------------------------------------------------------------

    def observe(self, scene: OperatorScene) -> None:
        """The picture from ``scene.t_ns`` on (held until the next observe)."""
        _check_scene(scene)
        if self._scene is not None and scene.t_ns < self._scene.t_ns:
            raise ValueError(f"scene time went backwards: {scene.t_ns} after {self._scene.t_ns}")
        self._scene = scene
        if self._t0 is None:
            self._start(scene.t_ns)

    def advance(self, t_ns: int) -> list[tuple[RawSample, OperatorTruth]]:
        """Every sample (1 / rate_hz apart, from the first scene's time) up to and including t_ns."""
        if self._scene is None or self._t0 is None:
            raise RuntimeError("observe a scene before advancing the operator")
        out = []
        while (t := self._t0 + round(self._k * self._period_ns)) <= t_ns:
            out.append(self._step(t))
            self._k += 1
        return out

    # -- one sample ------------------------------------------------------------------------------

    def _start(self, t_ns: int) -> None:
        s = self.settings
        self._t0 = t_ns
        # The first look goes to the picture's centre (the central bias at scene onset).
        self._fixation.end_ns = t_ns + self._fixation_ns()
        self._next_blink_ns = t_ns + self._exponential_ns(s.blink_rate_per_min)
        self._next_loss_ns = t_ns + self._exponential_ns(s.loss_rate_per_min)

    def _step(self, t: int) -> tuple[RawSample, OperatorTruth]:
        self._update_episodes(t)
        eyes_busy = t < self._blink_end_ns or t < self._loss_end_ns
        if self._saccade is None and not eyes_busy and self._fixation_over(t):
            self._start_saccade(t)
        if self._saccade is not None and t >= self._saccade.start_ns + self._saccade.duration_ns:
            self._land(t)
        if self._saccade is not None:
            sac = self._saccade
            travelled = minimum_jerk((t - sac.start_ns) / sac.duration_ns)
            true = sac.start + (sac.end - sac.start) * travelled
            truth = OperatorTruth("saccade", *_clip_point(true), None, sac.destination.label)
        else:
            true = self._fixate()
            fx = self._fixation
            # a spot on the seabed is fixated like an organism but is seabed: "scan" in the truth
            looking_at = "scan" if fx.label == "seabed" else fx.looking_at
            truth = OperatorTruth(looking_at, *_clip_point(true), fx.object_id, fx.label)
        if t < self._loss_end_ns or t < self._blink_end_ns:
            looking_at = "lost" if t < self._loss_end_ns else "blink"
            return (RawSample(t, *self._last_measured, valid=False, confidence=0.0),
                    OperatorTruth(looking_at, truth.u, truth.v))
        measured = true + self.calibration_offset + self._rng.normal(0.0, 1.0, 2) * self._noise_sd
        self._last_measured = _clip_point(measured)
        return RawSample(t, *self._last_measured), truth

    def _update_episodes(self, t: int) -> None:
        """Blinks and tracking losses: Poisson onsets; a blink waits for the saccade in flight."""
        s = self.settings
        if t >= self._next_loss_ns and t >= self._blink_end_ns:
            duration_s = min(s.loss_max_s, s.loss_median_s * math.exp(0.5 * self._rng.standard_normal()))
            self._loss_end_ns = t + int(duration_s * 1e9)
            self._next_loss_ns = self._loss_end_ns + self._exponential_ns(s.loss_rate_per_min)
        if t >= self._next_blink_ns and self._saccade is None and t >= self._loss_end_ns:
            self._blink_end_ns = t + int(self._rng.uniform(s.blink_min_ms, s.blink_max_ms) * 1e6)
            self._next_blink_ns = self._blink_end_ns + self._exponential_ns(s.blink_rate_per_min)

    def _fixation_over(self, t: int) -> bool:
        fx = self._fixation
        return t >= fx.end_ns or (fx.looking_at == "organism" and self._target(fx.object_id) is None)

    def _fixate(self) -> np.ndarray:
        """The eye during a fixation: following its point (a moving organism's box), drifting, with
        tremor, and microsaccades that pull the drift back."""
        s = self.settings
        dt = 1.0 / s.rate_hz
        fx = self._fixation
        desired = np.array(fx.point)
        if fx.looking_at == "organism" and (target := self._target(fx.object_id)) is not None:
            desired = np.array(_box_point(target, fx.offset))
        self._eye += (desired - self._eye) * (1.0 - math.exp(-dt / s.pursuit_time_constant_s))
        drift_sd_deg = math.sqrt(2.0 * s.drift_diffusion_arcmin2_s / 3600.0 * dt)
        self._drift += self._rng.normal(0.0, drift_sd_deg, 2) * self._per_deg
        if self._rng.random() < s.microsaccade_rate_hz * dt:
            self._drift += self._microsaccade()
        tremor = self._rng.normal(0.0, s.tremor_arcmin / 60.0, 2) * self._per_deg
        return self._eye + self._drift + tremor

    def _microsaccade(self) -> np.ndarray:
        drift_deg = self._drift / self._per_deg
        size = float(np.hypot(*drift_deg))
        amplitude = self.settings.microsaccade_median_deg * math.exp(0.4 * self._rng.standard_normal())
        if size > 0.05:  # corrective: back towards the fixation point
            direction = -drift_deg / size
        else:
            angle = self._rng.uniform(0.0, 2.0 * math.pi)
            direction = np.array([math.cos(angle), math.sin(angle)])
        return direction * amplitude * self._per_deg

    def _start_saccade(self, t: int) -> None:
        s = self.settings
        start = self._eye + self._drift
        destination = self._plan(tuple(start))
        amplitude = self._geometry.angle_deg(tuple(start), destination.point)
        duration_ms = saccade_duration_ms(amplitude, s.main_sequence_slope_ms_per_deg, s.main_sequence_intercept_ms)
        self._saccade = _Saccade(start, np.array(destination.point), t, int(duration_ms * 1e6), destination)

    def _land(self, t: int) -> None:
        sac = self._saccade
        self._saccade = None
        self._fixation = sac.destination
        self._fixation.end_ns = t + self._fixation_ns()
        self._eye = sac.end.copy()
        self._drift = np.zeros(2)

    # -- where the eye goes next -----------------------------------------------------------------

    def _plan(self, start: tuple[float, float]) -> _Fixation:
        s = self.settings
        visible = [t for t in self._scene.targets if t.visible]
        attended = next((t for t in visible if t.object_id == self._scene.attending_id), None)
        others = [t for t in visible if t is not attended]
        if attended is not None:
            choices = [(s.approach_on_target, lambda: self._on_organism(attended)),
                       (s.approach_other_organism if others else 0.0, lambda: self._pick_organism(others, start)),
                       (s.elsewhere, self._elsewhere),
                       (1.0 - s.approach_on_target - s.approach_other_organism - s.elsewhere,
                        lambda: self._scan(start))]
        else:
            choices = [(s.search_on_organism if visible else 0.0, lambda: self._pick_organism(visible, start)),
                       (s.elsewhere, self._elsewhere),
                       (1.0 - s.search_on_organism - s.elsewhere, lambda: self._scan(start))]
        weights = np.array([w for w, _ in choices])
        if weights.sum() <= 0:
            return self._scan(start)
        pick = self._rng.choice(len(choices), p=weights / weights.sum())
        return choices[pick][1]()

    def _on_organism(self, target: SceneTarget) -> _Fixation:
        offset = tuple(np.clip(self._rng.normal(0.0, self.settings.box_scatter, 2), -0.4, 0.4))
        return _Fixation("organism", _box_point(target, offset), target.object_id, target.label, offset)

    def _pick_organism(self, targets: list[SceneTarget], start: tuple[float, float]) -> _Fixation:
        """Bigger organisms and ones at a likely saccade distance draw the eye; the one just
        looked at less so (inhibition of return)."""
        s = self.settings
        amplitudes = np.array([self._geometry.angle_deg(start, (t.u, t.v)) for t in targets])
        weights = amplitude_prior(amplitudes, s.amplitude_shape, s.amplitude_scale_deg)
        weights *= np.sqrt([max(t.w * t.h, 1e-6) for t in targets])
        weights *= [0.3 if t.object_id == self._fixation.object_id else 1.0 for t in targets]
        weights += 1e-12
        return self._on_organism(targets[self._rng.choice(len(targets), p=weights / weights.sum())])

    def _scan(self, start: tuple[float, float]) -> _Fixation:
        s = self.settings
        candidates = np.clip(self._rng.normal((0.5, 0.5), s.centre_bias_sd, (s.scan_candidates, 2)), 0.02, 0.98)
        amplitudes = np.array([self._geometry.angle_deg(start, tuple(c)) for c in candidates])
        weights = amplitude_prior(amplitudes, s.amplitude_shape, s.amplitude_scale_deg) + 1e-12
        point = candidates[self._rng.choice(len(candidates), p=weights / weights.sum())]
        return _Fixation("scan", (float(point[0]), float(point[1])), label="scan")

    def _elsewhere(self) -> _Fixation:
        """A glance off the organisms and the scene: a HUD corner, a picture edge, the screen beside
        the picture (when the picture does not fill the screen)."""
        margin_u, margin_v = self._geometry.margins
        kinds = ["hud", "edge"] + (["margin"] if max(margin_u, margin_v) > 0.01 else [])
        kind = kinds[self._rng.choice(len(kinds), p=_normalised([0.5, 0.3, 0.2][:len(kinds)]))]
        if kind == "hud":
            label = list(HUD_CORNERS)[self._rng.integers(len(HUD_CORNERS))]
            return _Fixation("elsewhere", HUD_CORNERS[label], label=label)
        along, side = float(self._rng.uniform(0.05, 0.95)), int(self._rng.integers(2))
        if kind == "edge":
            point = (along, (0.03, 0.97)[side]) if self._rng.random() < 0.5 else ((0.03, 0.97)[side], along)
            return _Fixation("elsewhere", point, label="edge")
        if margin_u >= margin_v:
            point = ((-margin_u / 2, 1.0 + margin_u / 2)[side], along)
        else:
            point = (along, (-margin_v / 2, 1.0 + margin_v / 2)[side])
        return _Fixation("elsewhere", point, label="margin")

    # -- helpers ---------------------------------------------------------------------------------

    def _target(self, object_id: int | None) -> SceneTarget | None:
        return next((t for t in self._scene.targets if t.object_id == object_id and t.visible), None)

    def _fixation_ns(self) -> int:
        s = self.settings
        return int(fixation_duration_ms(self._rng, s.fixation_median_ms, s.fixation_sigma_log, s.fixation_min_ms,
                                        s.fixation_max_ms) * 1e6)

    def _exponential_ns(self, rate_per_min: float) -> int:
        if rate_per_min <= 0:
            return 2**62
        return int(self._rng.exponential(60.0 / rate_per_min) * 1e9)


def _check_scene(scene: OperatorScene) -> None:
    if not isinstance(scene.t_ns, int) or scene.t_ns < 0:
        raise ValueError(f"scene t_ns must be a non-negative int (host clock ns), got {scene.t_ns!r}")
    for target in scene.targets:
        values = (target.u, target.v, target.w, target.h)
        if not all(math.isfinite(x) for x in values) or target.w <= 0 or target.h <= 0:
            raise ValueError(f"scene target {target.object_id}: box needs finite centre and positive size, "
                             f"got u={target.u} v={target.v} w={target.w} h={target.h}")


def _box_point(target: SceneTarget, offset: tuple[float, float]) -> tuple[float, float]:
    """A point of the box (offset in box sizes from its centre), kept on the picture."""
    return (min(1.0, max(0.0, target.u + offset[0] * target.w)),
            min(1.0, max(0.0, target.v + offset[1] * target.h)))


def _clip_point(p) -> tuple[float, float]:
    return (min(COORD_MAX, max(COORD_MIN, float(p[0]))), min(COORD_MAX, max(COORD_MIN, float(p[1]))))


def _normalised(weights: list[float]) -> np.ndarray:
    w = np.asarray(weights, dtype=float)
    return w / w.sum()


# -- evaluation: eye-movement statistics from the truth, and a scripted dive -----------------------

@dataclass
class EyeMovementStatistics:
    fixation_ms: np.ndarray  # each fixation between two saccades (blinks inside count)
    saccade_deg: np.ndarray  # each saccade's amplitude, from the true points either side
    saccade_ms: np.ndarray  # each saccade's duration, in whole samples


def eye_movement_statistics(truths: list[OperatorTruth], rate_hz: float,
                            geometry: ViewingGeometry) -> EyeMovementStatistics:
    """Fixation durations and saccade amplitudes measured from the truth samples alone: runs of
    saccade samples are saccades, the runs between them fixations (the first and last are partial)."""
    period_ms = 1000.0 / rate_hz
    runs: list[tuple[bool, int, int]] = []  # (is_saccade, first index, count)
    for i, truth in enumerate(truths):
        is_saccade = truth.looking_at == "saccade"
        if runs and runs[-1][0] == is_saccade:
            runs[-1] = (is_saccade, runs[-1][1], runs[-1][2] + 1)
        else:
            runs.append((is_saccade, i, 1))
    fixations, amplitudes, durations = [], [], []
    for j, (is_saccade, first, count) in enumerate(runs):
        if is_saccade and 0 < first and first + count < len(truths):
            before, after = truths[first - 1], truths[first + count]
            amplitudes.append(geometry.angle_deg((before.u, before.v), (after.u, after.v)))
            durations.append(count * period_ms)
        elif not is_saccade and 0 < j < len(runs) - 1:
            fixations.append(count * period_ms)
    return EyeMovementStatistics(np.array(fixations), np.array(amplitudes), np.array(durations))


# The organisms of the scripted scenes: the simulator's three (its labels, as the detector names them).
ORGANISM_LABELS = ("sea_cucumber", "sea_urchin", "scallop")


def scripted_scenes(seed: int, duration_s: float, frame_hz: float = 30.0, start_ns: int = 0) -> Iterator[OperatorScene]:
    """A synthetic dive, one scene per camera frame: searching (organisms drifting across the
    picture as the vehicle turns), then approaching one of them (it centres and grows), then
    capturing it (it leaves through the picture's bottom), again and again."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / frame_hz
    organisms: dict[int, list[float]] = {}  # id -> [u, v, vel_u, vel_v, size, label index]
    next_id, phase, phase_left, attending = 1, "search", float(rng.uniform(6, 15)), None
    for k in range(int(duration_s * frame_hz)):
        if phase == "search" and (len(organisms) < 3 and rng.random() < 0.3 * dt or not organisms):
            side = rng.choice([-1.0, 1.0])
            organisms[next_id] = [0.5 - 0.55 * side, float(rng.uniform(0.2, 0.8)),  # enters at a side
                                  side * float(rng.uniform(0.03, 0.1)), float(rng.normal(0, 0.01)),
                                  float(rng.uniform(0.04, 0.08)), int(rng.integers(len(ORGANISM_LABELS)))]
            next_id += 1
        phase_left -= dt
        if phase == "search" and phase_left <= 0:
            visible = [i for i, o in organisms.items() if 0.1 < o[0] < 0.9]
            if visible:
                phase, phase_left, attending = "approach", float(rng.uniform(10, 25)), visible[0]
        elif phase == "approach":
            o = organisms[attending]
            o[2], o[3] = (0.5 - o[0]) * 0.5, (0.6 - o[1]) * 0.5  # the pilot centres it
            o[4] = min(0.3, o[4] * math.exp(0.08 * dt))  # and it grows as the vehicle closes
            if phase_left <= 0:
                phase, o[2], o[3] = "capture", 0.0, 0.4
        elif phase == "capture" and organisms[attending][1] - organisms[attending][4] / 2 > 1.0:
            del organisms[attending]
            phase, phase_left, attending = "search", float(rng.uniform(6, 15)), None
        for oid in [i for i, o in organisms.items() if not -0.3 < o[0] < 1.3 and i != attending]:
            del organisms[oid]
        for o in organisms.values():
            o[0] += o[2] * dt
            o[1] += o[3] * dt
        targets = [SceneTarget(i, ORGANISM_LABELS[o[5]], o[0], o[1], o[4], o[4] * 0.75) for i, o in organisms.items()]
        yield OperatorScene(start_ns + int(round(k * dt * 1e9)), targets, attending)
