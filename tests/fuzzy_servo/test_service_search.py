"""The servo service's search on the real bus: the position and altitude of the telemetry reach
the search, and the work area comes from the settings."""

from __future__ import annotations

import json
import time

from shared import schemas as s, topics as t
from tests.helpers import wait_until


def test_the_search_steers_by_the_telemetry_position_into_the_work_area(spawn, make_bus, vehicle):
    proc = spawn(["services.fuzzy_servo.service"], name="fuzzy_servo",
                 env={"TREPANG_FUZZY_SERVO_WORK_AREA": json.dumps([[-5, -5], [5, -5], [5, 5], [-5, 5]])})
    bus = make_bus("tester")
    wait_until(lambda: bus.alive("fuzzy_servo"), 20, message="fuzzy_servo health token")
    commands, stats = [], []
    bus.subscribe(t.CMD_SERVO, lambda c: commands.append((time.monotonic(), c)))
    bus.subscribe(t.STATS, lambda st: stats.append(st) if st.service == "fuzzy_servo" else None)
    mode_pub, tele_pub = bus.publisher(t.MODE), bus.publisher(t.TELEMETRY)

    def feed(duration, heading, position):
        tele = s.Telemetry(link=s.LinkState.up, armed=True, depth_m=4.0, heading_deg=heading, roll_rad=0.0,
                           pitch_rad=0.0, altitude_m=1.0, position=position)
        t0 = time.monotonic()
        while time.monotonic() < t0 + duration:
            mode_pub.put(s.ModeState(mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy))
            tele_pub.put(tele.model_copy())
            time.sleep(0.1)
        return [c for ts, c in commands if ts >= t0 + 0.5]

    north_of_the_area = s.PositionEstimate(north_m=20.0, east_m=0.0, down_m=4.0, source="dvl")
    facing_away = feed(1.5, 0.0, north_of_the_area)              # facing north, the area is behind: turn
    assert facing_away and all(c.surge == 0.0 and abs(c.yaw) > 0.3 for c in facing_away)
    facing_it = feed(1.5, 180.0, north_of_the_area)              # facing south, towards the area: go
    assert facing_it and all(c.surge > 0.3 and abs(c.yaw) < 0.2 for c in facing_it[-5:])
    wait_until(lambda: stats and stats[-1].detail.get("search", {}).get("frame") == "estimate", 5,
               message="the search plans in the estimator's frame")
    untrusted = north_of_the_area.model_copy(update={"valid": False})
    feed(1.0, 180.0, untrusted)               # an estimate not trusted is none: dead reckoning bridges it
    wait_until(lambda: stats[-1].detail["search"]["bridging"], 5, message="dead reckoning through the gap")
    assert stats[-1].detail["search"]["frame"] == "estimate"
    assert proc.poll() is None


def test_a_bad_work_area_stops_the_service_with_a_clear_error(spawn):
    proc = spawn(["services.fuzzy_servo.service"], name="bad_area",
                 env={"TREPANG_FUZZY_SERVO_WORK_AREA": json.dumps([[0, 0], [1, 0]])})
    assert proc.wait(timeout=30) != 0
    assert "at least 3 finite (north, east) vertices" in proc.log_path.read_text()
