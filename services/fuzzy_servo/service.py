"""Fuzzy servo service: wires the capture controller (controller.py) to the bus.

Inputs (explicit policies): the latest ``detector/detections``, the latest
``vehicle/telemetry`` and the latest ``control/mode``, each with its age on this
host's clock (a silent source ages even if its stamps lie); ``capture/event``
as a callback (the capture confirmation); the latest ``gaze/selection`` (gaze tasking's
selected organism, paper 001 sec. IV-D), aged on this host's clock like the mode.

Target: with ``ModeState.target`` "gaze" the controller goes for the pilot's gaze selection
alone (``CaptureController.set_target_mode``): the message becomes a
:class:`~services.fuzzy_servo.controller.GazeTarget` (box, frame, range), none when its state
is "none", it has no box, or it is older than ``gaze_stale_s``; then the servo searches and
acquires nothing. The selection's ``range_m`` replaces the box-size range in the pump check
while its box is the target's. The pilot's stick still wins: that is the gateway's arbitration.

Clock (DESIGN.md "Clocks"): the controller runs on the vehicle clock, the newest
stamp of the telemetry (the gateway stamps it with the autopilot's clock) and of the
images the detections come from (:class:`shared.clock.VehicleClock`). Its ``now_s``,
its dt and the staleness of the detections are differences of stamps, never of this
host's clock, so a loaded machine or ``--speedup`` changes how fast a run goes, not
what it does. The controller steps once per advance of that clock. Host-clock
backstop: if the vehicle clock has not advanced for ``clock_stale_s`` of host time
(link lost, gateway or bus silent) the command is neutral.

Outputs: ``cmd/servo`` (Command, source ``servo``, stamped on the vehicle clock) at
``rate_hz`` per vehicle second (20 Hz by default; ``TREPANG_SPEEDUP`` times that on
the host) — the controller's command only while the mode is autonomous with the
fuzzy controller and fresh, neutral otherwise; ``servo/state`` (ServoState:
phase, target, pixel errors, grid area, captures) at the same rate.

Run alone: ``python -m services.fuzzy_servo.service`` (``trepang run fuzzy_servo``).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from services.fuzzy_servo.controller import (Box, CaptureController, Frame, FuzzyPolicy, GazeTarget, ServoConfig,
                                             VehicleView)
from services.fuzzy_servo.image_grid import ImageGrid
from services.fuzzy_servo.rules import RuleSet
from services.fuzzy_servo.search import SearchConfig, WorkArea
from shared import topics
from shared.clock import FixedRateLoop, VehicleClock
from shared.runtime import Service, run_service
from shared.schemas import BoundingBox, Command, CommandSource, Controller, OperatingMode, ServoState, finite_or_none
from shared.settings import ServiceSettings, write_atomic


class FuzzyServoSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "fuzzy_servo"

    rate_hz: float = Field(20.0, ge=20.0, le=100.0, description="command and state publication rate (>= 20 Hz)")
    rules: Path | None = Field(None, description="rule set file (JSON from `trepang servo tune`); "
                                                 "default: the shipped services/fuzzy_servo/rules/default.json")
    learning: bool = Field(False, description="refine the rule consequents online by Q-learning (eq. 20-23)")
    explore: float = Field(0.05, ge=0.0, le=1.0, description="exploration rate of online learning")
    save_learned_s: float = Field(30.0, gt=0.0, description="with learning on, save the refined rules this often "
                                                          "to <state_dir>/fuzzy_servo/learned.json")
    mode_stale_s: float = Field(3.0, gt=0.0, description="a mode older than this is no mode: neutral")
    telemetry_stale_s: float = Field(1.0, gt=0.0, description="telemetry older than this is not used")
    detections_stale_s: float = Field(0.6, gt=0.0, description="detections older than this are no detections")
    lost_timeout_s: float = Field(1.2, gt=0.0, description="target unseen this long: back to search")
    gaze_stale_s: float = Field(2.0, gt=0.0, description=(
        "a gaze selection older than this (host seconds) is none: gaze tasking sends it with every detection "
        "frame while it holds one, and its none once a second"))
    clock_stale_s: float = Field(1.0, gt=0.0, description=(
        "host-clock backstop: the vehicle clock (telemetry and image stamps) not advancing for this long "
        "of host time means neutral"))
    min_score: float = Field(ServoConfig.min_score, ge=0.0, le=1.0,
                             description="a new target needs this score (the detector must publish from track_score)")
    track_score: float = Field(ServoConfig.track_score, ge=0.0, le=1.0,
                               description="an acquired target stays tracked down to this score (hysteresis)")
    desired_v: float = Field(0.88, gt=0.0, lt=1.0, description="desired image row of the target, fraction of height")
    work_area: list[tuple[float, float]] | None = Field(
        None, description="the search's work area: a convex polygon of (north, east) vertices in metres, in the "
                          "position estimator's frame (JSON); default a square of work_area_size_m on the origin")
    work_area_size_m: float = Field(15.0, gt=0.0, le=10000.0,
                                    description="side of the default square work area (the simulator's net cage, "
                                                "centred on the estimator's origin)")
    work_area_margin_m: float = Field(1.0, ge=0.0, le=100.0, description="distance the search keeps from its edges")
    search_altitude_m: float = Field(SearchConfig.search_altitude_m, gt=0.2, le=10.0,
                                     description="height above the seabed the search holds (where the detector sees best)")


@dataclass
class _Step:
    """The last controller step: its vehicle time and what it output (repeated until the clock advances)."""

    now: float
    command: Command
    state: ServoState


class FuzzyServoService(Service):
    """IT2 fuzzy visual servo (paper 002 section IV): detections + telemetry -> cmd/servo."""

    Settings = FuzzyServoSettings

    def start(self) -> None:
        s: FuzzyServoSettings = self.settings
        self.rules = RuleSet.load_or_default(s.rules)
        self.policy = FuzzyPolicy(self.rules, learning=s.learning, explore=s.explore)
        config = ServoConfig(grid=ImageGrid(desired_v=s.desired_v), stale_s=s.detections_stale_s,
                             lost_timeout_s=s.lost_timeout_s, min_score=s.min_score,
                             track_score=s.track_score,
                             search=SearchConfig(area=self._work_area(s), search_altitude_m=s.search_altitude_m))
        self.controller = CaptureController(self.policy, config)
        self._lock = threading.Lock()
        self._captures_pending = 0
        self.detections = self.bus.latest(topics.DETECTIONS)
        self.telemetry = self.bus.latest(topics.TELEMETRY)
        self.mode = self.bus.latest(topics.MODE)
        self.gaze = self.bus.input(topics.GAZE_SELECTION)
        self.bus.subscribe(topics.CAPTURE, self._on_capture)
        self.cmd_pub = self.bus.publisher(topics.CMD_SERVO)
        self.state_pub = self.bus.publisher(topics.SERVO_STATE)
        self.detections_key = self.bus.key(topics.DETECTIONS)
        self.commands = 0
        self.active_commands = 0
        self.clock = VehicleClock()
        self._last_step: _Step | None = None
        self.steps = 0
        self.clock_stalls = 0
        self._reported_rejects: dict[str, int] = {}
        self.log.info("rule set %r (%d rules), online learning %s", self.rules.name, self.policy.fls.n_rules,
                      "on" if s.learning else "off")

    @staticmethod
    def _work_area(s: FuzzyServoSettings) -> WorkArea:
        """The settings' polygon, else the square cage; a bad polygon stops the start with its reason."""
        if s.work_area is None:
            return WorkArea.cage(s.work_area_size_m, s.work_area_margin_m)
        return WorkArea(tuple(tuple(map(float, v)) for v in s.work_area), s.work_area_margin_m)

    def _on_capture(self, event) -> None:
        with self._lock:
            self._captures_pending += 1

    def _active(self) -> bool:
        mode = self.mode.fresh(self.settings.mode_stale_s)
        return mode is not None and mode.mode is OperatingMode.autonomous and mode.controller is Controller.fuzzy

    def _target_mode(self) -> str:
        mode = self.mode.fresh(self.settings.mode_stale_s)
        return mode.target if mode is not None else "any"

    def _gaze_target(self) -> GazeTarget | None:
        """The fresh gaze selection as the controller takes it; None when nothing is selected."""
        sel = self.gaze.fresh(self.settings.gaze_stale_s)
        if sel is None or sel.state == "none" or sel.box is None:
            return None
        stamp_s = sel.image_stamp_ns / 1e9 if sel.image_stamp_ns else None   # 0: gaze tasking did not say
        return GazeTarget(track_id=sel.track_id, box=Box.of(sel.box), width=sel.width, height=sel.height,
                          image_seq=sel.image_seq, image_stamp_s=stamp_s, range_m=sel.range_m, state=sel.state)

    def _vehicle(self) -> VehicleView:
        tele = self.telemetry.fresh(self.settings.telemetry_stale_s)
        if tele is None:
            return VehicleView()
        north = east = None
        position = tele.position
        if position is not None and position.valid:   # an estimate the autopilot does not trust is none
            north, east = position.north_m, position.east_m
        return VehicleView(tele.depth_m, tele.heading_deg, tele.roll_rad, tele.pitch_rad, north_m=north, east_m=east,
                           altitude_m=tele.altitude_m)

    def _read_clock(self) -> float | None:
        """Fold the newest stamps into the vehicle clock; its reading, or None when it is
        unknown or stalled on the host clock (the backstop)."""
        tele = self.telemetry.get()
        if tele is not None:
            self.clock.observe_ns(tele.stamp_ns)
        det = self.detections.get()
        if det is not None:
            self.clock.observe_ns(det.image_stamp_ns)
        now = self.clock.now()
        if now is None or self.clock.stalled_for() > self.settings.clock_stale_s:
            return None
        return now

    def tick(self) -> tuple[Command, ServoState]:
        """One period of the loop: step the controller if the vehicle clock advanced, else
        repeat the last step's output; neutral when the vehicle clock is unknown or stalled."""
        now = self._read_clock()
        if now is None:
            if self._last_step is not None:
                self.clock_stalls += 1
            self._last_step = None
            state = ServoState(phase="idle", captured=self.controller.captured,
                               reason="no vehicle clock: telemetry and images stopped")
            return Command(source=CommandSource.servo), state
        # a mode change applies at once; a control step needs new vehicle time (its dt > 0)
        if self._last_step is None or now > self._last_step.now or not self._active():
            command, state = self.step(now)
            stamp = round(now * 1e9)
            command.stamp_ns = state.stamp_ns = stamp
            self._last_step = _Step(now, command, state)
            self.steps += 1
        last = self._last_step
        return last.command.model_copy(), last.state.model_copy()

    def step(self, now: float) -> tuple[Command, ServoState]:
        """One control step at ``now`` on the vehicle clock (s): the command and the state to publish."""
        active = self._active()
        vehicle = self._vehicle()
        c = self.controller
        with self._lock:
            pending, self._captures_pending = self._captures_pending, 0
        if not active:
            c.disable(now)
            command = Command(source=CommandSource.servo)
            return command, ServoState(phase="idle", captured=c.captured)
        c.enable(now, vehicle)
        c.set_target_mode(self._target_mode())
        for _ in range(pending):
            c.notify_capture()
        det = self.detections.get()
        frame = None
        if det is not None:  # its time is the image's stamp: staleness on the vehicle clock
            frame = Frame(det.boxes, det.width, det.height, det.image_stamp_ns / 1e9, det.seq,
                          key=(det.detector, det.seq, det.stamp_ns, det.image_seq), image_seq=det.image_seq)
        out = c.step(now, frame, vehicle, self._gaze_target())
        self._report_rejects()
        axes = out.axes
        if not np.all(np.isfinite(axes)):  # cannot happen by construction; never send it if it does
            self.bus.count_drop("fuzzy_servo/output", "non-finite command replaced by neutral")
            axes = np.zeros(4)
        command = Command(surge=float(axes[0]), sway=float(axes[1]), heave=float(axes[2]), yaw=float(axes[3]),
                          pump=bool(out.pump), source=CommandSource.servo)
        target = None
        if out.target is not None:
            t = out.target
            target = BoundingBox(x_min=t.x_min, y_min=t.y_min, x_max=t.x_max, y_max=t.y_max, label=t.label or "unknown",
                                 score=min(1.0, max(0.0, t.score)))
        state = ServoState(phase=out.phase, target=target if out.phase not in ("search", "idle") else None,
                           error_x_px=None if out.error_px is None else float(out.error_px[0]),
                           error_y_px=None if out.error_px is None else float(out.error_px[1]),
                           area=out.area, captured=out.captured,
                           reason=out.reason,
                           depth_error_m=finite_or_none(out.e_d), seabed_depth_m=finite_or_none(out.seabed_depth_m),
                           range_m=finite_or_none(out.range_m))
        return command, state

    def _report_rejects(self) -> None:
        for reason, count in self.controller.rejected.items():
            new = count - self._reported_rejects.get(reason, 0)
            for _ in range(new):
                self.bus.count_drop(self.detections_key, reason)
            self._reported_rejects[reason] = count

    def run(self, stop: threading.Event) -> None:
        self.loop = FixedRateLoop(self.settings.rate_hz)
        last_save = time.monotonic()

        def once() -> None:
            nonlocal last_save
            try:
                command, state = self.tick()
                self.cmd_pub.put(command)
                self.state_pub.put(state)
                self.commands += 1
                if state.phase != "idle":
                    self.active_commands += 1
            except Exception:
                self.log.exception("control step failed; publishing neutral")
                self._last_step = None
                self.cmd_pub.put(Command(source=CommandSource.servo))
            # saving the learned rules is housekeeping, not control: the host clock is right for it
            if self.settings.learning and time.monotonic() - last_save >= self.settings.save_learned_s:
                self._save_learned()
                last_save = time.monotonic()

        self.loop.run(stop, once)

    def _save_learned(self) -> None:
        try:
            path = Path(self.settings.state_dir) / "fuzzy_servo" / "learned.json"
            learned = self.policy.learned_rules("learned-online", method="online Q-learning (eq. 20-23)",
                                                base=self.rules.name, updates=self.policy.learner.updates)
            write_atomic(path, learned.model_dump_json(indent=2))
        except Exception:
            self.log.exception("could not save the learned rules")

    def close(self) -> None:
        if getattr(self, "policy", None) is not None and self.settings.learning and self.policy.learner.updates:
            self._save_learned()

    def stats_detail(self) -> dict[str, Any]:
        if not hasattr(self, "controller"):
            return {}
        c = self.controller
        return {"phase": c.phase, "captured": c.captured, "attempts": c.attempts, "touchdowns": c.touchdowns,
                "rules": self.rules.name,
                "learning": self.settings.learning, "commands": self.commands, "steps": self.steps,
                "clock_stalls": self.clock_stalls, "vehicle_time_s": self.clock.now(),
                "active_commands": self.active_commands, "rejected": dict(c.rejected),
                "target_mode": c.target_mode,
                "search": {"frame": c.planner.frame, "bridging": c.planner.bridging,
                           "cells_searched": round(c.planner.coverage.fraction_searched, 3),
                           "sightings": len(c.planner.memory.sightings),
                           "pending": len(c.planner.memory.pending())}}


if __name__ == "__main__":
    sys.exit(run_service(FuzzyServoService))
