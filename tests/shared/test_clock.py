"""The vehicle clock and the fixed-rate loop (shared/clock.py), on a host clock the test drives."""

from __future__ import annotations

import math
import threading

import pytest

from shared.clock import AS_FAST_AS_POSSIBLE_PACE, FixedRateLoop, VehicleClock, nominal_speedup


class HostClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_now_is_the_newest_stamp_and_never_runs_backwards():
    host = HostClock()
    clock = VehicleClock(host=host)
    assert clock.now() is None and clock.stalled_for() == math.inf and clock.age_of(1.0) == math.inf
    assert clock.observe(10.0) and clock.now() == 10.0
    host.t += 5.0                      # host time passes, the vehicle's does not: now stays
    assert clock.now() == 10.0 and clock.stalled_for() == 5.0
    assert not clock.observe(9.5)      # a late message (older stamp) does not move it back
    assert clock.now() == 10.0 and clock.stalled_for() == 5.0
    assert clock.observe(10.3) and clock.stalled_for() == 0.0
    assert clock.age_of(10.0) == pytest.approx(0.3)
    assert not clock.observe(float("nan")) and not clock.observe(None) and clock.rejected == 1
    assert clock.observe_ns(11_000_000_000) and clock.now() == 11.0


def test_a_jump_back_beyond_the_reset_re_anchors_it():
    clock = VehicleClock(reset_back_s=5.0, host=HostClock())
    clock.observe(1000.0)
    assert not clock.observe(996.0)    # within the reset window: a late stamp
    assert clock.observe(2.0)          # a rebooted vehicle
    assert clock.now() == 2.0 and clock.resets == 1


def test_nominal_speedup_from_the_environment():
    assert nominal_speedup({}) == 1.0
    assert nominal_speedup({"TREPANG_SPEEDUP": "4"}) == 4.0
    assert nominal_speedup({"TREPANG_SPEEDUP": "0"}) == AS_FAST_AS_POSSIBLE_PACE
    for bad in ("-2", "nan", "inf", "fast"):
        assert nominal_speedup({"TREPANG_SPEEDUP": bad}) == 1.0


def test_the_loop_keeps_its_rate_in_vehicle_time():
    assert FixedRateLoop(25.0, speedup=1.0).host_period_s == pytest.approx(0.04)
    assert FixedRateLoop(25.0, speedup=4.0).host_period_s == pytest.approx(0.01)
    with pytest.raises(ValueError):
        FixedRateLoop(0.0)


def test_the_loop_survives_a_failing_tick_and_stops_when_told():
    stop = threading.Event()
    loop = FixedRateLoop(1000.0, speedup=1.0)
    calls, errors = [], []

    def tick():
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("boom")
        if len(calls) >= 5:
            stop.set()

    loop.run(stop, tick, errors.append)
    assert len(calls) == 5 and loop.ticks == 5 and [str(e) for e in errors] == ["boom"]


def test_trepang_up_speedup_reaches_the_simulator_and_every_loop():
    import argparse

    from shared.cli import build_parser
    from shared.launcher import Launcher, speedup_env

    assert speedup_env(4.0) == {"TREPANG_SPEEDUP": "4.0", "TREPANG_SIMULATOR_SPEEDUP": "4.0"}
    launcher = Launcher([], "tcp/127.0.0.1:1", start_router=False, speedup=4.0)
    assert launcher.env["TREPANG_SPEEDUP"] == "4.0" and nominal_speedup(launcher.env) == 4.0
    parser = build_parser()
    assert parser.parse_args(["up", "--speedup", "4"]).speedup == 4.0
    args = parser.parse_args(["demo", "--seed", "7", "--speedup", "2"])
    assert (args.seed, args.speedup) == (7, 2.0)
    for bad in ("-1", "nan", "fast"):
        with pytest.raises(SystemExit):
            parser.parse_args(["up", "--speedup", bad])
    assert isinstance(args, argparse.Namespace)
