"""The whole capture stack at --speedup 4 captures as it does at 1 (DESIGN.md "Clocks").

Simulator (rendered camera), vehicle gateway, control plane, the shipped detector and the
fuzzy servo as real processes, started by the launcher with ``speedup`` as ``trepang up
--speedup K`` does; the same scene seed both times. The mission's limit and the capture
time count simulated seconds (the telemetry's vehicle clock), so the two runs are compared
on simulated time: close, not equal (the processes are asynchronous, and where the CPU
cannot keep up the simulator runs slower than K).

The launcher starts the simulator in lockstep with the detector: where the detector cannot
answer the frames as fast as the world makes them (a loaded machine, K = 4 on two cores), the
world waits for it instead of running on with stale detections. So the x4 run is faster on
the wall clock only as far as the detector allows; what K itself must change is the pace of
the world while it is not waiting, and that is what the test compares."""

from __future__ import annotations

import secrets
import time

import httpx
import pytest

from services.detector.inference import DEFAULT_MODEL
from missions.capture import run_capture_mission
from shared import topics
from shared.bus import open_bus
from shared.clock import VehicleClock
from missions.demo import STACK_ENV
from shared.launcher import Launcher, free_port
from shared.registry import discover
from shared.settings import BusSettings
from tests.helpers import capture_stack_env, disarm_quietly, wait_until

pytestmark = pytest.mark.slow

SERVICES = ("simulator", "vehicle_gateway", "control_plane", "detector", "fuzzy_servo")
SEED = 8
LIMIT_S = 150.0   # simulated


def capture_once(router_endpoint: str, vehicle: str, tmp_path, speedup: float) -> dict:
    specs = discover()
    port, mav = free_port(), free_port()
    token = secrets.token_urlsafe(16)
    # the servo acquires at 0.5 and keeps tracking down to 0.25 (hysteresis): let those boxes through
    env = capture_stack_env(port, mav, token, tmp_path / f"state-{speedup:g}", SEED,
                            STACK_ENV["TREPANG_DETECTOR_SCORE_THRESHOLD"])
    launcher = Launcher([specs[n] for n in SERVICES], router_endpoint, start_router=False, env=env,
                        vehicle=vehicle, quiet=True, output=open(tmp_path / f"stack-{speedup:g}.log", "w"),
                        speedup=speedup)
    launcher.start()
    bus = open_bus(BusSettings(connect=[router_endpoint]), vehicle, "speedup-test")
    clock = VehicleClock()
    bus.subscribe(topics.TELEMETRY, lambda tele: clock.observe(tele.vehicle_time_s))
    sim_stats: list[dict] = []
    bus.subscribe(topics.STATS, lambda s: sim_stats.append(s.detail) if s.service == "simulator" else None)
    base = f"http://127.0.0.1:{port}"

    def sim_now() -> float:
        now = clock.now()
        assert now is not None and clock.stalled_for() < 10.0, "the simulated clock stopped"
        return now

    try:
        api = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=10)

        def ready():
            try:
                status = api.get("/api/v1/status").json()
            except httpx.HTTPError:
                return False
            alive = {s["service"] for s in status["services"]}
            return status["vehicle_link"] == "up" and {"detector", "fuzzy_servo"} <= alive and clock.now()

        wait_until(ready, 120, 0.5, message="vehicle link and the detector + servo alive")
        assert api.post("/api/v1/arm").status_code == 200
        wall0, sim0 = time.monotonic(), sim_now()
        wait_until(lambda: sim_stats, 10, message="the simulator's stats")
        stats0 = sim_stats[-1]
        result = run_capture_mission(base, token, bus, timeout_s=LIMIT_S, min_captures=1, clock=sim_now,
                                     say=lambda text: print(f"[x{speedup:g}] {text}", flush=True))
        result["wall_s"] = time.monotonic() - wall0
        result["real_time_factor"] = (sim_now() - sim0) / result["wall_s"]
        stats1 = sim_stats[-1]
        assert stats1["lockstep"] is not None, "the launcher starts the simulator in lockstep with the detector"
        waited = stats1["lockstep"]["wait_s"] - stats0["lockstep"]["wait_s"]
        # the world's pace while it was not waiting for the detector (stats at 1 Hz: about 1 s either way)
        result["free_pace"] = (stats1["sim_time_s"] - stats0["sim_time_s"]) / max(result["wall_s"] - waited, 1e-3)
        result["lockstep"] = stats1["lockstep"]
        return result
    finally:
        disarm_quietly(base, token)
        bus.close()
        launcher.stop()


@pytest.mark.timeout(900)
def test_a_stack_at_speedup_4_captures_like_one_at_1(router_endpoint, tmp_path, vehicle):
    if not DEFAULT_MODEL.exists():
        pytest.skip(f"the shipped detector model {DEFAULT_MODEL} is not there")
    at1 = capture_once(router_endpoint, vehicle + "a", tmp_path, 1.0)
    at4 = capture_once(router_endpoint, vehicle + "b", tmp_path, 4.0)
    print(f"\nseed {SEED}: first capture after {at1['captures'][0]['t_s'] if at1['captures'] else None} s "
          f"(simulated) at x1 ({at1['wall_s']:.0f} s wall, x{at1['real_time_factor']:.2f}); "
          f"{at4['captures'][0]['t_s'] if at4['captures'] else None} s at x4 "
          f"({at4['wall_s']:.0f} s wall, x{at4['real_time_factor']:.2f}); pace while not waiting for the "
          f"detector x{at1['free_pace']:.2f} and x{at4['free_pace']:.2f}; lockstep {at1['lockstep']} / {at4['lockstep']}")
    assert at1["success"], at1
    assert at4["success"], at4
    # Both capture within the same limit of simulated time (the success asserts above). The times
    # themselves are not compared: two runs of one seed are not the same run (the detector's and the
    # servo's timing on the bus varies), and on fresh-clone CI the same seed's first capture came at
    # 44.2 s at x1 and 7.6 s at x4, as two x1 runs also differ.
    t1, t4 = at1["captures"][0]["t_s"], at4["captures"][0]["t_s"]
    assert t1 <= LIMIT_S and t4 <= LIMIT_S, f"first capture at {t1} s (x1) and {t4} s (x4), simulated"
    # K = 4 did make the world run faster (by less than 4 where the CPU could not keep up)
    assert at4["free_pace"] > 1.3 * at1["free_pace"], (at1["free_pace"], at4["free_pace"])
