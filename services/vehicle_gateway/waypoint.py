"""The goto of hybrid mode: drive to ``ModeState.waypoint`` holding depth, then hold there.
Pure logic: no bus, no MAVLink (the arbiter runs it; :mod:`.arbitration`'s docstring says
how it fits the hybrid holds).

Paper 001 (sec. V-C) turns the operator's gaze into a 3-D waypoint and says only that the
robot "executes a maneuver to position itself along the human-gaze direction"; paper 002's
hybrid mode holds depth and heading while the pilot drives. Neither gives a controller.
Ours, stated once:

* **With a position estimate** (the autopilot's LOCAL_POSITION_NED, a DVL's dead reckoning;
  the waypoint in its NED frame, or a body-frame waypoint placed in it when the goto starts):
  the error to the waypoint is taken into the body frame (forward, right) and each axis
  gets ``stick = sign(e) * min(s_max, s_min + k * (|e| - d_b)) - k_v * v`` (0 inside the
  dead band ``d_b`` = 8 cm), the pair scaled down to ``s_max`` (0.5) when it is longer;
  ``k`` = 0.5 per metre, ``k_v`` = 0.5 per m/s of the estimate's own velocity (damping).
  ``s_min`` (0.2) is the thrusters' dead zone and a margin: a smaller stick hardly moves
  the vehicle (measured on Trepang's simulator in ALT_HOLD: surge 0.10 -> 7 mm/s, 0.15 ->
  43 mm/s, 0.2 -> 90 mm/s, 0.3 -> 0.17 m/s), so an approach that fades below it stalls
  short of the waypoint. While the vehicle is farther than ``turn_within_m`` (1 m) the
  heading setpoint is the bearing to the waypoint, so it drives there nose first (the
  camera looking where it goes, as the pilot would); closer, the bearing swings too fast to
  follow and the heading is kept. The vehicle has *arrived* within ``arrive_m`` (0.3 m) and
  then holds the place on the same law plus an integral of the NED error (0.05 stick per
  m s, at most 0.2: a steady current's push, which the proportional law alone leaves as an
  offset of 0.1-0.2 m); pushed off beyond ``arrive_m`` it is *holding* (being brought back),
  never turned round again. On the simulator (still water and with its currents) a 3.6 m
  goto arrives in 13-14 s and stays within 0.25 m of the place.
* **Without a position estimate** (paper 002's DVL-less ROV; the waypoint in the body
  frame of the vehicle when it was set): turn to the bearing, then surge ``body_surge``
  for ``(distance - body_coast_m) / body_speed_mps``, then stop and hold depth and heading.
  An open-loop run: its error grows with currents and with the distance.
* A NED waypoint with no valid estimate (lost mid-way: the DVL lost the bottom) stops the
  vehicle where it is (depth and heading held) until the estimate comes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from shared.angles import wrap_deg_180
from shared.schemas import Waypoint

GotoState = Literal["driving", "arrived", "holding", "no_position"]


@dataclass
class WaypointConfig:
    arrive_m: float = 0.3              # within this the vehicle has arrived
    turn_within_m: float = 1.0         # farther: heading towards the waypoint
    gain: float = 0.5                  # stick per metre of body-frame error, beyond the dead band
    max_stick: float = 0.5             # surge and sway together: about 0.3 m/s on the simulator
    min_stick: float = 0.2             # the thrusters' dead zone, and a margin (module docstring)
    dead_band_m: float = 0.08          # per body axis: inside it, no stick (the hold does not dither)
    damping: float = 0.5               # stick per m/s of the estimate's velocity
    integral_gain: float = 0.05        # holding: stick per metre-second of NED error (a current's push) ...
    integral_max: float = 0.2          # ... at most this much stick
    # Without a position estimate: the dead-reckoned run. Measured on Trepang's simulator
    # (services/simulator/world.py, still water, ALT_HOLD, JS_GAIN 0.5, heavy frame): surge 0.3
    # from rest, the speed over 8..12 s after the start is 0.172 m/s (0.242 at 0.4); a run of
    # d / 0.172 s at surge 0.3 then released covers d + 0.08 m for d = 1, 2 and 4 m (the glide
    # after release is longer than what the spin-up loses), hence the coast term.
    body_surge: float = 0.3
    body_speed_mps: float = 0.172
    body_coast_m: float = 0.08
    body_align_deg: float = 3.0        # turned to the bearing when within this ...
    body_align_s: float = 0.5          # ... for this long (the turn has stopped)


@dataclass
class GotoOutput:
    surge: float
    sway: float
    heading_deg: float | None          # the heading hold's setpoint now; None: keep the hold's own
    state: GotoState
    distance_m: float | None


def _wrap360(deg: float) -> float:
    return deg % 360.0


class WaypointController:
    """One goto, from when the gateway took up the waypoint to when it ends (the pilot takes
    over, the mode changes, the waypoint is cleared). ``step`` is called every control period."""

    def __init__(self, waypoint: Waypoint, config: WaypointConfig, now: float,
                 heading_deg: float | None, position_ne: tuple[float, float] | None) -> None:
        self.waypoint = waypoint
        self.config = config
        self.started_at = now
        self.reached = False
        self.heading_sp: float | None = None
        self.target_ne: tuple[float, float] | None = None
        self._aligned_since: float | None = None
        self._surge_until: float | None = None
        self._integral_ne = (0.0, 0.0)
        self._last_now: float | None = None
        if waypoint.frame == "ned":
            self.target_ne = (waypoint.north_m, waypoint.east_m)
            return
        # body: forward/right of the vehicle at the heading it was set at
        set_heading = waypoint.heading_deg if waypoint.heading_deg is not None else heading_deg
        forward, right = waypoint.north_m, waypoint.east_m
        self.distance_m = math.hypot(forward, right)
        base = set_heading if set_heading is not None else 0.0
        self.bearing_deg = _wrap360(base + math.degrees(math.atan2(right, forward)))
        if position_ne is not None and set_heading is not None:
            # a position estimate now: place the body waypoint in its frame and close the loop on it
            yaw = math.radians(set_heading)
            self.target_ne = (position_ne[0] + forward * math.cos(yaw) - right * math.sin(yaw),
                              position_ne[1] + forward * math.sin(yaw) + right * math.cos(yaw))
        elif self.distance_m <= config.arrive_m:
            self.reached = True
        self.run_s = max(0.0, (self.distance_m - config.body_coast_m) / config.body_speed_mps)

    @property
    def closed_loop(self) -> bool:
        return self.target_ne is not None

    def step(self, now: float, heading_deg: float | None, position_ne: tuple[float, float] | None,
             velocity_ne: tuple[float, float] | None = None) -> GotoOutput:
        dt = 0.0 if self._last_now is None else max(0.0, min(0.2, now - self._last_now))
        self._last_now = now
        if self.target_ne is not None:
            return self._closed_loop(dt, heading_deg, position_ne, velocity_ne)
        return self._dead_reckoned(now, heading_deg)

    # ------------------------------------------------------------------ with a position estimate
    def _closed_loop(self, dt: float, heading_deg: float | None, position_ne: tuple[float, float] | None,
                     velocity_ne: tuple[float, float] | None) -> GotoOutput:
        cfg = self.config
        if position_ne is None or heading_deg is None:
            return GotoOutput(0.0, 0.0, None, "no_position", None)
        dn, de = self.target_ne[0] - position_ne[0], self.target_ne[1] - position_ne[1]
        distance = math.hypot(dn, de)
        if distance <= cfg.arrive_m:
            self.reached = True
        if distance > cfg.turn_within_m and not self.reached:
            self.heading_sp = _wrap360(math.degrees(math.atan2(de, dn)))
        elif self.heading_sp is None:
            self.heading_sp = _wrap360(heading_deg)
        yaw = math.radians(heading_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        forward, right = dn * c + de * s, -dn * s + de * c
        vn, ve = velocity_ne if velocity_ne is not None else (0.0, 0.0)
        v_forward, v_right = vn * c + ve * s, -vn * s + ve * c
        surge, sway = self._axis(forward, v_forward), self._axis(right, v_right)
        if self.reached:
            # A steady current pushes the held vehicle off by as much as its drag needs stick:
            # the integral takes that over (in NED: it stays right when the heading moves).
            i_n = self._integral_ne[0] + cfg.integral_gain * dn * dt
            i_e = self._integral_ne[1] + cfg.integral_gain * de * dt
            size = math.hypot(i_n, i_e)
            if size > cfg.integral_max:
                i_n, i_e = i_n * cfg.integral_max / size, i_e * cfg.integral_max / size
            self._integral_ne = (i_n, i_e)
            surge, sway = surge + i_n * c + i_e * s, sway - i_n * s + i_e * c
        norm = math.hypot(surge, sway)
        if norm > cfg.max_stick:
            surge, sway = surge * cfg.max_stick / norm, sway * cfg.max_stick / norm
        state: GotoState = "arrived" if distance <= cfg.arrive_m else ("holding" if self.reached else "driving")
        return GotoOutput(surge, sway, self.heading_sp, state, distance)

    def _axis(self, error: float, velocity: float) -> float:
        cfg = self.config
        magnitude = abs(error) - cfg.dead_band_m
        push = math.copysign(min(cfg.max_stick, cfg.min_stick + cfg.gain * magnitude), error) if magnitude > 0 else 0.0
        stick = push - cfg.damping * velocity
        if push == 0.0 and abs(stick) < cfg.min_stick:
            stick = 0.0   # inside the dead band a damping stick below the dead zone only dithers
        return max(-cfg.max_stick, min(cfg.max_stick, stick))

    # ------------------------------------------------------------------ without one
    def _dead_reckoned(self, now: float, heading_deg: float | None) -> GotoOutput:
        cfg = self.config
        if self.reached:
            return GotoOutput(0.0, 0.0, self.heading_sp, "arrived", 0.0)
        if self._surge_until is None:
            # turning to the bearing; the heading hold turns, this waits until it has stopped there
            self.heading_sp = self.bearing_deg
            if heading_deg is not None and abs(wrap_deg_180(self.bearing_deg - heading_deg)) <= cfg.body_align_deg:
                if self._aligned_since is None:
                    self._aligned_since = now
                if now - self._aligned_since >= cfg.body_align_s:
                    self._surge_until = now + self.run_s
            else:
                self._aligned_since = None
            return GotoOutput(0.0, 0.0, self.heading_sp, "driving", self.distance_m)
        left_s = self._surge_until - now
        if left_s <= 0:
            self.reached = True
            return GotoOutput(0.0, 0.0, self.heading_sp, "arrived", 0.0)
        left_m = min(self.distance_m, left_s * cfg.body_speed_mps + cfg.body_coast_m)
        return GotoOutput(cfg.body_surge, 0.0, self.heading_sp, "driving", left_m)
