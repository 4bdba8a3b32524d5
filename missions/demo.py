"""``make demo`` / ``trepang demo``: the demonstration mission on the simulator.

The mission is a list of phases (:data:`PHASES`), each a function of the shared
:class:`Mission` that returns a one-line result or raises :class:`PhaseFailed`;
:func:`run_phases` runs them in order, prints progress, and the summary at the end.
Everything goes through the real stack (the simulator speaking ArduSub MAVLink,
the vehicle gateway, the control plane's HTTP API, the detector with the shipped
model, the fuzzy servo with the shipped rule set, the recorder):

1. start the router and the services;
2. arm (``POST /api/v1/arm``);
3. hybrid mode 3.5 m above the seabed (the depth from the DVL's altitude, 2.0 m without
   one; ``PUT /api/v1/mode``): the gateway brings the vehicle to depth and holds it
   (ArduSub ALT_HOLD) and holds the heading;
4. forward 5 m on pilot commands (``PUT /api/v1/pilot`` at 10 Hz), until the
   vehicle's DVL position estimate says 5 m, as a pilot with a DVL reads it; a
   vehicle without one (paper 002's, ``--no-dvl``) drives for the time the
   distance takes at the cruise speed;
5. turn 90 degrees right on the pilot's yaw stick, using the compass heading in
   the telemetry; the gateway holds the new heading once the stick is released;
6. start recording every topic (``POST /api/v1/recording/start``);
7. autonomous capture (``PUT /api/v1/mode`` autonomous, fuzzy) until three
   organisms are captured (:func:`missions.capture.run_capture_mission`);
8. disarm; the recording is stopped and kept with a trajectory plot in
   ``runs/demo-<time>/`` (``--out`` to choose the folder).

The simulator's truth topic is read only to REPORT the distance travelled and
to draw the plot; nothing in the mission is steered by it. Exit 0 only when
every phase passed and the summary's errors are inside their tolerances.

Time (DESIGN.md "Clocks"): every limit and wait of the mission — the 5 m drive, the
turn, the settle waits, the 240 s capture limit, the mission's own limit — counts
simulated seconds, read from the vehicle clock in the telemetry
(``Telemetry.vehicle_time_s``, the autopilot's boot clock), as ArduPilot's autotest
waits on simulation time. A loaded machine makes the demo take longer on the wall
clock, never fail sooner. Only the start-up (services loading, the link coming up) is
waited for on the host clock, and a simulator whose clock stops for
``STALL_LIMIT_S`` of host time fails the mission. ``--seed N`` picks the scene
(printed at the start and in the summary); ``--speedup K`` runs the whole stack K
times faster.
"""

from __future__ import annotations

import json
import math
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from shared.angles import wrap_deg_180
from shared.api_client import call_api
from shared.clock import VehicleClock
from shared.launcher import Launcher, free_port
from shared.registry import discover

# The services the mission starts (the capture needs the camera, detector and servo) and their settings.
NEEDED = ["simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo", "recorder", "gaze_tracker"]
STACK_ENV = {
    "TREPANG_VEHICLE_GATEWAY_WATER": "sea",
    # The capture runs on the shipped detector's boxes: they are published down to
    # the servo's tracking score, and its hysteresis (acquire 0.5, track 0.25) decides
    # (docs/fuzzy_servo.md).
    "TREPANG_DETECTOR_SCORE_THRESHOLD": "0.25",  # = ServoConfig.track_score (a test holds them equal)
    "TREPANG_DETECTOR_THREADS": "1",          # two cores: one for the detector, one for the rest
    "TREPANG_GAZE_TRACKER_SOURCE": "sim",     # the simulated operator watches the picture; its gaze is recorded
}
# The recording must hold the operator's gaze at the tracker's rate (paper 000: 90 Hz) and a map per frame.
MIN_GAZE_HZ = 80.0
MIN_CAPTURES = 3
CAPTURE_TIMEOUT_S = 240.0  # simulated s; three captures took 19-44 s over ten seeds (bench/RESULTS.md)

# The hybrid leg cruises CRUISE_ALTITUDE_M above the seabed, as a pilot surveys a net cage (and
# as `trepang servo eval --start-altitude 3.5` starts its episodes), at the depth that the DVL's
# altitude gives when the leg starts; the scene's seabed lies 4-8 m deep by seed. Without an
# altitude (no DVL) the leg holds FALLBACK_DEPTH_M. Never shallower than MIN_CRUISE_DEPTH_M.
CRUISE_ALTITUDE_M = 3.5
FALLBACK_DEPTH_M = 2.0
MIN_CRUISE_DEPTH_M = 1.0
DISTANCE_M = 5.0
TURN_DEG = 90.0
# Steady forward speed of the simulated BlueROV2 at CRUISE_SURGE in hybrid mode,
# measured on the simulator (see docs/vehicle_gateway.md); the mission dead-reckons with it.
CRUISE_SURGE = 0.8
CRUISE_SPEED_MPS = 0.46
COAST_M = 0.3       # how far the vehicle coasts after the sticks are centred at cruise speed
DEPTH_TOLERANCE_M = 0.25
HEADING_TOLERANCE_DEG = 8.0
DISTANCE_TOLERANCE_M = 1.0
DEFAULT_SEED = 0          # the simulator's default scene
STALL_LIMIT_S = 10.0      # host seconds without simulated time passing: the simulator has stopped
PILOT_PERIOD_S = 0.1      # the mission's pilot commands, every 100 ms of simulated time


class PhaseFailed(Exception):
    """A phase that could not do its part; the message says what and why."""


@dataclass
class Mission:
    launcher: Launcher
    base_url: str
    token: str
    bus: Any
    timeout_s: float
    seed: int = DEFAULT_SEED
    speedup: float = 1.0
    clock: VehicleClock = field(default_factory=VehicleClock)
    started: float = field(default_factory=time.monotonic)
    sim_started: float | None = None
    results: dict[str, Any] = field(default_factory=dict)
    failsafes: list[str] = field(default_factory=list)
    telemetry: Any = None
    gaze_counts: dict[str, int] = field(default_factory=lambda: {"samples": 0, "maps": 0, "fixations": 0})
    recording_since: float | None = None      # simulated time the recording started
    truth: Any = None
    track: list = field(default_factory=list)        # truth positions, for the plot only
    captured_at: list = field(default_factory=list)  # truth positions of captures, for the plot only

    # ------------------------------------------------------------------ API
    def call(self, method: str, path: str, body: dict | None = None, timeout: float = 10.0) -> tuple[int, Any]:
        status, reply = call_api(self.base_url, self.token, method, path, body, timeout)
        if status == 0:
            raise PhaseFailed(reply["detail"])
        return status, reply

    def ok(self, method: str, path: str, body: dict | None = None) -> Any:
        status, reply = self.call(method, path, body)
        if status != 200:
            raise PhaseFailed(f"{method} /api/v1/{path} -> {status}: {reply.get('detail', reply)}")
        return reply

    def pilot(self, surge: float = 0.0, sway: float = 0.0, heave: float = 0.0, yaw: float = 0.0) -> None:
        self.ok("PUT", "pilot", {"surge": surge, "sway": sway, "heave": heave, "yaw": yaw})

    # ------------------------------------------------------------------ state
    def tele(self):
        value, age = self.telemetry.get_with_age()
        if value is None or age > 2.0:
            raise PhaseFailed("no telemetry from the vehicle gateway for 2 s")
        if value.failsafe and value.failsafe not in ("pilot_silent",) and value.failsafe not in self.failsafes:
            self.failsafes.append(value.failsafe)
        return value

    def position(self) -> tuple[float, float, float] | None:
        """True position, for the report only."""
        value = self.truth.get()
        return None if value is None else tuple(value.position_m)

    def on_telemetry(self, telemetry) -> None:
        self.clock.observe(telemetry.vehicle_time_s)

    def sim_now(self) -> float:
        """Simulated seconds (the autopilot's boot clock). Fails the mission if it stopped."""
        now = self.clock.now()
        if now is None:
            raise PhaseFailed("no vehicle clock in the telemetry (vehicle_time_s)")
        if self.clock.stalled_for() > STALL_LIMIT_S:
            raise PhaseFailed(f"the simulated clock stopped at {now:.1f} s for {STALL_LIMIT_S:.0f} s of host time")
        return now

    def sim_elapsed(self) -> float:
        if self.sim_started is None:
            self.sim_started = self.sim_now()
        return self.sim_now() - self.sim_started

    def check_time(self) -> None:
        if self.sim_elapsed() > self.timeout_s:
            raise PhaseFailed(f"mission ran past its {self.timeout_s:.0f} s limit (simulated)")

    def pause(self, sim_s: float) -> None:
        """Sleep about ``sim_s`` simulated seconds (paced by the nominal speedup; used between
        commands, never to measure anything)."""
        time.sleep(sim_s / max(self.speedup, 1.0) if self.speedup > 0 else sim_s / 10.0)

    def sim_elapsed_or_none(self) -> float | None:
        """For reports: the simulated seconds so far, None when unknown (never raises)."""
        now = self.clock.now()
        return None if now is None or self.sim_started is None else now - self.sim_started

    def say(self, text: str) -> None:
        elapsed = self.sim_elapsed_or_none()
        sim = f", sim {elapsed:6.1f} s" if elapsed is not None else ""
        print(f"[demo {time.monotonic() - self.started:6.1f} s{sim}] {text}", flush=True)


def heading_error(target: float, heading: float) -> float:
    return wrap_deg_180(target - heading)


def wait_for(m: Mission, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Wait ``timeout_s`` simulated seconds for ``predicate``."""
    deadline = m.sim_now() + timeout_s
    while not predicate():
        if m.sim_now() > deadline:
            raise PhaseFailed(f"timed out after {timeout_s:.0f} s (simulated) waiting for {what}")
        m.pause(0.05)


def hold_sticks(m: Mission, seconds: float, **axes: float) -> None:
    """Send one pilot command every PILOT_PERIOD_S for ``seconds`` of simulated time."""
    end = m.sim_now() + seconds
    while m.sim_now() < end:
        m.pilot(**axes)
        m.pause(PILOT_PERIOD_S)


# ---------------------------------------------------------------------- phases

def phase_stack(m: Mission) -> str:
    deadline = time.monotonic() + 40.0  # start-up: host time (nothing simulated is waited for yet)
    status: dict = {}
    while time.monotonic() < deadline:
        try:
            status = m.ok("GET", "status")
            if status["vehicle_link"] == "up" and status.get("telemetry", {}).get("heading_deg") is not None \
                    and m.clock.now() is not None:
                m.sim_elapsed()  # the mission's simulated clock starts here
                alive = sorted({s["service"] for s in status["services"]})
                return f"vehicle link up; alive: {', '.join(alive)}"
        except (PhaseFailed, OSError):
            pass
        time.sleep(0.3)
    raise PhaseFailed(f"the vehicle link did not come up in 40 s (last status: {status.get('vehicle_link')})")


def phase_arm(m: Mission) -> str:
    reply = m.ok("POST", "arm")
    try:
        wait_for(m, lambda: m.tele().armed, 1.0, "the vehicle armed")
    except PhaseFailed:
        raise PhaseFailed("the arm call succeeded but the telemetry does not show the vehicle armed") from None
    return f"armed ({reply['result']})"


def cruise_depth(m: Mission, wait_s: float = 8.0) -> tuple[float, str]:
    """The hybrid leg's depth: CRUISE_ALTITUDE_M above the seabed that the telemetry's altitude
    shows (waiting up to ``wait_s`` simulated seconds for one: the autopilot reports none until
    its origin is set), else FALLBACK_DEPTH_M."""
    deadline = m.sim_now() + wait_s
    while m.sim_now() < deadline:
        t = m.tele()
        if t.altitude_m is not None and t.altitude_m > 0.3 and t.depth_m is not None:
            seabed = t.depth_m + t.altitude_m
            return max(MIN_CRUISE_DEPTH_M, seabed - CRUISE_ALTITUDE_M), f"seabed at {seabed:.1f} m"
        m.pause(0.2)
    return FALLBACK_DEPTH_M, "no altitude reported"


def phase_hybrid(m: Mission) -> str:
    heading = m.tele().heading_deg
    target, why = cruise_depth(m)
    m.results["cruise_depth_m"] = target
    m.ok("PUT", "mode", {"mode": "hybrid", "depth_m": round(target, 2), "heading_deg": round(heading, 1) % 360.0})
    m.results["heading_start_deg"] = heading
    wait_for(m, lambda: m.tele().mode == "hybrid", 3.0, "the gateway to follow the mode to hybrid")
    deadline = m.sim_now() + 30.0
    settled_since = None
    while m.sim_now() < deadline:
        m.check_time()
        m.pilot()  # the pilot is there, sticks centred: the hold does the work
        t = m.tele()
        if t.mode != "hybrid":
            raise PhaseFailed(f"the gateway left hybrid mode: mode {t.mode}, failsafe {t.failsafe!r}")
        if t.depth_m is not None and abs(t.depth_m - target) <= 0.1:
            settled_since = settled_since or m.sim_now()
            if m.sim_now() - settled_since >= 1.5:
                return f"holding {t.depth_m:.2f} m (setpoint {target:.2f} m, {why}) in {t.ardusub_mode}"
        else:
            settled_since = None
        m.pause(PILOT_PERIOD_S)
    raise PhaseFailed(f"did not reach {target:.2f} m in 30 s (depth {m.tele().depth_m})")


def estimated_position(t) -> tuple[float, float] | None:
    """The vehicle's own horizontal position estimate (DVL dead reckoning), when it trusts one."""
    p = t.position
    return None if p is None or not p.valid or p.age_s > 1.0 else (p.north_m, p.east_m)


def leg_done(m: Mission, began: float, start_estimate: tuple[float, float] | None) -> bool:
    """With a position estimate the leg ends when it says DISTANCE_M less the coast after the
    sticks are released, as a pilot with a DVL reads it; without one after the time the
    distance takes at the cruise speed (paper 002's vehicle has no position sensor), which a
    current along the track lengthens or shortens."""
    now = estimated_position(m.tele()) if start_estimate is not None else None
    if now is not None:
        return math.dist(start_estimate, now) >= DISTANCE_M - COAST_M
    return m.sim_now() - began >= DISTANCE_M / CRUISE_SPEED_MPS


def phase_forward(m: Mission) -> str:
    start = m.position()
    start_estimate = estimated_position(m.tele())
    depth_errors, heading_errors = [], []
    target_heading = m.tele().heading_setpoint_deg or m.results["heading_start_deg"]
    began = m.sim_now()
    last_report = began
    while not leg_done(m, began, start_estimate):
        if m.sim_now() - began > 3.0 * DISTANCE_M / CRUISE_SPEED_MPS:
            raise PhaseFailed(f"the {DISTANCE_M:.0f} m leg took over three times its time at cruise speed")
        m.check_time()
        m.pilot(surge=CRUISE_SURGE)
        t = m.tele()
        if t.mode != "hybrid":
            raise PhaseFailed(f"the gateway left hybrid mode while driving: {t.mode}, failsafe {t.failsafe!r}")
        if m.sim_now() - began > 2.0:  # past the acceleration
            depth_errors.append(abs(t.depth_m - m.results["cruise_depth_m"]))
            heading_errors.append(abs(heading_error(target_heading, t.heading_deg)))
        if m.sim_now() - last_report >= 2.0:
            last_report = m.sim_now()
            now = m.position()
            travelled = math.dist(start[:2], now[:2]) if start and now else float("nan")
            m.say(f"  forward: {travelled:4.1f} m, depth {t.depth_m:.2f} m, heading {t.heading_deg:5.1f} deg")
        m.pause(PILOT_PERIOD_S)
    hold_sticks(m, 2.5)  # sticks centred: let the vehicle coast to a stop
    end = m.position()
    distance = math.dist(start[:2], end[:2]) if start and end else None
    m.results["distance_m"] = distance
    m.results["depth_error_max_m"] = max(depth_errors) if depth_errors else None
    m.results["heading_error_max_drive_deg"] = max(heading_errors) if heading_errors else None
    by = "by the DVL's estimate" if start_estimate is not None else "by time at cruise speed"
    if distance is None:
        return f"drove forward {by} (no simulator truth to report the distance)"
    return f"travelled {distance:.2f} m (truth) for a {DISTANCE_M:.1f} m leg, ended {by}"


def phase_turn(m: Mission) -> str:
    start = m.tele().heading_deg
    target = (start + TURN_DEG) % 360.0
    deadline = m.sim_now() + 20.0
    while True:
        if m.sim_now() > deadline:
            raise PhaseFailed(f"the turn did not reach {target:.0f} deg in 20 s (simulated)")
        m.check_time()
        remaining = heading_error(target, m.tele().heading_deg)
        if remaining < 4.0:  # release a little early: the turn coasts
            break
        m.pilot(yaw=0.5 if remaining > 30 else 0.2)
        m.pause(0.05)
    hold_sticks(m, 3.0)  # stick released: the gateway captures and holds the new heading
    t = m.tele()
    error = heading_error(target, t.heading_deg)
    m.results["heading_error_deg"] = error
    m.results["depth_after_turn_m"] = t.depth_m
    return f"heading {t.heading_deg:.1f} deg, target {target:.1f} deg (error {error:+.1f} deg), held at " \
           f"{t.heading_setpoint_deg:.1f}" if t.heading_setpoint_deg is not None else f"heading {t.heading_deg:.1f}"


def phase_record(m: Mission) -> str:
    reply = m.ok("POST", "recording/start", {"name": "demo.mcap"})
    m.results["recording"] = reply["status"]["path"]
    m.recording_since = m.sim_now()
    m.gaze_counts.update(samples=0, maps=0, fixations=0)
    return f"recording every topic to {reply['status']['path']}"


def phase_capture(m: Mission) -> str:
    from missions.capture import run_capture_mission

    result = run_capture_mission(m.base_url, m.token, m.bus, CAPTURE_TIMEOUT_S, MIN_CAPTURES,
                                 say=lambda text: m.say(f"  capture: {text}"), clock=m.sim_now)
    m.results["capture"] = result
    m.failsafes.extend(reason for reason in result["failsafes"] if reason not in m.failsafes)
    if not result["success"]:
        raise PhaseFailed(result["error"] or f"{result['captured']} of {MIN_CAPTURES} captured")
    labels = ", ".join(c["label"] for c in result["captures"])
    return f"captured {result['captured']} ({labels}) in {result['time_s']:.0f} s"


def phase_disarm(m: Mission) -> str:
    m.ok("POST", "disarm")
    try:
        wait_for(m, lambda: not m.tele().armed, 1.0, "the vehicle disarmed")
    except PhaseFailed:
        raise PhaseFailed("disarm answered but the vehicle still reports armed") from None
    return "disarmed; control back to the pilot"


Phase = tuple[str, Callable[[Mission], str]]
PHASES: list[Phase] = [
    ("stack", phase_stack),
    ("arm", phase_arm),
    ("hybrid", phase_hybrid),
    ("forward 5 m", phase_forward),
    ("turn 90 deg", phase_turn),
    ("record", phase_record),
    ("autonomous capture", phase_capture),
    ("disarm", phase_disarm),
]


def save_trajectory_plot(m: Mission, path) -> None:
    """The true track of the vehicle (simulator truth, reporting only) with the captures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    track = list(m.track)
    if len(track) < 2:
        return
    fig, (top, side) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    xs, ys, zs, ts = zip(*track)
    t0 = ts[0]
    top.plot(ys, xs, "-", color="#1f77b4", lw=1.2, label="vehicle (truth)")
    top.plot(ys[0], xs[0], "go", label="start")
    for capture in m.captured_at:
        top.plot(capture[1], capture[0], "r*", ms=12)
    if m.captured_at:
        top.plot([], [], "r*", ms=12, label="capture")
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.set_title("track seen from above")
    top.legend(loc="best", fontsize=8)
    side.plot([(t - t0) / 1e9 for t in ts], zs, color="#ff7f0e")
    side.invert_yaxis()
    side.set_xlabel("time (s)")
    side.set_ylabel("depth (m)")
    side.set_title("depth")
    fig.suptitle("Trepang demo: hybrid leg, turn, autonomous capture")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(m: Mission) -> list[str]:
    """The tolerance checks of the summary; each failure as a line."""
    problems = []
    r = m.results
    if r.get("depth_error_max_m") is not None and r["depth_error_max_m"] > DEPTH_TOLERANCE_M:
        problems.append(f"depth error {r['depth_error_max_m']:.2f} m > {DEPTH_TOLERANCE_M} m")
    if r.get("heading_error_deg") is not None and abs(r["heading_error_deg"]) > HEADING_TOLERANCE_DEG:
        problems.append(f"heading error {r['heading_error_deg']:+.1f} deg > {HEADING_TOLERANCE_DEG} deg")
    if r.get("distance_m") is not None and abs(r["distance_m"] - DISTANCE_M) > DISTANCE_TOLERANCE_M:
        problems.append(f"distance {r['distance_m']:.2f} m is not {DISTANCE_M} +- {DISTANCE_TOLERANCE_M} m")
    gaze = r.get("gaze")
    if gaze is not None and (gaze["rate_hz"] < MIN_GAZE_HZ or gaze["maps"] == 0):
        problems.append(f"gaze recorded at {gaze['rate_hz']:.0f} Hz with {gaze['maps']} maps "
                        f"(needs {MIN_GAZE_HZ:.0f} Hz and a map per frame)")
    return problems


def gaze_results(m: Mission) -> dict[str, Any] | None:
    """What the recording received from the simulated operator (counted on the bus while it ran)."""
    if m.recording_since is None:
        return None
    seconds = max(1e-3, m.sim_now() - m.recording_since)
    return {**m.gaze_counts, "rate_hz": m.gaze_counts["samples"] / seconds}  # samples are stamped on the simulated clock


def save_gaze_sheet(recording: Path, out: Path) -> str:
    """``trepang gaze view`` on the demo's recording (a process: missions import no service)."""
    result = subprocess.run([sys.executable, "-m", "shared.cli", "gaze", "view", "--in", str(recording),
                             "--out", str(out)], capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        return f"not drawn: {(result.stderr or result.stdout).strip()[-300:]}"
    return str(out)


def run_phases(m: Mission, phases: list[Phase]) -> bool:
    for name, phase in phases:
        m.say(f"{name} ...")
        try:
            result = phase(m)
        except PhaseFailed as exc:
            m.say(f"{name}: FAILED: {exc}")
            m.results["failed_phase"] = name
            return False
        m.say(f"{name}: {result}")
    return True


def summary(m: Mission, passed: bool) -> str:
    r = m.results
    lines = ["", "=== demo summary ==="]
    lines.append(f"  {'scene seed':<28}{m.seed}" + (f" (speedup {m.speedup:g})" if m.speedup != 1.0 else ""))

    def row(label: str, value: Any, fmt: str) -> None:
        lines.append(f"  {label:<28}{format(value, fmt) if isinstance(value, (int, float)) else value}")

    row("max depth error (driving)", r.get("depth_error_max_m", "n/a"), ".2f")
    row("heading error after turn", r.get("heading_error_deg", "n/a"), "+.1f")
    row("max heading error (driving)", r.get("heading_error_max_drive_deg", "n/a"), ".1f")
    row("distance (simulator truth)", r.get("distance_m", "n/a"), ".2f")
    capture = r.get("capture") or {}
    row("organisms captured", f"{capture.get('captured', 0)} of {MIN_CAPTURES}"
        + (f" in {capture['time_s']:.0f} s" if "time_s" in capture else ""), "")
    row("recording (MCAP)", r.get("recording_file", "n/a"), "")
    gaze = r.get("gaze")
    row("gaze recorded", "n/a" if gaze is None else f"{gaze['samples']} samples ({gaze['rate_hz']:.0f} Hz), "
        f"{gaze['fixations']} fixations, {gaze['maps']} maps", "")
    row("gaze over the frames", r.get("gaze_sheet", "n/a"), "")
    row("trajectory plot", r.get("plot", "n/a"), "")
    row("failsafes seen", ", ".join(m.failsafes) or "none", "")
    row("time (wall, s)", time.monotonic() - m.started, ".1f")
    elapsed = m.sim_elapsed_or_none()
    row("time (simulated, s)", "n/a" if elapsed is None else elapsed, ".1f")
    problems = evaluate(m) if passed else []
    for problem in problems:
        lines.append(f"  out of tolerance: {problem}")
    ok = passed and not problems
    lines.append(f"  result: {'SUCCESS' if ok else 'FAILED' + (' in ' + r['failed_phase'] if 'failed_phase' in r else '')}")
    return "\n".join(lines)


def main(args) -> int:
    from shared import topics
    from shared.bus import open_bus
    from shared.settings import BusSettings

    specs = discover()
    missing = [name for name in NEEDED if name not in specs]
    if missing:
        print(f"[demo] cannot fly: {', '.join(missing)} not installed", file=sys.stderr)
        return 2
    port = free_port()
    token = secrets.token_urlsafe(24)
    router = f"tcp/127.0.0.1:{free_port()}"
    mavlink_port = free_port()
    state_dir = tempfile.mkdtemp(prefix="trepang-demo-")
    env = {
        "TREPANG_CONTROL_PLANE_PORT": str(port),
        "TREPANG_CONTROL_PLANE_TOKEN": token,
        "TREPANG_STATE_DIR": state_dir,
        "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{mavlink_port}"]),
        "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{mavlink_port}",
        **STACK_ENV,
    }
    timeout = float(getattr(args, "timeout", 420.0) or 420.0)
    seed = getattr(args, "seed", None)
    seed = DEFAULT_SEED if seed is None else int(seed)
    speedup = getattr(args, "speedup", None)
    speedup = 1.0 if speedup is None else float(speedup)
    env["TREPANG_SIMULATOR_SEED"] = str(seed)
    vehicle = "demo"
    print(f"[demo] scene seed {seed}" + (f", speedup {speedup:g}" if speedup != 1.0 else ""), flush=True)
    print(f"[demo] starting {', '.join(NEEDED)} (router {router}, MAVLink tcp:127.0.0.1:{mavlink_port})", flush=True)
    launcher = Launcher([specs[n] for n in NEEDED], router, env=env, vehicle=vehicle, quiet=True, speedup=speedup)
    launcher.start()
    bus = None
    passed = False
    mission = None
    try:
        bus = open_bus(BusSettings(connect=[router]), vehicle, "demo")
        mission = Mission(launcher, f"http://127.0.0.1:{port}", token, bus, timeout, seed=seed, speedup=speedup)
        mission.telemetry = bus.latest(topics.TELEMETRY)
        bus.subscribe(topics.TELEMETRY, mission.on_telemetry)
        mission.truth = bus.latest(topics.SIM_TRUTH)  # reporting only
        bus.subscribe(topics.SIM_TRUTH, lambda truth: mission.track.append((*truth.position_m, truth.stamp_ns)))
        bus.subscribe(topics.CAPTURE, lambda _event: mission.position() and mission.captured_at.append(mission.position()))
        for topic, name in ((topics.GAZE_SAMPLE, "samples"), (topics.GAZE_MAP, "maps"), (topics.GAZE_FIXATION, "fixations")):
            bus.subscribe(topic, lambda msg, name=name: getattr(msg, "phase", "closed") == "closed"
                          and mission.gaze_counts.__setitem__(name, mission.gaze_counts[name] + 1))
        passed = run_phases(mission, PHASES)
    except KeyboardInterrupt:
        print("[demo] interrupted", file=sys.stderr)
    finally:
        if mission is not None and not passed:
            try:  # never leave a vehicle armed
                mission.call("POST", "disarm", timeout=3.0)
            except Exception:
                pass
        if mission is not None and "recording" in mission.results:
            try:
                status, reply = mission.call("POST", "recording/stop", timeout=5.0)
                files = reply.get("files") or [mission.results["recording"]]
                mission.results["recording_file"] = ", ".join(files)
            except Exception as exc:
                mission.results["recording_file"] = f"could not stop the recording: {exc}"
        if mission is not None:
            mission.results["gaze"] = gaze_results(mission)
        if bus is not None:
            bus.close()
        launcher.stop()
        if mission is not None:
            out_dir = Path(getattr(args, "out", None) or "runs") / time.strftime("demo-%Y%m%d-%H%M%S")
            out_dir.mkdir(parents=True, exist_ok=True)
            recorded = mission.results.get("recording")
            if recorded and Path(recorded).exists():
                kept = out_dir / "demo.mcap"
                shutil.copy2(recorded, kept)
                mission.results["recording_file"] = str(kept)
            if recorded and Path(recorded).exists():
                mission.results["gaze_sheet"] = save_gaze_sheet(out_dir / "demo.mcap", out_dir / "gaze.png")
            plot = out_dir / "trajectory.png"
            try:
                save_trajectory_plot(mission, plot)
                if plot.exists():
                    mission.results["plot"] = str(plot)
            except Exception as exc:
                mission.results["plot"] = f"not drawn: {exc}"
        # the state directory holds only the recording, copied above; each demo left ~100 MB behind
        shutil.rmtree(state_dir, ignore_errors=True)
    if mission is None:
        return 1
    print(summary(mission, passed))
    return 0 if passed and not evaluate(mission) else 1
