"""Policy service: paper 000's learned capture policy flying ``cmd/policy``.

Run alone: ``python -m services.policy.service`` (``trepang run policy``); docs/policy.md.

* **Inputs.** ``gaze/features`` (the gaze encoder's bottleneck and depth, paper 000 sec. II.B):
  latest wins — the Zenoh callback files each message into a one-slot mailbox and a worker
  steps the LSTM on it at once (:class:`~services.policy.runner.PolicyRunner`), then
  publishes the new command, so a frame's command leaves as soon as the LSTM has computed
  it. The latest ``control/mode`` (stale after ``mode_stale_s`` of host time), the latest
  ``vehicle/telemetry`` (its stamps are the vehicle clock) and ``capture/event`` (a capture
  ends the attempt).
* **Outputs.** ``cmd/policy`` (Command, source ``policy``, pump from the decision head) at
  ``rate_hz`` per vehicle second and once more per stepped frame; ``policy/state``
  (PolicyState: servo / land, P(land), the class, the model, why) at ``state_hz`` and on
  every change.
* **Neutral** (every axis 0, pump off) unless the mode is autonomous with the ``policy``
  controller, a model is loaded, the vehicle clock runs, and the newest stepped features
  are younger than ``features_stale_s`` of vehicle time and carry a valid depth. Bad input
  (features the model does not fit, a model that raises) is counted and logged and gives
  neutral; it never stops the service.
* **Reset.** The LSTM starts afresh on each entry into autonomous-policy (a new mode
  revision), on each ``capture/event``, when the features go stale, and on a model (re)load:
  the state it carries belongs to one attempt at one organism.
* **Clock** (DESIGN.md "Clocks"): the newest stamp of the telemetry and of the features'
  camera frames (:class:`~shared.clock.VehicleClock`); staleness, the LSTM's step count and
  the commands' stamps are on it. Host-clock backstop: a vehicle clock that has not advanced
  for ``clock_stale_s`` of host time means neutral.
* **No model** (missing or unreadable checkpoint): the service stays up in state
  ``degraded``, publishes neutral and a PolicyState whose ``model_error`` says what to do,
  and loads the file when it appears or changes; the control plane refuses autonomous with
  the policy controller meanwhile. A bad replacement for a working model keeps the working one.

The pilot always wins: the gateway hands control back on pilot input beyond its dead-band
whatever this service publishes (services/vehicle_gateway/arbitration.py).
"""

from __future__ import annotations

import collections
import math
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field, model_validator

from shared import topics
from shared.clock import FixedRateLoop, VehicleClock
from shared.checkpoints import FileWatch
from shared.runtime import Service, run_service
from shared.schemas import (CaptureEvent, Command, CommandSource, Controller, GazeFeatures, OperatingMode,
                            PolicyState)
from shared.settings import ServiceSettings

if TYPE_CHECKING:
    from services.policy.runner import PolicyOutput, PolicyRunner

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"
MODEL_DROP_KEY = "policy/model"   # the drop counter's key for steps the model failed


class PolicySettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "policy"

    model: Path = Field(DEFAULT_MODEL, description="policy checkpoint (`trepang policy train`: its best.pt); "
                        "the service waits for the file when it is missing")
    rate_hz: float = Field(25.0, ge=5.0, le=100.0, description="cmd/policy rate per vehicle second (the "
                           "gateway's output rate); each stepped frame also publishes its command at once")
    state_hz: float = Field(5.0, gt=0.0, le=25.0, description="policy/state rate (also published on every change)")
    features_stale_s: float = Field(0.5, gt=0.0, description="features older than this (vehicle seconds): "
                                    "neutral, and the LSTM starts afresh")
    mode_stale_s: float = Field(3.0, gt=0.0, description="a mode older than this (host seconds) is no mode: neutral")
    clock_stale_s: float = Field(1.0, gt=0.0, description="host-clock backstop: the vehicle clock (telemetry and "
                                 "frame stamps) not advancing for this long of host time means neutral")
    threads: int = Field(1, ge=0, description="torch CPU threads (0: torch's default); 1 shares 2 cores best")
    reload_check_s: float = Field(2.0, gt=0.0, description="how often the checkpoint file is checked for changes")
    landing_enter_p: float = Field(0.6, gt=0.0, lt=1.0, description="landing starts when P(land) stays above this ...")
    landing_enter_steps: int = Field(3, ge=1, description="... for this many LSTM steps")
    landing_leave_p: float = Field(0.3, gt=0.0, lt=1.0, description="landing ends when P(land) stays below this ...")
    landing_leave_steps: int = Field(10, ge=1, description="... for this many LSTM steps")
    landing_descend_heave: float = Field(-0.4, ge=-1.0, le=0.0, description="while landing the heave is at most "
                                         "this (descend) and the pump runs")
    max_catchup_steps: int = Field(33, ge=1, description="a gap between frames longer than this many LSTM steps "
                                   "restarts the LSTM instead of catching up")

    @model_validator(mode="after")
    def _hysteresis(self) -> "PolicySettings":
        if self.landing_leave_p >= self.landing_enter_p:
            raise ValueError(f"landing_leave_p ({self.landing_leave_p}) must be below landing_enter_p "
                             f"({self.landing_enter_p}): the latch needs hysteresis")
        return self


class PolicyService(Service):
    """Paper 000's LSTM policy: gaze features + depth -> cmd/policy and the landing decision."""

    Settings = PolicySettings
    description = "learned capture policy (paper 000): gaze features + depth -> LSTM -> cmd/policy"

    def start(self) -> None:
        import torch

        s: PolicySettings = self.settings
        if s.threads:
            torch.set_num_threads(s.threads)
        self.runner: PolicyRunner | None = None
        self.model_error = ""
        self.rejected_model = ""
        self._model_file = FileWatch(self.settings.model)
        self.counts: collections.Counter = collections.Counter()
        self._latencies: collections.deque[float] = collections.deque(maxlen=500)
        self._lock = threading.Lock()          # the runner, the decision state and the publishers' order
        self._cond = threading.Condition()     # the features mailbox
        self._pending: tuple[GazeFeatures, float] | None = None
        self._capture_pending = False
        self.clock = VehicleClock()
        self._clock_resets = 0
        self._out: PolicyOutput | None = None  # the newest output from fresh features; None: neutral
        self._out_t: float | None = None       # vehicle time of the frame it answers
        self._why_neutral = "waiting for gaze features"
        self._features_t: float | None = None  # vehicle time of the newest features received
        self._active = False
        self._revision: int | None = None
        self._last_state_key: tuple | None = None
        self._ticks = 0
        self._load_model(initial=True)
        self.mode = self.bus.input(topics.MODE)
        self.telemetry = self.bus.input(topics.TELEMETRY)
        self.bus.input(topics.CAPTURE, self._on_capture)
        # gaze/features is declared "latest": the mailbox below is that, with a wake-up
        self.bus.subscribe(topics.GAZE_FEATURES, self._on_features)
        self._features_key = self.bus.key(topics.GAZE_FEATURES)
        self.cmd_pub = self.bus.publisher(topics.CMD_POLICY)
        self.state_pub = self.bus.publisher(topics.POLICY_STATE)

    # ------------------------------------------------------------------ model
    def _landing(self):
        from services.policy.runner import LandingConfig

        s: PolicySettings = self.settings
        return LandingConfig(enter_p=s.landing_enter_p, enter_steps=s.landing_enter_steps, leave_p=s.landing_leave_p,
                             leave_steps=s.landing_leave_steps, descend_heave=s.landing_descend_heave,
                             max_catchup_steps=s.max_catchup_steps)

    def _load_model(self, initial: bool = False) -> None:
        """Load (or reload) the checkpoint outside the lock, then swap it in: a load takes
        longer than a control period, and the loop keeps publishing meanwhile."""
        from services.policy.checkpoint import CheckpointError
        from services.policy.runner import PolicyRunner

        path = Path(self.settings.model)
        self._model_file.mark()
        try:
            runner = PolicyRunner(path, self._landing())
        except (CheckpointError, OSError, ValueError, RuntimeError) as exc:
            with self._lock:
                if self.runner is None:
                    self.model_error, self.state = str(exc), "degraded"
                    self.log.error("no usable policy model, commanding neutral until %s is fixed: %s", path, exc)
                else:
                    self.rejected_model = str(exc)
                    self.log.error("new checkpoint rejected, keeping %s: %s", self.runner.name, exc)
            return
        with self._lock:
            self.runner, self.model_error, self.rejected_model, self.state = runner, "", "", "running"
            self._reset("a new model")
        self.log.info("%s policy model %s (%d features, LSTM %d x %d, steps at %g Hz)",
                      "loaded" if initial else "reloaded", runner.name, runner.model.cfg.feature_dim,
                      runner.model.cfg.layers, runner.model.cfg.hidden, runner.fps)

    def _check_reload(self) -> None:
        if self._model_file.changed():
            self._load_model()

    # ------------------------------------------------------------------ inputs (Zenoh threads: keep short)
    def _on_features(self, features: GazeFeatures) -> None:
        self.counts["received"] += 1
        with self._cond:
            if self._pending is not None:
                self.counts["dropped_stale"] += 1
            self._pending = (features, time.perf_counter())
            self._cond.notify()

    def _on_capture(self, event: CaptureEvent) -> None:
        self._capture_pending = True   # the next step or tick resets, under the lock

    # ------------------------------------------------------------------ decisions (under self._lock)
    def _reset(self, why: str) -> None:
        if self.runner is not None:
            self.runner.reset()
        self._out, self._out_t = None, None
        self._why_neutral = f"waiting for gaze features ({why})"
        self.counts["resets"] += 1

    def _clear(self, why: str) -> None:
        """No command to give: neutral until the next good frame (the LSTM's memory stays, and
        ages out as stale features do)."""
        self._out, self._why_neutral = None, why

    def _now(self) -> float | None:
        """The vehicle clock, with the telemetry folded in; None when unknown or stalled."""
        tele = self.telemetry.get()
        if tele is not None:
            self.clock.observe_ns(tele.stamp_ns)
        if self.clock.resets != self._clock_resets:   # a rebooted vehicle: its past is not ours
            self._clock_resets = self.clock.resets
            self._reset("the vehicle clock jumped back")
        now = self.clock.now()
        if now is None or self.clock.stalled_for() > self.settings.clock_stale_s:
            return None
        return now

    def _follow_mode(self) -> str:
        """'' when the mode is autonomous with the policy controller, else why not. Each entry
        (a new mode revision) and each capture starts a new attempt: the LSTM's memory is of one."""
        mode = self.mode.fresh(self.settings.mode_stale_s)
        active = mode is not None and mode.mode is OperatingMode.autonomous and mode.controller is Controller.policy
        if active and (not self._active or mode.revision != self._revision):
            self._reset("entered autonomous with the policy controller")
        self._active, self._revision = active, (mode.revision if active else None)
        if self._capture_pending:
            self._capture_pending = False
            self._reset("a capture: the next attempt")
        if active:
            return ""
        if mode is None:
            return "no mode from the control plane"
        if mode.mode is OperatingMode.autonomous:
            return f"autonomous with the {mode.controller.value} controller"
        return f"mode is {mode.mode.value}"

    def _blocked(self, now: float | None) -> str:
        """Why no command may be given now, whatever the features ('' if one may)."""
        why = self._follow_mode()
        if self.runner is None:
            why = "no policy model loaded"
        elif now is None:
            why = "no vehicle clock: telemetry and features stopped"
        if why:
            self._out = None
        return why

    def _decide(self, now: float | None) -> tuple[Command, PolicyState]:
        """One tick: the newest fresh output, or neutral with the reason. Features older than
        ``features_stale_s`` end the attempt: the LSTM must not bridge a gap it never saw."""
        why = self._blocked(now)
        if not why and self._out_t is not None and now - self._out_t > self.settings.features_stale_s:
            self.counts["stale"] += 1
            self._reset("the features went stale")
        if not why and self._out is None:
            why = self._why_neutral
        return self._messages(None if why else self._out, now, why)

    def _step(self, features: GazeFeatures) -> tuple[Command, PolicyState] | None:
        """A new frame's features: step the LSTM; the messages to publish now, or None (nothing changed)."""
        t = (features.frame_stamp_ns or features.stamp_ns) / 1e9
        self.clock.observe(t)
        self._features_t = t
        now = self._now()
        if self._blocked(now):
            return None
        if now - t > self.settings.features_stale_s:
            self.counts["stale_on_arrival"] += 1
            return None
        if not features.depth_valid:
            self.counts["no_depth"] += 1
            self._clear("no depth in the gaze features (the encoder had no fresh telemetry)")
            return self._messages(None, now, self._why_neutral)
        learned_on = self.runner.encoder.get("model")
        if learned_on and features.model and features.model != learned_on:
            # another gaze model's bottleneck has the right size and the wrong meaning
            self.counts["wrong_encoder"] += 1
            self.bus.count_drop(self._features_key, f"features seq {features.seq} from {features.model}")
            self._clear(f"features from the gaze model {features.model}, the policy learned on {learned_on}: "
                        "run the encoder with that model or train the policy on its features")
            return self._messages(None, now, self._why_neutral)
        try:
            out = self.runner.observe(t, np.asarray(features.features, np.float32), features.depth_m)
        except ValueError as exc:   # features the model does not fit (size, non-finite depth)
            self.counts["bad_features"] += 1
            self.bus.count_drop(self._features_key, f"features seq {features.seq}: {exc}")
            self._clear(f"features refused: {exc}")
            return self._messages(None, now, self._why_neutral)
        except Exception as exc:    # a model that raises must not end the service, nor move the vehicle
            self.counts["model_errors"] += 1
            self.bus.count_drop(MODEL_DROP_KEY, f"the policy model failed: {type(exc).__name__}: {exc}")
            self._reset("the model failed")
            self._clear(f"the model failed: {type(exc).__name__}")
            return self._messages(None, now, self._why_neutral)
        self.counts["steps"] += out.steps
        self.counts["frames"] += 1
        self._out, self._out_t = out, t
        return self._messages(out, now, "")

    def _messages(self, out: PolicyOutput | None, now: float | None, why: str) -> tuple[Command, PolicyState]:
        stamp = 0 if now is None else round(now * 1e9)   # 0: the publisher stamps with the host clock
        command = Command(source=CommandSource.policy, stamp_ns=stamp)
        if out is not None:
            axes = (out.surge, out.sway, out.heave, out.yaw)
            if all(math.isfinite(a) and -1.0 <= a <= 1.0 for a in axes):
                command = Command(surge=out.surge, sway=out.sway, heave=out.heave, yaw=out.yaw, pump=out.pump,
                                  source=CommandSource.policy, stamp_ns=stamp)
            else:   # cannot happen (the class table is clipped); never send it if it does
                self.bus.count_drop(MODEL_DROP_KEY, f"command out of range replaced by neutral: {axes}")
                out, why = None, "the model's command was out of range"
        age = None if self._features_t is None or now is None else max(0.0, now - self._features_t)
        state = PolicyState(
            stamp_ns=stamp, phase="idle" if out is None else ("land" if out.landing else "servo"),
            p_land=0.0 if out is None else min(1.0, max(0.0, out.p_land)),
            command_class=None if out is None else out.command_class,
            model=self.runner.name if self.runner is not None else "", model_error=self.model_error,
            features_age_s=age,
            reason=why or ("landing decision: descend and pump" if out.landing else "servoing on the gaze features"))
        return command, state

    # ------------------------------------------------------------------ publishing
    def _publish(self, command: Command, state: PolicyState, tick: bool) -> None:
        """Under the lock, so that a tick never publishes an older decision after a newer step's."""
        self.cmd_pub.put(command)
        self.counts["commands"] += 1
        if not command.is_neutral() or command.pump:
            self.counts["active_commands"] += 1
        key = (state.phase, state.model, state.model_error, state.reason)
        every = max(1, round(self.settings.rate_hz / self.settings.state_hz))
        if key != self._last_state_key or (tick and self._ticks % every == 0):
            self.state_pub.put(state)
            self._last_state_key = key

    def _tick(self) -> None:
        with self._lock:
            self._ticks += 1
            try:
                command, state = self._decide(self._now())
            except Exception:
                self.counts["errors"] += 1
                self.log.exception("policy tick failed; publishing neutral")
                self._out = None
                command, state = Command(source=CommandSource.policy), PolicyState(reason="tick failed")
            self._publish(command, state, tick=True)

    def _handle(self, features: GazeFeatures, received: float) -> None:
        with self._lock:
            try:
                messages = self._step(features)
            except Exception:
                self.counts["errors"] += 1
                self.log.exception("policy step failed; publishing neutral")
                self._out = None
                messages = Command(source=CommandSource.policy), PolicyState(reason="step failed")
            if messages is not None:
                self._publish(*messages, tick=False)
                self._latencies.append((time.perf_counter() - received) * 1000.0)

    def _work(self, stop: threading.Event) -> None:
        while not stop.is_set():
            with self._cond:
                if self._pending is None:
                    self._cond.wait(0.1)
                item, self._pending = self._pending, None
            if item is not None:
                self._handle(*item)

    def run(self, stop: threading.Event) -> None:
        worker = threading.Thread(target=self._work, args=(stop,), name="policy-steps", daemon=True)
        worker.start()
        self.loop = FixedRateLoop(self.settings.rate_hz)
        next_reload = time.monotonic() + self.settings.reload_check_s

        def once() -> None:
            nonlocal next_reload
            self._tick()
            # the checkpoint file is housekeeping, not control: the host clock is right for it
            if time.monotonic() >= next_reload:
                self._check_reload()
                next_reload = time.monotonic() + self.settings.reload_check_s

        self.loop.run(stop, once)
        worker.join(1.0)

    def stats_detail(self) -> dict[str, Any]:
        if not hasattr(self, "counts"):
            return {}
        lat = np.asarray(self._latencies) if self._latencies else np.zeros(0)
        runner = self.runner
        return {
            **{k: int(v) for k, v in self.counts.items()},
            "phase": "idle" if self._out is None else ("land" if self._out.landing else "servo"),
            "model": runner.name if runner is not None else None,
            "model_error": self.model_error, "rejected_model": self.rejected_model,
            "latency_p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            "latency_p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
            "vehicle_time_s": self.clock.now(), "late_ticks": getattr(getattr(self, "loop", None), "late", 0),
        }


if __name__ == "__main__":
    sys.exit(run_service(PolicyService))
