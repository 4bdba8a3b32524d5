"""The capture controller: target selection, the capture state machine and the
steering policies (IT2 fuzzy, optionally learning; plain proportional IBVS).

Plain Python + numpy, no bus: ``service.py`` feeds it detections and telemetry,
``episodes.py`` feeds it the in-process simulator; both get the same behaviour.

Inputs (paper 002, section IV.A and Fig. 12):

* the selected target's detection: its centre's pixel error to the desired point
  of the :class:`~services.fuzzy_servo.image_grid.ImageGrid` (normalised, the
  fuzzy inputs ``e_x, e_y``), and its box size as a range cue;
* depth and heading from telemetry, roll for the learning reward; the position estimate and
  the altitude when the vehicle has them (a DVL): the search (``search.py``) plans with them;
* the errors of eq. 8 are reported: ``e_theta`` the bearing error to the desired
  ray, ``e_d`` the estimated range minus the absorption range.

Outputs: surge, sway, heave, yaw in [-1, 1] and the pump.

State machine (phases of :class:`~shared.schemas.ServoState`):

``search`` — no target: hold the search altitude and steer to the search's goal
(``search.SearchPlanner``): the nearest organism seen and not captured, else the lawn-mower's
next unsearched cell of the work area; dead-reckoned without a position estimate.
``approach`` — a target is tracked: the policy steers it to the desired point
while closing in (the fuzzy rules descend along the line of sight).
``align`` — target in the desirable area and within the absorption range: the
policy holds it there with little surge for ``align_hold_s``.
``absorb`` — pump on, a short run forward and down over the target (it leaves
the forward camera's view under the bow, as the pipe mouth passes over it).
``confirm`` — pump on while waiting for the capture event; then on to the next
target (``search``), climbing back to the search altitude.

Target (``set_target_mode``, the control plane's ``ModeState.target``): ``any`` organism the
detector finds, or only the one the pilot selected by looking at it (``gaze``, paper 001 sec.
IV-D; :class:`GazeTarget`, the ``gaze/selection`` stream): each frame's boxes are cut down to the
one that matches the selection (:meth:`CaptureController.match_selection`) before the target
selection below runs, so the track never hops to another organism; with no selection the
search goes on and nothing is acquired.

A target unseen for ``lost_timeout_s`` sends the machine back to ``search``;
during that time and whenever detections are stale the command is neutral —
never an old command. Detections with non-finite or absurd boxes are ignored
and counted (``rejected``), never a crash.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.fuzzy_servo.image_grid import ImageGrid
from services.fuzzy_servo.learning import FuzzyQLearner, normalised_firing
from services.fuzzy_servo.rules import RuleSet
from services.fuzzy_servo.search import SearchConfig, SearchPlanner, Sighting, steer_to
from services.fuzzy_servo.sticks import StickMap
from shared.boxes import Box, iou

AXES = ("surge", "sway", "heave", "yaw")
NEUTRAL = np.zeros(4)

# Effective size sqrt(length x width) of each class at its mean size (simulator and
# URPC organisms), for range from box size: range ~ f * size / sqrt(box w * box h).
CLASS_SIZE_M = {"sea_cucumber": 0.10, "sea_urchin": 0.075, "scallop": 0.085}


@dataclass
class Frame:
    """The detections of one image."""

    boxes: list
    width: int
    height: int
    stamp_s: float
    seq: int = 0
    key: tuple | None = None   # identity of the message (a repeated message is not a new frame)
    image_seq: int | None = None   # the image's own seq (what a gaze selection names its frame by)


@dataclass(frozen=True)
class GazeTarget:
    """The pilot's gaze selection as the servo uses it (``schemas.GazeSelection`` less the wire;
    ``service.py`` converts it, ``None`` when nothing is selected or the stream is stale).

    ``box`` is the organism's box in the pixels of the image it was found in (``width`` x
    ``height``, frame ``image_seq`` stamped ``image_stamp_s`` on the clock of the detections'
    stamps, None when unknown); ``state`` "selected" (the box is from that frame) or "lost"
    (gaze tasking has not seen it for a while: the box is its last one, or None if it has
    never been in view, as in an evaluation that selects it beforehand); ``track_id`` changes
    with every new selection; ``range_m`` the camera-to-organism range of paper 001 eq. 21 fused
    with the seabed ray (None when gaze tasking has none)."""

    track_id: int
    box: Box | None
    width: int = 0
    height: int = 0
    image_seq: int | None = None
    image_stamp_s: float | None = None
    range_m: float | None = None
    state: str = "selected"


@dataclass
class VehicleView:
    depth_m: float | None = None
    heading_deg: float | None = None
    roll_rad: float | None = None
    pitch_rad: float | None = None
    # The autopilot's position estimate (DVL dead reckoning), metres north/east of its origin;
    # None on a vehicle without one. ``altitude_m`` is the measured height above the seabed of the
    # altitude sensor (the DVL's transducer, ServoConfig.altitude_sensor_below_center_m under the centre).
    north_m: float | None = None
    east_m: float | None = None
    altitude_m: float | None = None
    # Share of the forward image the net cage fills (net_view.net_fraction), None when not measured.
    net_fraction: float | None = None


@dataclass
class ServoConfig:
    grid: ImageGrid = field(default_factory=ImageGrid)
    camera_tilt_deg: float = 35.0     # forward camera, down from the vehicle's horizontal
    camera_above_center_m: float = 0.05
    mouth_below_center_m: float = 0.14
    mouth_clearance_m: float = 0.15   # pipe mouth height above the seabed for the absorption run
    depth_band_m: float = 0.15        # depth error that gives full heave authority
    depth_tolerance_m: float = 0.1    # |e_d| below this counts as at capture depth
    seabed_min_samples: int = 8
    # Touchdown: heave demanded at or below contact_heave (sent as -0.23 by the output stage,
    # sticks.py) for contact_s while the depth changes less than contact_depth_change_m means the
    # hull rests on the seabed; the floor is then hull_bottom_below_center_m below the depth
    # sensor (BlueROV2 Heavy frame: 0.254 m high). See SeabedEstimator.touch. The threshold is
    # the approach's small depth corrections too: over a seabed that rises towards the target,
    # the DVL's floor (frozen within 0.3 m of the sand, where it loses lock) lies deeper than the
    # sand, and a -0.17 demand holds the hull pressed on the sand: ALT_HOLD's target depth runs
    # on down, the thrust saturates and the friction stops a full surge. A free hull sinks 6.5 cm in contact_s at -0.05 (the simulated ArduSub: 4.5 cm in
    # 1.5 s, 2 cm at -0.03), three times contact_depth_change_m.
    hull_bottom_below_center_m: float = 0.127
    # The DVL's transducer under the frame (its altitude is from there): BlueROV2 DVL mount.
    altitude_sensor_below_center_m: float = 0.127
    measure_max_rate_mps: float = 0.15   # the DVL's floor is taken only while the depth changes slower
    contact_heave: float = -0.05
    contact_s: float = 2.0
    contact_depth_change_m: float = 0.02
    absorb_speed_mps: float = 0.171   # steady speed at absorb_surge (measured on the simulator)
    absorb_lag_s: float = 0.5
    absorb_overrun_m: float = 0.12
    # The score thresholds are the shipped detector's operating point, not the rules': measured on
    # the stack demo's frames with the step-15355 model, at 0.3 most boxes were rocks (1394 false
    # against 596 true for 15-25 px boxes), at 0.5 few (27 against 243); a target already acquired
    # is kept down to 0.25 (real organisms dip there between frames). docs/fuzzy_servo.md.
    min_score: float = 0.5          # to acquire a new target
    track_score: float = 0.25       # to keep tracking the acquired target inside its gate (hysteresis)
    miss_hold_s: float = 0.35       # a missed detection keeps half the last command this long, then neutral
    min_box_px: float = 6.0         # smaller boxes are too weak a cue (the simulator's truth boxes start at 6 px)
    lost_timeout_s: float = 1.2
    stale_s: float = 0.6              # detections older than this are no detections
    acquire_frames: int = 2
    gate_fraction: float = 0.22       # tracking gate, fraction of the image diagonal
    align_hold_s: float = 0.3
    pump_range_m: float = 0.7         # pump on while approaching closer than this at capture depth
    align_surge_scale: float = 0.5
    absorb_max_s: float = 6.0
    absorb_surge: float = 0.3
    confirm_s: float = 1.0
    # Going for the gaze selection (target "gaze"): a box matches the selection's box when their
    # IoU exceeds gaze_iou or their centres lie closer than the gate, the larger of gaze_gate_size
    # times the selection box's size and gaze_gate_diag of the image diagonal (the selection may
    # come from the frame before: gaze tasking answers each detection frame after the servo has
    # it). A selection box from an image more than gaze_max_age_s older than the frame's matches
    # nothing: the organism has moved in the image since, and another may stand there now.
    gaze_iou: float = 0.2
    gaze_gate_size: float = 0.75
    gaze_gate_diag: float = 0.04
    gaze_max_age_s: float = 0.6
    # The score a selected box needs to be acquired: the pilot's look, cross-checked by gaze
    # tasking, confirms the organism as min_score does for the servo alone (min_score exists to
    # keep rocks out). None: track_score.
    gaze_acquire_score: float | None = None
    # The approach's early pump (pump_range_m) waits while another organism was seen nearer than
    # the selected one (lower in the image) within gaze_clear_s: the vehicle runs over it on its
    # way, and it passes under the mouth just after leaving the view. Measured on seeded
    # ground-truth episodes (docs/fuzzy_servo.md), the early pump otherwise took another organism
    # first in 35 of 341 selections, with this wait in 12.
    gaze_clear_s: float = 1.5
    # The search between captures (search.py): the work area, the lawn-mower, the sighting memory,
    # the dead-reckoned pattern without a position estimate; its altitude and stick.
    search: SearchConfig = field(default_factory=SearchConfig)
    search_descend_after_s: float = 4.0
    search_descend: float = 0.5       # heave while searching with no seabed estimate yet
    # A target tracked only by weak boxes (below min_score) feeds no seabed estimate, and without
    # one the depth was held: in a demo the vehicle hovered 20 s at 2 m over a sea cucumber
    # scoring 0.3-0.49, 3.5 m above the sand. After approach_descend_after_s with no estimate
    # it sinks at approach_descend: nearer, the boxes grow and score higher, or the hull
    # touches down and measures the floor.
    approach_descend_after_s: float = 3.0
    approach_descend: float = 0.3
    search_sink: float = 0.3          # heave down towards the search depth when above it ...
    search_sink_max: float = 0.8      # ... up to this when far above it
    # Head current: the rules' surge near the target (~0.3, 0.15 m/s in still water) is no more
    # than the simulated current (up to 0.25 m/s). A target that has come no nearer in the image
    # (|e_y| down by less than stall_progress) for stall_s while surging adds stall_step of surge,
    # up to stall_max, kept for this target and its absorption run (integral action against a
    # steady current, which the paper's rule base does not have). Only at capture depth: while
    # descending, the rules hold the target on its row by design (line-of-sight descent).
    stall_s: float = 3.0
    stall_progress: float = 0.05
    stall_step: float = 0.1
    stall_max: float = 0.4
    depth_p: float = 1.5
    # The output stage: heave and yaw demands stepped past ArduSub's ALT_HOLD throttle dead band
    # (THR_DZ) and the yaw channel's dead zone (RC4_DZ), as a pilot's hand does (sticks.py). The
    # servo's own figures (contact_heave, search_sink, the rules' outputs) are demands before it.
    # None: the demands go out as they are.
    sticks: StickMap | None = field(default_factory=StickMap)
    class_size_m: dict = field(default_factory=lambda: dict(CLASS_SIZE_M))
    focal_px: float | None = None

    def capture_depth(self, floor_m: float) -> float:
        """The depth sensor's reading with the pipe mouth ``mouth_clearance_m`` above a seabed at
        ``floor_m`` (eq. 8's ``z_d``)."""
        return floor_m - self.mouth_clearance_m - self.mouth_below_center_m

    def focal(self) -> float:
        return self.focal_px or (self.grid.width / 2.0) / math.tan(math.radians(40.0))


class Policy(Protocol):
    name: str

    def act(self, ex: float, ey: float) -> np.ndarray: ...

    def feedback(self, reward: np.ndarray, ex: float, ey: float) -> None: ...

    def reset_episode(self) -> None: ...


class FuzzyPolicy:
    """The IT2 fuzzy rules (eq. 10-14) on (e_x, e_y); optionally refined online by
    Q-learning (eq. 20-23): each step the rules use their chosen candidate
    consequents and the next step's reward updates the q-values."""

    def __init__(self, rules: RuleSet, learning: bool = False, explore: float = 0.05, seed: int | None = None,
                 learner: FuzzyQLearner | None = None) -> None:
        self.rules = rules
        self.name = f"fuzzy:{rules.name}" + ("+q" if learning else "")
        self.fls = rules.build()
        self.base = rules.consequent_array()
        self.learning = learning
        self.learner = learner or (FuzzyQLearner(self.base, explore=explore, seed=seed) if learning else None)
        self._last: tuple[np.ndarray, np.ndarray] | None = None   # (phi, choice) of the last step

    def act(self, ex: float, ey: float) -> np.ndarray:
        x = np.array([ex, ey])
        if self.learner is not None:
            choice = self.learner.choose()
            self.fls.set_consequents(self.learner.candidate_consequents(choice))
            result = self.fls.infer(x)
            self._last = (normalised_firing(result.f_lower, result.f_upper), choice)
            return result.output
        return self.fls(x)

    def feedback(self, reward: np.ndarray, ex: float, ey: float) -> None:
        if self.learner is None or self._last is None:
            return
        f_lower, f_upper = self.fls.firing(np.array([ex, ey]))
        phi, choice = self._last
        self.learner.update(phi, choice, reward, normalised_firing(f_lower, f_upper))

    def reset_episode(self) -> None:
        self._last = None

    def learned_rules(self, name: str = "learned", **provenance) -> RuleSet:
        consequents = self.learner.consequents() if self.learner is not None else self.base
        return self.rules.with_consequents(consequents, name, **provenance)


class ProportionalPolicy:
    """The plain proportional image-based visual servo baseline: each axis a gain
    times one image error, clipped — yaw and sway from ``e_x``, surge from
    ``-e_y`` — and full heave authority (the depth loop alone decides the descent)."""

    name = "proportional"

    def __init__(self, k_surge: float = 0.6, k_sway: float = 0.3, k_heave: float = 0.6, k_yaw: float = 0.6) -> None:
        self.k = (k_surge, k_sway, k_heave, k_yaw)

    def act(self, ex: float, ey: float) -> np.ndarray:
        ks, kw, kh, ky = self.k
        return np.clip(np.array([-ks * ey, kw * ex, -kh, ky * ex]), -1.0, 1.0)

    def feedback(self, reward: np.ndarray, ex: float, ey: float) -> None:
        pass

    def reset_episode(self) -> None:
        pass


@dataclass
class ServoOutput:
    axes: np.ndarray            # surge, sway, heave, yaw in [-1, 1]
    pump: bool
    phase: str
    target: Box | None = None
    error_px: tuple[float, float] | None = None
    error_norm: tuple[float, float] | None = None
    e_theta: float | None = None     # eq. 8 orientation error (rad)
    e_d: float | None = None         # eq. 8 depth error (m): desired capture depth - depth
    range_m: float | None = None
    seabed_depth_m: float | None = None
    area: str = ""
    captured: int = 0
    fresh: bool = False         # this step used a new detection frame
    reason: str = ""            # why the servo entered its current phase (the latest transition's)


class SeabedEstimator:
    """The seabed depth from the range cue: every fully visible box gives a range
    ``R = f * size_class / sqrt(w h)`` and a depression ``theta = tilt + atan((v - c_y) / f)
    - pitch``, so the seabed lies ``R sin(theta)`` below the camera. The median over
    the last ``window`` boxes of all targets is robust to the size spread within a
    class (the seabed of a net cage is flat; the estimate follows a slope slowly)."""

    def __init__(self, window: int = 150) -> None:
        self.samples: deque[float] = deque(maxlen=window)
        self.contact: float | None = None   # the floor as measured by resting on it
        self.measured: float | None = None  # the floor from a measured altitude (DVL)

    def measure(self, floor_depth_m: float) -> None:
        """A measured floor: the depth plus the altitude from the DVL. It stands while fresh
        ones come; the range cue and the touchdown remain for when it drops out."""
        self.measured = floor_depth_m

    def touch(self, floor_depth_m: float) -> None:
        """The vehicle rests on the seabed: the floor there is at ``floor_depth_m``."""
        self.contact = floor_depth_m

    def add(self, depth_camera_m: float, range_m: float, depression_rad: float) -> None:
        if 0.05 < depression_rad < 1.55 and 0.05 < range_m < 10.0:
            self.samples.append(depth_camera_m + range_m * math.sin(depression_rad))

    def estimate(self, min_samples: int) -> float | None:
        """The range cue's median, bounded by a touchdown: where the hull rested the floor is
        no deeper. The bound matters because the cue is biased by the detector: boxes a few
        pixels small for their class put the floor 0.2-0.4 m too deep (measured with the
        full-resolution model), and a vehicle already on the sand then pushed down for ever,
        never at capture depth, and never aligned (docs/fuzzy_servo.md)."""
        cue = self.measured
        if cue is None:
            cue = float(np.median(self.samples)) if len(self.samples) >= min_samples else None
        if self.contact is None:
            return cue
        # A touchdown bounds the measured floor too: an altitude read a few tenths of a second
        # before the depth it is added to, during a descent, puts the floor that much too deep.
        return self.contact if cue is None else min(cue, self.contact)


class CaptureController:
    """Target selection + the capture state machine around a steering policy.

    The policy maps the normalised image errors to (surge, sway, heave authority,
    yaw); the heave actually commanded is ``-authority * sat(e_d / depth_band)``
    with ``e_d`` the depth error of eq. 8 (the desired capture depth — the pipe
    mouth ``mouth_clearance_m`` above the estimated seabed — minus the depth from
    telemetry); too deep always climbs. Our interpretation: the paper's rules act
    on "current and expected states of depth and orientation of the pipe"; the
    rules decide how hard to descend given where the target is in the image,
    the depth error decides which way and how far.
    """

    def __init__(self, policy: Policy, config: ServoConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ServoConfig()
        self.rejected: Counter[str] = Counter()
        self.captured = 0
        self.attempts = 0
        self.touchdowns = 0   # times the hull was found resting on the seabed
        self.transitions: deque[tuple[float, str, str, str]] = deque(maxlen=500)   # (t, from, to, why)
        self.seabed = SeabedEstimator()
        self.target_mode = "any"
        self.reset()

    # ------------------------------------------------------------------ lifecycle
    def reset(self, phase: str = "idle") -> None:
        self.phase = phase
        self.phase_since = 0.0
        self.target: Box | None = None
        self.target_seen_s = -math.inf
        self.acquire_count = 0
        self.last_frame_key: tuple | None = None
        self.last_errors: tuple[float, float] | None = None
        self.last_roll: float | None = None
        self.cruise_depth: float | None = None
        self.planner = SearchPlanner(self.config.search)
        self.position: tuple[float, float] | None = None   # planning position (estimate or dead-reckoned)
        self.target_sighting: Sighting | None = None
        self._arrived_s: float | None = None
        self._net_ahead = False
        self._sent_axes = NEUTRAL
        self.capture_pending = False
        self.align_since: float | None = None
        self.absorb_run_s = 0.0
        self._last_axes = NEUTRAL
        self._commanded_heave = 0.0
        self._push: tuple[float, float] | None = None   # (since, depth) while pushing down
        self._depth_ref: tuple[float, float] | None = None   # (time, depth) the depth rate is measured from
        self._depth_rate: float | None = None                # |d depth / dt| over the last quarter second
        self.surge_boost = 0.0
        self._stall_ref: tuple[float, float] | None = None   # (since, |e_y|) while approaching
        self.gaze: GazeTarget | None = None        # the latest selection given to step (target "gaze")
        self._gaze_track: int | None = None        # the selection the current target was acquired as
        self._gaze_last_id: int | None = None      # the track id of the latest selection seen
        self._gaze_match: Box | None = None        # the box of this frame that matched the selection
        self._other_nearer_s = -math.inf           # when a box lay nearer than the selected target
        self.policy.reset_episode()

    def enable(self, now_s: float, vehicle: VehicleView | None = None) -> None:
        if self.phase == "idle":
            self._go(now_s, "search", "enabled")
            self.cruise_depth = vehicle.depth_m if vehicle else None

    def set_target_mode(self, mode: str) -> None:
        """``any``: whatever organism the detector finds (the target selection of
        :meth:`_select`); ``gaze``: only the pilot's gaze selection (the ``gaze`` of :meth:`step`)."""
        if mode not in ("any", "gaze"):
            raise ValueError(f"target mode {mode!r} is neither 'any' nor 'gaze'")
        self.target_mode = mode

    def disable(self, now_s: float) -> None:
        if self.phase != "idle":
            self._go(now_s, "idle", "disabled")
        self.target = None

    def notify_capture(self) -> None:
        """A capture event arrived (simulator truth or a pipe sensor)."""
        self.capture_pending = True

    def _go(self, now_s: float, phase: str, why: str) -> None:
        if phase != self.phase:
            self.transitions.append((now_s, self.phase, phase, why))
            self.phase, self.phase_since = phase, now_s
            if phase in ("search", "idle"):
                self.target = None
                self.acquire_count = 0
                self.last_errors = None
                self._arrived_s = None
                self.planner.new_search()
                self._last_axes = NEUTRAL
                self.surge_boost, self._stall_ref = 0.0, None
                self._gaze_track = None
                self.policy.reset_episode()
            if phase == "align":
                self.align_since = now_s

    # ------------------------------------------------------------------ detections
    def sanitize(self, frame: Frame) -> list[Box]:
        """Valid boxes of a frame; the rest ignored and counted by reason."""
        w, h = frame.width, frame.height
        if not (isinstance(w, (int, float)) and isinstance(h, (int, float)) and 0 < w < 1e5 and 0 < h < 1e5):
            self.rejected["bad image size"] += max(1, len(frame.boxes))
            return []
        out = []
        for raw in frame.boxes:
            try:
                box = Box.of(raw)
            except (TypeError, ValueError, AttributeError):
                self.rejected["malformed box"] += 1
                continue
            coords = (box.x_min, box.y_min, box.x_max, box.y_max, box.score)
            if not all(math.isfinite(v) for v in coords):
                self.rejected["non-finite box"] += 1
                continue
            if box.x_max <= box.x_min or box.y_max <= box.y_min:
                self.rejected["empty or inverted box"] += 1
                continue
            margin_w, margin_h = 0.1 * w, 0.1 * h
            if box.x_min < -margin_w or box.y_min < -margin_h or box.x_max > w + margin_w or box.y_max > h + margin_h:
                self.rejected["box outside the image"] += 1
                continue
            if (box.x_max - box.x_min) > 0.9 * w and (box.y_max - box.y_min) > 0.9 * h:
                self.rejected["box covers the whole image"] += 1
                continue
            if not 0.0 <= box.score <= 1.0:
                self.rejected["score outside [0, 1]"] += 1
                continue
            if box.score < min(self.config.min_score, self.config.track_score) or \
                    min(box.x_max - box.x_min, box.y_max - box.y_min) < \
                    self.config.min_box_px * min(w / self.config.grid.width, h / self.config.grid.height):
                continue  # a weak detection, not a bad one: not counted
            sx, sy = self.config.grid.width / w, self.config.grid.height / h
            out.append(Box(box.x_min * sx, box.y_min * sy, box.x_max * sx, box.y_max * sy, box.label, box.score,
                           box.object_id))
        return out

    def cue_range(self, box: Box) -> float:
        """The range to ``box`` the pump check uses, m: the gaze selection's ``range_m`` (paper
        001 eq. 21 fused with the seabed ray) when the target mode is ``gaze``, ``box`` is the box
        that matched a "selected" selection in this frame and the selection has a range; else the
        box-size range (:meth:`range_estimate`)."""
        g = self.gaze
        if self.target_mode == "gaze" and g is not None and g.range_m is not None and g.state == "selected" \
                and box is self._gaze_match and math.isfinite(g.range_m):
            return float(g.range_m)
        return self.range_estimate(box)

    def range_estimate(self, box: Box) -> float:
        """Range from box size (the paper's range cue), m."""
        size_m = self.config.class_size_m.get(box.label, 0.09)
        return self.config.focal() * size_m / max(box.size, 1e-3)

    def depression(self, v: float, vehicle: VehicleView) -> float:
        cfg = self.config
        pitch = vehicle.pitch_rad or 0.0
        return math.radians(cfg.camera_tilt_deg) + math.atan((v - cfg.grid.height / 2.0) / cfg.focal()) - pitch

    def _observe_seabed(self, boxes: list[Box], vehicle: VehicleView) -> None:
        if vehicle.depth_m is None:
            return
        w, h = self.config.grid.width, self.config.grid.height
        cam_depth = vehicle.depth_m - self.config.camera_above_center_m
        for b in boxes:
            if b.x_min <= 1 or b.y_min <= 1 or b.x_max >= w - 1 or b.y_max >= h - 1:
                continue  # a clipped box understates the size
            self.seabed.add(cam_depth, self.range_estimate(b), self.depression(b.center[1], vehicle))

    def _check_touchdown(self, now_s: float, vehicle: VehicleView) -> None:
        """Pushing down without sinking is resting on the seabed: a direct measurement of the
        floor, which bounds the range cue's estimate (``SeabedEstimator.touch``)."""
        cfg = self.config
        if vehicle.depth_m is None:
            return
        contact = self.seabed.contact
        if contact is not None and vehicle.depth_m + cfg.hull_bottom_below_center_m > contact + cfg.contact_depth_change_m:
            self.seabed.contact = None   # the hull is below that floor now: it sloped, or the touch was no touch
        if self._commanded_heave > cfg.contact_heave:
            self._push = None
            return
        if self._push is None:
            self._push = (now_s, vehicle.depth_m)
            return
        since, start_depth = self._push
        if vehicle.depth_m - start_depth >= cfg.contact_depth_change_m:
            self._push = (now_s, vehicle.depth_m)   # still sinking: the window starts again
        elif now_s - since >= cfg.contact_s:
            self.seabed.touch(vehicle.depth_m + cfg.hull_bottom_below_center_m)
            self.touchdowns += 1
            self._push = None

    def _measure_seabed(self, now_s: float, vehicle: VehicleView) -> None:
        """With a measured altitude (DVL) the floor is the depth plus it: no estimate needed.
        Only while the depth changes slowly: over the bus the altitude (DISTANCE_SENSOR, a few
        Hz) is up to a few tenths of a second older than the depth, and at ArduSub's 1 m/s
        descent that alone put the floor 0.35 m too deep in a stack run."""
        alt, depth = vehicle.altitude_m, vehicle.depth_m
        if depth is None or not math.isfinite(depth):
            return
        if self._depth_ref is None or now_s < self._depth_ref[0]:
            self._depth_ref = (now_s, depth)
        elif now_s - self._depth_ref[0] >= 0.25:   # over a quarter second: the sensor's 5 mm steps average out
            self._depth_rate = abs(depth - self._depth_ref[1]) / (now_s - self._depth_ref[0])
            self._depth_ref = (now_s, depth)
        steady = self._depth_rate is not None and self._depth_rate <= self.config.measure_max_rate_mps
        if alt is not None and math.isfinite(alt) and 0.0 < alt < 100.0 and steady:
            self.seabed.measure(depth + self.config.altitude_sensor_below_center_m + alt)

    def depth_error(self, vehicle: VehicleView) -> float | None:
        """Eq. 8's depth error ``e_d = z_d - z``: the capture depth minus the depth."""
        floor = self.seabed.estimate(self.config.seabed_min_samples)
        if floor is None or vehicle.depth_m is None:
            return None
        return self.config.capture_depth(floor) - vehicle.depth_m

    def match_selection(self, boxes: list[Box], frame: Frame, gaze: GazeTarget | None) -> Box | None:
        """The box of this frame (``boxes``: sanitised, in grid pixels) that is the selected
        organism, or None. In the selection's own frame (same ``image_seq``) it is the box itself
        (IoU >= 0.9: the same detection, up to the scaling); otherwise the box whose centre is
        nearest the selection box's centre among those with IoU above ``gaze_iou`` or a centre
        within the gate (``gaze_gate_size`` x the selection box's size, at least ``gaze_gate_diag``
        of the diagonal). A selection that is "lost", or whose box is from an image more than
        ``gaze_max_age_s`` older than this one, matches nothing: its box no longer says where the
        organism is, and another organism may stand there now."""
        cfg = self.config
        if gaze is None or gaze.state != "selected" or gaze.box is None or not boxes:
            return None
        if gaze.image_stamp_s is not None and frame.stamp_s - gaze.image_stamp_s > cfg.gaze_max_age_s:
            return None
        gw, gh = (gaze.width or frame.width), (gaze.height or frame.height)
        if not (gw > 0 and gh > 0):
            return None
        sx, sy = cfg.grid.width / gw, cfg.grid.height / gh
        b = gaze.box
        sel = Box(b.x_min * sx, b.y_min * sy, b.x_max * sx, b.y_max * sy, b.label, b.score)
        if not all(math.isfinite(v) for v in (sel.x_min, sel.y_min, sel.x_max, sel.y_max)) or sel.size <= 0:
            return None
        overlaps = [(iou(sel, c), c) for c in boxes]
        if gaze.image_seq is not None and frame.image_seq is not None and gaze.image_seq == frame.image_seq:
            best = max(overlaps, key=lambda t: t[0])
            if best[0] >= 0.9:
                return best[1]
        su, sv = sel.center
        gate = max(cfg.gaze_gate_size * sel.size, cfg.gaze_gate_diag * math.hypot(cfg.grid.width, cfg.grid.height))
        near = [(math.hypot(c.center[0] - su, c.center[1] - sv), overlap, c) for overlap, c in overlaps]
        near = [(d, c) for d, overlap, c in near if overlap > cfg.gaze_iou or d < gate]
        return min(near, key=lambda t: t[0])[1] if near else None

    def _gaze_candidates(self, boxes: list[Box], frame: Frame) -> list[Box]:
        """Target "gaze": the boxes the target selection may use, the selection's match alone.
        While the selection names no box in this frame (lost, or its box too old) the target
        acquired as this selection stays tracked by a box lying on it (centres closer than half
        the two boxes' sizes): gaze tasking's tracker may drop an organism the servo still sees
        (clipped at the bottom edge, near the end of an approach), and a box on the target
        itself is no other organism."""
        self._gaze_match = self.match_selection(boxes, frame, self.gaze)
        if self._gaze_match is not None:
            return [self._gaze_match]
        t = self.target
        if t is None or self.gaze is None or self._gaze_track != self.gaze.track_id:
            return []
        tu, tv = t.center
        on = [(math.hypot(b.center[0] - tu, b.center[1] - tv), b) for b in boxes]
        on = [(d, b) for d, b in on if d <= 0.5 * (t.size + b.size) and b.score >= self.config.track_score]
        return [min(on, key=lambda x: x[0])[1]] if on else []

    def _follow_gaze(self, now_s: float) -> None:
        """Target "gaze": a released selection sends an approach back to search, a new one
        (another track id) switches to it through a new acquisition; the absorption run and
        its confirmation finish whatever the selection does (the organism is under the bow)."""
        g = self.gaze
        tid = g.track_id if g is not None else None
        if tid != self._gaze_last_id:
            self._gaze_last_id = tid
            if self.phase == "search":   # a half-made acquisition was of the previous selection
                self.acquire_count, self.target = 0, None
        if self.phase not in ("approach", "align"):
            return
        if g is None:
            self._go(now_s, "search", "the gaze selection was released")
        elif g.track_id != self._gaze_track:
            self._go(now_s, "search", f"new gaze selection (track {g.track_id}): switching to it")

    def _select(self, boxes: list[Box], acquire_score: float | None = None) -> Box | None:
        grid = self.config.grid
        if not boxes:
            return None
        du, dv = grid.desired_px
        diag = math.hypot(grid.width, grid.height)
        if self.target is not None:
            tu, tv = self.target.center
            gate = self.config.gate_fraction * diag + 0.5 * self.target.size
            # The weaker tracking score holds for a box of the target's own class, or one on the
            # target itself (the detector may flip the class of one organism between frames).
            # With any weak box let in anywhere in the gate, the track hopped between a scallop
            # and rocks scored 0.25-0.4 some 170 px apart (docs/fuzzy_servo.md). Anything else
            # must be strong enough to acquire.
            def may_continue(b: Box, distance: float) -> bool:
                if b.score >= self.config.min_score:
                    return True
                on_target = distance <= 0.5 * (self.target.size + b.size)
                return b.score >= self.config.track_score and (b.label == self.target.label or on_target)

            near = [(math.hypot(b.center[0] - tu, b.center[1] - tv), b) for b in boxes]
            near = [(d, b) for d, b in near if may_continue(b, d)]
            near = [(d, b) for d, b in near if d <= gate]
            return min(near, key=lambda t: t[0])[1] if near else None

        # New target: the nearest one (lowest in the image, largest), then the most central.
        def cost(b: Box) -> float:
            u, v = b.center
            return abs(u - du) / grid.width + 0.7 * abs(v - dv) / grid.height - 0.5 * b.size / grid.height

        floor = self.config.min_score if acquire_score is None else acquire_score
        strong = [b for b in boxes if b.score >= floor]
        return min(strong, key=cost) if strong else None

    # ------------------------------------------------------------------ the step
    def step(self, now_s: float, frame: Frame | None, vehicle: VehicleView | None = None,
             gaze: GazeTarget | None = None) -> ServoOutput:
        """One control step at time ``now_s`` (seconds, on the clock of the stamps).
        ``frame``: the latest detections (may repeat the previous one, or be None). ``gaze``:
        the pilot's current selection (None: nothing selected, or its stream is stale); used only
        in target mode ``gaze`` (:meth:`set_target_mode`)."""
        cfg = self.config
        vehicle = vehicle or VehicleView()
        gaze_mode = self.target_mode == "gaze"
        self.gaze = gaze if gaze_mode else None
        if self.phase == "idle":
            return self._out(NEUTRAL, False)
        if gaze_mode:
            self._follow_gaze(now_s)
        if self.cruise_depth is None and vehicle.depth_m is not None:
            self.cruise_depth = vehicle.depth_m
        self._check_touchdown(now_s, vehicle)
        self._measure_seabed(now_s, vehicle)
        self._locate(now_s, vehicle)

        fresh = False
        seen = None
        stale = frame is None or now_s - frame.stamp_s > cfg.stale_s
        if not stale:
            key = frame.key if frame.key is not None else (frame.seq, frame.stamp_s)
            if key != self.last_frame_key:
                self.last_frame_key = key
                fresh = True
                boxes = self.sanitize(frame)
                strong = [b for b in boxes if b.score >= cfg.min_score]
                self._observe_seabed(strong, vehicle)
                if gaze_mode:
                    acquire = cfg.track_score if cfg.gaze_acquire_score is None else cfg.gaze_acquire_score
                    seen = self._select(self._gaze_candidates(boxes, frame), acquire)
                    if seen is not None and any(b is not seen and b.center[1] > seen.center[1] for b in boxes):
                        self._other_nearer_s = now_s
                else:
                    seen = self._select(boxes)
                if seen is not None and seen not in strong:
                    strong.append(seen)   # the tracked target, even while it scores weakly
                self._remember(now_s, strong, vehicle)
        if seen is not None:
            self.target, self.target_seen_s = seen, now_s
        lost_for = now_s - self.target_seen_s

        if self.phase in ("absorb", "confirm"):
            return self._capture_run(now_s, vehicle, seen)

        if self.phase == "search":
            if seen is not None:
                self.acquire_count += 1
                if self.acquire_count < cfg.acquire_frames:
                    return self._search(now_s, vehicle)
                self._go(now_s, "approach", "target acquired" if not gaze_mode else
                         f"gaze selection acquired (track {self.gaze.track_id})")
                self._gaze_track = self.gaze.track_id if gaze_mode else None
            else:
                if fresh:
                    self.acquire_count = 0
                    self.target = None
                return self._search(now_s, vehicle)

        # approach / align
        if lost_for > cfg.lost_timeout_s:
            self._go(now_s, "search", f"target lost for {lost_for:.1f} s")
            return self._search(now_s, vehicle)
        if seen is None:
            # Between two frames the command of the latest frame stands (it is fresh).
            # A frame that misses the target keeps half of it for at most miss_hold_s (a
            # detector near its threshold misses every other frame); after that, or with
            # stale detections, neutral: never a command computed from an old image.
            if stale or lost_for > cfg.miss_hold_s:
                self._last_axes = NEUTRAL
            elif fresh:
                self._last_axes = 0.5 * self._last_axes
            return self._out(self._last_axes, False)

        u, v = seen.center
        ex, ey = cfg.grid.normalised_error(u, v)
        area = cfg.grid.area(u, v)
        e_d = self.depth_error(vehicle)
        self._learn(ex, ey, vehicle)
        raw = np.clip(self.policy.act(ex, ey), -1.0, 1.0)
        axes = raw.copy()
        axes[2] = self._heave(raw[2], e_d, now_s - self.phase_since)
        at_depth = e_d is not None and abs(e_d) <= cfg.depth_tolerance_m
        self._update_stall(now_s, ey, raw[0], at_depth)
        if raw[0] > 0:
            axes[0] = min(1.0, raw[0] + self.surge_boost)

        if self.phase == "approach" and at_depth and area == "desirable":
            self._go(now_s, "align", "target in the desirable area at capture depth")
        elif self.phase == "align" and (area != "desirable" or not at_depth):
            self._go(now_s, "approach", "left the desirable area or the capture depth")
        if self.phase == "align":
            axes[0] *= cfg.align_surge_scale
            if now_s - self.align_since >= cfg.align_hold_s:
                self._start_absorb(now_s, seen, vehicle)
                return self._capture_run(now_s, vehicle, seen)
        self._last_axes = axes
        # Capture zone: close and at capture depth the pump runs already — the target
        # may pass under the mouth before the alignment is perfect.
        pump = at_depth and self.cue_range(seen) <= cfg.pump_range_m and area in ("desirable", "approaching")
        if gaze_mode and now_s - self._other_nearer_s < cfg.gaze_clear_s:
            pump = False   # another organism lies between the mouth and the selected one
        return self._out(axes, pump, seen, fresh=True, e_d=e_d)

    def _update_stall(self, now_s: float, ey: float, surge: float, at_depth: bool) -> None:
        """Raise the surge boost while the target comes no nearer in the image at capture depth."""
        cfg = self.config
        if surge <= 0 or ey >= 0 or not at_depth:   # not closing in at capture depth
            self._stall_ref = None
            return
        if self._stall_ref is None or abs(ey) < self._stall_ref[1] - cfg.stall_progress:
            self._stall_ref = (now_s, abs(ey))
        elif now_s - self._stall_ref[0] >= cfg.stall_s:
            self.surge_boost = min(cfg.stall_max, self.surge_boost + cfg.stall_step)
            self._stall_ref = (now_s, abs(ey))

    def _heave(self, authority_axis: float, e_d: float | None, in_phase_s: float) -> float:
        """Heave from the rules' descent authority (``-heave`` consequent) and eq. 8's e_d."""
        if e_d is None:
            # No seabed estimate yet: hold the depth, then sink slowly (weak boxes feed no estimate)
            return -self.config.approach_descend if in_phase_s > self.config.approach_descend_after_s else 0.0
        sat = max(-1.0, min(1.0, e_d / self.config.depth_band_m))
        if sat < 0:
            return 0.6 * -sat  # too deep: climb, whatever the rules say
        authority = max(0.0, -authority_axis)
        return -authority * sat

    def _run_distance(self, seen: Box, vehicle: VehicleView) -> float:
        """Horizontal distance from the camera (and the pipe mouth below it) to the
        target: camera height above the seabed over tan(depression)."""
        cfg = self.config
        floor = self.seabed.estimate(cfg.seabed_min_samples)
        theta = self.depression(seen.center[1], vehicle)
        if floor is not None and vehicle.depth_m is not None:
            height = max(0.05, floor - (vehicle.depth_m - cfg.camera_above_center_m))
            return height / math.tan(max(theta, 0.2))
        return self.range_estimate(seen) * math.cos(theta)

    def _run_time(self, seen: Box, vehicle: VehicleView) -> float:
        cfg = self.config
        return cfg.absorb_lag_s + (self._run_distance(seen, vehicle) + cfg.absorb_overrun_m) / cfg.absorb_speed_mps

    def _start_absorb(self, now_s: float, seen: Box, vehicle: VehicleView) -> None:
        """The run over the target: the distance to cover comes from the camera height
        above the seabed and the target's depression; the run time from the calibrated
        speed at ``absorb_surge`` plus the start-up lag and an overrun margin."""
        self.absorb_run_s = self._run_time(seen, vehicle)
        self.attempts += 1
        self._go(now_s, "absorb", f"aligned: absorbing, run {self._run_distance(seen, vehicle):.2f} m")

    _last_axes = NEUTRAL

    def _learn(self, ex: float, ey: float, vehicle: VehicleView) -> None:
        """Reward of the last action (eq. 20's r(t+1)): the decrease of the image error
        on the axes it drives, minus a penalty on roll changes (paper Fig. 17c/18c)."""
        if self.last_errors is not None:
            pex, pey = self.last_errors
            horizontal = abs(pex) - abs(ex)
            vertical = abs(pey) - abs(ey)
            roll_pen = 0.0
            if vehicle.roll_rad is not None and self.last_roll is not None:
                roll_pen = 2.0 * abs(vehicle.roll_rad - self.last_roll)
            reward = 10.0 * np.array([vertical, horizontal, vertical, horizontal]) - roll_pen
            self.policy.feedback(reward, ex, ey)
        self.last_errors = (ex, ey)
        self.last_roll = vehicle.roll_rad

    def _capture_run(self, now_s: float, vehicle: VehicleView, seen: Box | None) -> ServoOutput:
        cfg = self.config
        if self.phase == "absorb":
            # The boost (earned only at capture depth, against a current) carries into the run:
            # its length is timed for absorb_speed_mps, which a head current would cut short.
            axes = np.array([min(1.0, cfg.absorb_surge + self.surge_boost), 0.0, 0.0, 0.0])
            if seen is not None:
                # Still in view: keep correcting sideways (currents drift the vehicle while the
                # autopilot holds the heading) and re-plan the remaining run from the new row.
                ex, ey = cfg.grid.normalised_error(*seen.center)
                steer = np.clip(self.policy.act(ex, ey), -1.0, 1.0)
                axes[1], axes[3] = steer[1], steer[3]
                self.absorb_run_s = (now_s - self.phase_since) + self._run_time(seen, vehicle)
            if self.capture_pending or now_s - self.phase_since >= min(self.absorb_run_s, cfg.absorb_max_s):
                self._go(now_s, "confirm", "absorption run done")
            else:
                # Depth is held (ALT_HOLD) at the capture depth; once the target leaves the
                # forward camera's view under the bow, the heading is held as well.
                return self._out(axes, True, seen)
        # confirm
        if self.capture_pending:
            self.capture_pending = False
            self.captured += 1
            mouth = self._mouth_position(vehicle)
            if mouth is not None:
                self.planner.captured_at(*mouth, target=self.target_sighting)
            self.target_sighting = None
            self._go(now_s, "search", "capture confirmed")
            return self._search(now_s, vehicle)
        if now_s - self.phase_since >= cfg.confirm_s:
            self._go(now_s, "search", "no capture: searching again")
            return self._search(now_s, vehicle)
        return self._out(NEUTRAL, True, seen)

    def search_depth(self, floor_m: float | None) -> float | None:
        """The depth the search holds over the seabed at ``floor_m``: ``search.search_altitude_m``
        above it (where the detector finds organisms best, docs/fuzzy_servo.md), the cruise depth
        while the seabed is unknown (``None``)."""
        if floor_m is None:
            return self.cruise_depth
        return floor_m - self.config.search.search_altitude_m

    def _search_heave(self, now_s: float, vehicle: VehicleView, floor: float | None) -> float:
        """Heave towards the search depth; with no seabed known after ``search_descend_after_s``,
        a slow sink until organisms come into view (the hull rests on the sand if it gets there)."""
        cfg = self.config
        search_depth = self.search_depth(floor)
        if vehicle.depth_m is None or search_depth is None:
            return 0.0
        err = vehicle.depth_m - search_depth
        if floor is None:
            return -cfg.search_descend if now_s - self.phase_since > cfg.search_descend_after_s else 0.0
        if err > 0.15:
            return float(np.clip(cfg.depth_p * err, 0.0, 0.6))
        if err < -0.3:
            # far above (a start 3.5 m up): sink faster, in proportion, up to search_sink_max
            return -float(np.clip(cfg.depth_p * 0.5 * -err, cfg.search_sink, cfg.search_sink_max))
        return 0.0

    def _search(self, now_s: float, vehicle: VehicleView) -> ServoOutput:
        """Hold the search depth (:meth:`search_depth`) and steer to the planner's goal (search.py):
        the nearest organism seen and not yet captured, else the lawn-mower's next unsearched cell
        of the work area, in the estimator's frame or, without a position, the dead-reckoned one.
        Yaw towards the goal, surge when pointed; no surge while climbing hard."""
        cfg = self.config
        floor = self.seabed.estimate(cfg.seabed_min_samples)
        heave = self._search_heave(now_s, vehicle, floor)
        planner, pos = self.planner, self.position
        if vehicle.heading_deg is None or pos is None:
            return self._out(np.array([0.0, 0.0, heave, cfg.search.yaw]), False)   # no heading: turn and look
        goal = planner.choose_goal(now_s, pos)
        if goal is None:
            return self._out(np.array([0.0, 0.0, heave, cfg.search.yaw]), False)
        if vehicle.net_fraction is not None and vehicle.net_fraction >= cfg.search.net_fills_view:
            # The net close ahead (the one cue a vehicle without a DVL has of the cage's edge): back
            # off and turn away; the goal that led here is out of reach for now.
            if not self._net_ahead:
                planner.skip_goal()
            self._net_ahead = True
            return self._out(np.array([-cfg.search.net_back_off, 0.0, heave, cfg.search.yaw]), False)
        self._net_ahead = False
        sighting = planner.goal is not None and planner.goal[0] == "sighting"
        stop = cfg.search.sighting_stop_m if sighting else 0.0
        surge, yaw, dist = steer_to(pos[0], pos[1], vehicle.heading_deg, goal, cfg.search.surge, cfg.search.yaw,
                                    stop_m=stop, slow_m=1.0 if sighting else 0.3)
        if sighting:
            self._check_arrival(now_s, dist, abs(yaw) < 0.1)
        if heave > 0.2:
            surge = 0.0
        return self._out(np.array([surge, 0.0, heave, yaw]), False)

    def _check_arrival(self, now_s: float, dist: float, facing: bool) -> None:
        """At a sighting, facing it, for ``arrive_s`` without acquiring it: give it up (it was a
        wrong projection, or it is under the bow out of view)."""
        if dist <= self.config.search.sighting_stop_m + 0.15 and facing:
            if self._arrived_s is None:
                self._arrived_s = now_s
            elif now_s - self._arrived_s >= self.config.search.arrive_s:
                self.planner.give_up_goal()
                self._arrived_s = None
        else:
            self._arrived_s = None

    # ------------------------------------------------------------------ position and sightings
    def _locate(self, now_s: float, vehicle: VehicleView) -> None:
        """The planning position: the estimate when the vehicle reports one, else dead reckoning
        from the heading and the last command (search.DeadReckoner)."""
        last = self._sent_axes
        self.position = self.planner.locate(now_s, vehicle.north_m, vehicle.east_m, vehicle.heading_deg,
                                            float(last[0]), float(last[1]))

    def camera_height(self, vehicle: VehicleView) -> float | None:
        """The camera's height above the seabed: measured altitude, else the seabed estimate."""
        cfg = self.config
        up = cfg.camera_above_center_m
        if vehicle.altitude_m is not None and math.isfinite(vehicle.altitude_m):
            return vehicle.altitude_m + cfg.altitude_sensor_below_center_m + up
        floor = self.seabed.estimate(self.config.seabed_min_samples)
        if floor is None or vehicle.depth_m is None:
            return None
        return floor - vehicle.depth_m + up

    def _remember(self, now_s: float, boxes: list[Box], vehicle: VehicleView) -> None:
        """Project the strong boxes of a fresh frame to the seabed (search.SightingMemory)."""
        if self.position is None:
            return
        sx, sy = self.config.search.camera.width / self.config.grid.width, \
            self.config.search.camera.height / self.config.grid.height
        scaled = [Box(b.x_min * sx, b.y_min * sy, b.x_max * sx, b.y_max * sy, b.label, b.score) for b in boxes]
        seen = self.planner.observe(now_s, self.position, vehicle.heading_deg, self.camera_height(vehicle), scaled,
                                    vehicle.roll_rad or 0.0, vehicle.pitch_rad or 0.0)
        if self.target is not None and self.phase in ("approach", "align", "absorb"):
            on_target = [s for b, s in zip(boxes, seen) if b is self.target or b.center == self.target.center]
            if on_target:
                self.target_sighting = on_target[0]

    def _mouth_position(self, vehicle: VehicleView) -> tuple[float, float] | None:
        if self.position is None or vehicle.heading_deg is None:
            return None
        h = math.radians(vehicle.heading_deg)
        forward = self.config.search.camera.mount_forward_m   # the pipe mouth is under the camera
        return self.position[0] + forward * math.cos(h), self.position[1] + forward * math.sin(h)

    def _out(self, axes: np.ndarray, pump: bool, target: Box | None = None, fresh: bool = False,
             e_d: float | None = None) -> ServoOutput:
        cfg = self.config
        self._commanded_heave = float(np.clip(axes[2], -1.0, 1.0)) if np.isfinite(axes[2]) else 0.0
        axes = np.clip(np.where(np.isfinite(axes), np.asarray(axes, float), 0.0), -1.0, 1.0)
        self._sent_axes = axes
        if cfg.sticks is not None:
            axes = np.array(cfg.sticks.apply(*(float(a) for a in axes)))
        reason = self.transitions[-1][3] if self.transitions else ""
        if self.target_mode == "gaze" and self.phase == "search":
            # What the search waits for: the console shows why nothing is approached.
            g = self.gaze
            wait = ("waiting for the pilot's gaze selection" if g is None else
                    f"gaze selection (track {g.track_id}) not in view" if g.state == "selected" else
                    f"gaze selection (track {g.track_id}) lost: waiting for it to be seen again")
            reason = f"{reason}; {wait}" if reason else wait
        out = ServoOutput(axes, pump, self.phase, target or self.target,
                          captured=self.captured, fresh=fresh, e_d=e_d,
                          seabed_depth_m=self.seabed.estimate(cfg.seabed_min_samples), reason=reason)
        t = out.target
        if t is not None and self.phase not in ("idle", "search"):
            u, v = t.center
            out.error_px = cfg.grid.pixel_error(u, v)
            out.error_norm = cfg.grid.normalised_error(u, v)
            out.area = cfg.grid.area(u, v)
            out.e_theta = cfg.grid.bearing_error_rad(u)
            out.range_m = self.range_estimate(t)
        return out

