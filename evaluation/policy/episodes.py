"""Closed-loop episodes of the learned policy and of the fuzzy servo, with out-of-view pushes.

Paper 000 learns the capture from demonstrations: the gaze encoder's 512-d bottleneck and the
depth into a two-layer LSTM, 625 command classes and a servo/land decision (sec. II.B-C). Its
notable property (sec. III.B): "while the target is out of the screen due to disturbances, the
policy can drive the ROV until the target is back to the screen" — which a visual servo without
history cannot (sec. I). These episodes measure that against the fuzzy servo of paper 002.

One episode: a seeded world (currents and the simulator's random pushes on) with the vehicle
``start_altitude_m`` above the seabed looking at the organism nearest the cage centre
(``start_near="facing"``), armed in ALT_HOLD, ending at the first capture or ``max_time_s``.

* **policy**: every control step (``camera_hz``, simulated) the forward camera is rendered,
  JPEG-coded as the simulator's camera stream is, encoded by the gaze encoder, and
  :meth:`PolicyRunner.observe` steps on the features with the vehicle's time and depth; its
  axes go to ``set_pilot_input``, its pump to ``set_pump`` (as the stack's autonomous mode
  passes ``cmd/policy`` through to ArduSub).
* **fuzzy**: :func:`evaluation.servo.episodes.run_episode` on the same seed and start (ground-truth
  boxes by default, or the detector on rendered frames).

Both fly in an :class:`EvalWorld`: the world plus one :class:`ScriptedPush` (the rod push of the
paper's demonstrations, strong enough to swing the target out of the picture) and a
:class:`TargetWatch` that decides, from the truth boxes, whether a push (scripted or random) took
the target out of view and whether it came back within ``recover_s``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from services.simulator.world import World, WorldConfig

# The simulator's camera stream codes frames at this quality (services/simulator/runner.py,
# RunnerOptions.jpeg_quality): the demonstrations' features were computed on such frames.
JPEG_QUALITY = 85
# The policy's targets: captures within 60 s, its median time against the fuzzy servo's.
TARGETS = {"capture_rate": 0.8, "within_s": 60.0, "time_ratio": 1.5}
CAPTURE_KEY = f"capture_rate_{TARGETS['within_s']:g}s"


@dataclass(frozen=True)
class ScriptedPush:
    """A rod push on the bow: a sideways force with the yaw moment it makes, for ``duration_s``.

    ALT_HOLD holds the heading against a push (up to the thrusters' yaw authority), so a push
    of the random kind (40 N for 0.3 s) turns the vehicle a few degrees; 80 N with 45 N m for
    1 s swings it about 120 deg at hover and takes a target at the image centre out of view.
    The side (port or starboard) is drawn from the episode's seed: the same for both controllers.
    """

    at_s: float = 2.0
    force_n: float = 80.0
    moment_nm: float = 45.0
    duration_s: float = 1.0

    def side(self, seed: int) -> float:
        return 1.0 if np.random.default_rng([int(seed), 0x9057]).random() < 0.5 else -1.0

    def apply(self, world: World, side: float) -> None:
        yaw = math.radians(world.heading_deg)
        right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        world.push(tuple(side * self.force_n * right), self.duration_s, moment_ned=(0.0, 0.0, side * self.moment_nm))


@dataclass
class EvalSettings:
    max_time_s: float = 60.0
    camera_hz: float = 15.0          # the policy's control rate: the gaze encoder's rate (15 Hz met)
    servo_hz: float = 10.0           # the fuzzy servo's, as `servo eval` runs it
    start_altitude_m: float = 1.5    # the demonstrations' start (the simulator's default altitude)
    currents: bool = True
    pushes: bool = True              # the simulator's random pushes (40 N, 2 a minute)
    push: ScriptedPush | None = field(default_factory=ScriptedPush)
    recover_s: float = 10.0
    truth: bool = True               # the fuzzy servo's boxes: ground truth, else the detector


@dataclass
class PushEvent:
    push_s: float
    scripted: bool
    left_s: float                    # the first frame without the target
    back_s: float | None = None      # back in view (or captured) at
    recovered: bool = False
    by: str | None = None            # "view" or "capture"
    censored: bool = False           # the episode ended before recover_s had passed


class TargetWatch:
    """Did a push take the target out of the picture, and did it come back? Pure logic.

    A push counts when the target was in view as it began and the target then leaves the
    picture within ``window_s`` of it, gone at least ``min_absent_s`` (not a flicker at the edge).
    It is recovered when the target is back in view, or captured, within ``recover_s`` of leaving.
    Pushes while the target is out already join that event.
    """

    def __init__(self, target_id: int | None, recover_s: float = 10.0, window_s: float = 2.5,
                 min_absent_s: float = 0.2) -> None:
        self.target_id = target_id
        self.recover_s, self.window_s, self.min_absent_s = recover_s, window_s, min_absent_s
        self.pushes: list[tuple[float, bool]] = []
        self.events: list[PushEvent] = []
        self.target_captured = False
        self._candidates: list[tuple[float, bool]] = []
        self._absent_since: float | None = None
        self._gone = target_id is None
        self._open: PushEvent | None = None

    def on_push(self, t_s: float, scripted: bool) -> None:
        self.pushes.append((t_s, scripted))
        if not self._gone and self._open is None:
            self._candidates.append((t_s, scripted))

    def observe(self, t_s: float, visible: bool, captured: bool = False) -> None:
        if self.target_id is None or self.target_captured:
            return
        if self._open is not None and t_s - self._open.left_s > self.recover_s:
            self._open = None                       # not back in time: not recovered
        if captured:
            self.target_captured, self._gone = True, True
            self._close(t_s, "capture")
        elif visible:
            self._absent_since, self._gone = None, False
            self._close(t_s, "view")
        else:
            self._absent_since = t_s if self._absent_since is None else self._absent_since
            if not self._gone and t_s - self._absent_since >= self.min_absent_s - 1e-9:
                self._gone = True
                self._leave(self._absent_since)
        self._candidates = [c for c in self._candidates if t_s - c[0] <= self.window_s + self.min_absent_s]

    def finish(self, t_s: float) -> None:
        if self._open is not None:
            self._open.censored = t_s - self._open.left_s < self.recover_s

    def _leave(self, left_s: float) -> None:
        pushed = [c for c in self._candidates if c[0] <= left_s + 1e-9 and left_s - c[0] <= self.window_s]
        self._candidates = []
        if pushed:                                  # else it left for another reason (under the bow)
            self._open = PushEvent(pushed[0][0], pushed[0][1], left_s)
            self.events.append(self._open)

    def _close(self, t_s: float, by: str) -> None:
        if self._open is not None:
            self._open.back_s, self._open.recovered, self._open.by = t_s, True, by
            self._open = None


class EvalWorld(World):
    """The simulated world with the scripted push and the target watch stepping along."""

    def __init__(self, config: WorldConfig, script: ScriptedPush | None, recover_s: float = 10.0) -> None:
        super().__init__(config)
        self.script, self.scripted_push_s = script, None
        self._side = script.side(config.seed) if script is not None else 0.0
        self._target = self._initial_target()
        target_id = None if self._target is None else int(self.scene.organisms.object_id[self._target])
        self.watch = TargetWatch(target_id, recover_s)
        self.watch.observe(self.time_s, self._target_visible())

    def _initial_target(self) -> int | None:
        """The organism being approached: the one in view nearest the image centre at the start."""
        cam = self.config.camera_config
        boxes = self.truth_boxes()
        if not boxes:
            return None
        box = min(boxes, key=lambda b: math.hypot(b.x_min + b.x_max - cam.width, b.y_min + b.y_max - cam.height))
        return int(np.flatnonzero(self.scene.organisms.object_id == box.object_id)[0])

    def _target_visible(self) -> bool:
        target_id = self.watch.target_id
        return target_id is not None and any(b.object_id == target_id for b in self.truth_boxes())

    def step(self, dt: float) -> None:
        if self.script is not None and self.scripted_push_s is None and self.time_s >= self.script.at_s - 1e-9:
            self.script.apply(self, self._side)
            self.scripted_push_s = self.time_s
            self.watch.on_push(self.time_s, True)
        known = self.pushes.count
        super().step(dt)
        for _ in range(self.pushes.count - known):   # the simulator's random pushes in this step
            self.watch.on_push(self.time_s, False)
        captured = self._target is not None and not bool(self.scene.organisms.alive[self._target])
        self.watch.observe(self.time_s, self._target_visible(), captured)


@dataclass
class EpisodeRecord:
    seed: int
    controller: str                  # "policy" or "fuzzy"
    success: bool                    # a capture within max_time_s
    time_to_capture_s: float | None
    pushes: int                      # every push: the scripted one and the random ones
    out_of_view_pushes: int          # pushes that took the target out of view
    recovered: int                   # of those, the target back in view (or captured) within recover_s
    wall_s: float
    sim_time_s: float
    inputs: str                      # what the controller saw: the encoder's features, truth or detector boxes
    target_id: int | None = None
    target_captured: bool = False
    scripted_push_s: float | None = None
    landing_s: float | None = None   # policy: time with the landing decision latched
    events: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def make_world(seed: int, s: EvalSettings, camera: bool) -> EvalWorld:
    """The same world as the fuzzy servo's episode gets (``run_episode``'s config), with a camera."""
    config = WorldConfig(seed=seed, currents=s.currents, pushes=s.pushes, camera=camera,
                         start_altitude_m=s.start_altitude_m, start_near="facing")
    return EvalWorld(config, s.push, s.recover_s)


def frame_features(world: World, encoder) -> np.ndarray:
    """The gaze encoder's bottleneck of the forward camera now, as the live path computes it:
    rendered, JPEG-coded at the camera stream's quality, decoded to RGB, encoded."""
    from shared.jpeg import decode_image, encode_jpeg

    image_bgr, _ = world.render()
    return encoder.encode(decode_image(encode_jpeg(image_bgr, JPEG_QUALITY), "rgb")).features


def run_policy_episode(seed: int, runner, encoder, settings: EvalSettings | None = None,
                       world: EvalWorld | None = None) -> EpisodeRecord:
    """The policy flies one episode. ``runner``: a :class:`~services.policy.runner.PolicyRunner`
    (or anything with ``reset`` and ``observe``); ``encoder``: a gaze encoder (``encode``, ``name``);
    ``world``: one from :func:`make_world` for this seed, to look at afterwards (tests)."""
    s = settings or EvalSettings()
    t_wall = time.perf_counter()
    world = world or make_world(seed, s, camera=True)
    world.arm()
    world.set_mode("ALT_HOLD")
    runner.reset()                    # a new attempt: the LSTM starts afresh
    dt, captured_at, landing_s = 1.0 / s.camera_hz, None, 0.0
    while captured_at is None and world.time_s < s.max_time_s - 1e-9:
        out = runner.observe(world.time_s, frame_features(world, encoder), world.depth_m)
        # set_pilot_input takes MANUAL_CONTROL's x, y, z, r: surge, sway, heave, yaw, the policy's order
        world.set_pilot_input(out.surge, out.sway, out.heave, out.yaw)
        world.set_pump(out.pump)
        landing_s += dt if out.landing else 0.0
        world.step(dt)
        if world.pop_captures():
            captured_at = world.time_s
    return _record(world, "policy", captured_at, time.perf_counter() - t_wall,
                   f"gaze features ({getattr(encoder, 'name', 'encoder')})", landing_s=round(landing_s, 2))


def run_fuzzy_episode(seed: int, settings: EvalSettings | None = None, rules=None, detect=None,
                      detector_name: str = "detector") -> EpisodeRecord:
    """The fuzzy servo (``rules``: a RuleSet, default the shipped one) on the same seed and start."""
    from evaluation.servo.episodes import EpisodeSettings, run_episode
    from services.fuzzy_servo.controller import FuzzyPolicy
    from services.fuzzy_servo.rules import RuleSet

    s = settings or EvalSettings()
    worlds: list[EvalWorld] = []

    def factory(config: WorldConfig) -> EvalWorld:
        worlds.append(EvalWorld(config, s.push, s.recover_s))
        return worlds[-1]

    servo = EpisodeSettings(max_time_s=s.max_time_s, control_hz=s.servo_hz, currents=s.currents, pushes=s.pushes,
                            truth=s.truth, start_altitude_m=s.start_altitude_m, start_near="facing")
    result = run_episode(seed, FuzzyPolicy(rules or RuleSet.load_or_default(None)), servo, detect=detect,
                         detector_name=detector_name, world_factory=factory)
    inputs = "truth boxes" if s.truth else f"detector boxes ({detector_name})"
    return _record(worlds[0], "fuzzy", result.time_to_capture_s, result.wall_s, inputs)


def _record(world: EvalWorld, controller: str, captured_at: float | None, wall_s: float, inputs: str,
            **extra) -> EpisodeRecord:
    watch = world.watch
    watch.finish(world.time_s)
    return EpisodeRecord(
        seed=world.config.seed, controller=controller, success=captured_at is not None,
        time_to_capture_s=None if captured_at is None else round(captured_at, 3), pushes=len(watch.pushes),
        out_of_view_pushes=len(watch.events), recovered=sum(e.recovered for e in watch.events),
        wall_s=round(wall_s, 2), sim_time_s=round(world.time_s, 3), inputs=inputs, target_id=watch.target_id,
        target_captured=watch.target_captured,
        scripted_push_s=None if world.scripted_push_s is None else round(world.scripted_push_s, 3),
        events=[{k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(e).items()} for e in watch.events],
        **extra)


def summarise(records: list[EpisodeRecord]) -> dict:
    """One controller's episodes: capture rate, times, and the out-of-view pushes' outcome."""
    n = len(records)
    times = [r.time_to_capture_s for r in records if r.success]
    events = [e for r in records for e in r.events]
    pushed = [r for r in records if r.events]
    after = [r for r in pushed if r.success and r.time_to_capture_s > r.events[0]["push_s"]]
    out_s = [e["back_s"] - e["left_s"] for e in events if e["by"] == "view"]
    return {
        "episodes": n,
        "capture_rate": len(times) / n if n else 0.0,
        CAPTURE_KEY: sum(t <= TARGETS["within_s"] for t in times) / n if n else 0.0,
        "median_time_to_capture_s": _median(times),
        "mean_time_to_capture_s": float(np.mean(times)) if times else None,
        "pushes": sum(r.pushes for r in records),
        "out_of_view_pushes": len(events),
        "recovered": sum(e["recovered"] for e in events),
        "recovery_rate": sum(e["recovered"] for e in events) / len(events) if events else None,
        "censored": sum(e["censored"] for e in events),       # out of view when the episode ended early
        "median_time_out_of_view_s": _median(out_s),
        "episodes_pushed_out_of_view": len(pushed),
        "capture_after_push_rate": len(after) / len(pushed) if pushed else None,
        "wall_s": round(sum(r.wall_s for r in records), 1),
    }


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def verdict(summaries: dict[str, dict], max_time_s: float) -> dict:
    """The policy against its targets: capture >= 80 % within 60 s, median time to capture within
    1.5x the fuzzy servo's, recovery better than the fuzzy servo's (a higher recovery rate, or the
    same rate and a shorter median time out of view). ``met`` is None where it cannot be judged
    (a controller not flown, no out-of-view push, episodes too short to miss the capture target)."""
    p, f = summaries.get("policy"), summaries.get("fuzzy")
    ratio = time_ratio(summaries)
    checks = {
        "capture": {"target": ">= 80 % captured within 60 s", "value": None if p is None else p[CAPTURE_KEY],
                    "met": _capture_met(p, max_time_s)},
        "time": {"target": "median time to capture <= 1.5x the fuzzy servo's", "value": ratio,
                 "met": _time_met(p, f, ratio)},
        "recovery": {"target": "recovery better than the fuzzy servo's",
                     "value": None if p is None else p["recovery_rate"],
                     "fuzzy": None if f is None else f["recovery_rate"], "met": _better_recovery(p, f)},
    }
    judged = [c["met"] for c in checks.values()]
    return {**checks, "met": False if False in judged else None if None in judged else True}


def _capture_met(p: dict | None, max_time_s: float) -> bool | None:
    if p is None:
        return None
    if p[CAPTURE_KEY] >= TARGETS["capture_rate"]:
        return True
    return False if max_time_s >= TARGETS["within_s"] else None   # shorter episodes may miss later captures


def _time_met(p: dict | None, f: dict | None, ratio: float | None) -> bool | None:
    if not p or not f or not f["median_time_to_capture_s"]:
        return None
    if ratio is None:
        return False                                              # the policy captured nothing
    return ratio <= TARGETS["time_ratio"]


def time_ratio(summaries: dict[str, dict]) -> float | None:
    """The policy's median time to capture over the fuzzy servo's."""
    p, f = summaries.get("policy"), summaries.get("fuzzy")
    if not p or not f or p["median_time_to_capture_s"] is None or not f["median_time_to_capture_s"]:
        return None
    return p["median_time_to_capture_s"] / f["median_time_to_capture_s"]


def _better_recovery(p: dict | None, f: dict | None) -> bool | None:
    if not p or not f or p["recovery_rate"] is None or f["recovery_rate"] is None:
        return None
    if p["recovery_rate"] != f["recovery_rate"]:
        return p["recovery_rate"] > f["recovery_rate"]
    tp, tf = p["median_time_out_of_view_s"], f["median_time_out_of_view_s"]
    return tp is not None and tf is not None and tp < tf
