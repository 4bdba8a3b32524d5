"""Lockstep: the simulated world waits for the answers to its camera frames, and free-runs
when its consumer goes silent.

The gate alone on a driven host clock, then the simulator service as a real process on a
real Zenoh bus, with the test as its consumer: it publishes Detections for the frames it
receives (the declared input of lockstep), stops, and starts again.
"""

from __future__ import annotations

import math
import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")  # noqa: E402

import pytest
from pymavlink import mavutil

from services.simulator.lockstep import FREE_RUNNING, LOCKED, WAITING_FOR_CONSUMER, Lockstep, LockstepConfig
from services.simulator.runner import RunnerOptions, Sinks, SimulatorRunner
from shared import topics
from shared.launcher import free_port, lockstep_env
from shared.schemas import Command, Detections
from tests.helpers import wait_port, wait_until


class HostClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def gate(lead_s: float = 0.15, timeout_s: float = 2.0) -> tuple[Lockstep, HostClock, list]:
    host, changes = HostClock(), []
    return Lockstep(LockstepConfig(lead_s, timeout_s), host=host,
                    on_state=lambda old, new: changes.append(new)), host, changes


# --------------------------------------------------------------------------- the gate alone

def test_the_world_free_runs_until_the_first_answer():
    ls, host, changes = gate()
    ls.published(0.0)
    assert ls.state == WAITING_FOR_CONSUMER
    assert ls.may_advance(5.0)          # nobody answers yet: a detector still loading its model
    ls.answered(0.0)
    assert ls.state == LOCKED and changes == [LOCKED]


def test_it_holds_the_world_within_the_lead_of_the_newest_answer():
    ls, host, _ = gate(lead_s=0.15)
    for k in range(10):
        ls.published(k / 30)
    ls.answered(3 / 30)                 # the frame at 0.1 s
    assert ls.may_advance(0.1 + 0.15)
    assert not ls.may_advance(0.1 + 0.15 + 0.01)
    ls.answered(2 / 30)                 # an older answer arriving late changes nothing
    assert not ls.may_advance(0.26)
    ls.answered(5 / 30)                 # another detector's answer counts as well
    assert ls.may_advance(5 / 30 + 0.15)


def test_frames_sparser_than_the_lead_wait_for_the_newest_frame():
    ls, host, _ = gate(lead_s=0.05)
    ls.published(0.0)
    ls.answered(0.0)
    ls.published(0.1)                   # 10 Hz camera, lead shorter than a frame period
    assert not ls.may_advance(0.11)     # would need an answer at >= 0.06: only the 0.1 s frame can give it
    ls.answered(0.1)
    assert ls.may_advance(0.15)


def test_answers_to_frames_it_never_published_are_ignored():
    ls, host, _ = gate()
    ls.published(1.0)
    ls.answered(50.0)                   # a restarted simulator hearing the previous run's answers
    ls.answered(math.nan)
    assert ls.ignored == 2 and ls.state == WAITING_FOR_CONSUMER


def test_a_silent_consumer_lets_the_world_free_run_then_it_locks_again():
    ls, host, changes = gate(lead_s=0.1, timeout_s=2.0)
    ls.published(1.0)
    ls.answered(1.0)
    ls.published(1.1)
    assert not ls.may_advance(1.2)
    host.now += 1.9
    assert not ls.may_advance(1.2)      # 1.9 s of silence: still waiting
    host.now += 0.2
    assert ls.may_advance(1.2) and ls.state == FREE_RUNNING and ls.free_runs == 1
    assert ls.may_advance(30.0)         # free-running
    stats = ls.stats()
    assert stats["pauses"] == 1 and stats["longest_pause_s"] == pytest.approx(2.1)
    ls.published(30.0)
    ls.answered(30.0)
    ls.published(30.1)
    assert ls.state == LOCKED and changes == [LOCKED, FREE_RUNNING, LOCKED]
    assert not ls.may_advance(30.2)


def test_wait_returns_when_the_answer_comes():
    ls = Lockstep(LockstepConfig(0.1, 5.0))
    ls.published(1.0)
    ls.answered(0.5)
    assert not ls.wait(1.0, 0.01)
    threading.Timer(0.05, ls.answered, args=(1.0,)).start()
    started = time.monotonic()
    assert ls.wait(1.0, 3.0)
    assert time.monotonic() - started < 2.5
    assert ls.stats()["pauses"] == 1


@pytest.mark.parametrize("lead, timeout", [(0.0, 1.0), (-1.0, 1.0), (0.1, 0.0), (math.inf, 1.0)])
def test_bad_settings_are_refused(lead, timeout):
    with pytest.raises(ValueError):
        LockstepConfig(lead, timeout)


def test_the_runner_without_frames_to_publish_runs_without_lockstep():
    options = RunnerOptions(mavlink=[f"tcp:127.0.0.1:{free_port()}"], lockstep=True, speedup=0.0)
    runner = SimulatorRunner(options, Sinks())     # nobody takes frames: nothing to answer
    assert runner.lockstep is None
    runner.run(threading.Event(), max_sim_s=0.5)
    assert runner.world.time_s >= 0.5


def test_the_launcher_turns_lockstep_on_with_a_simulator_and_a_detector():
    assert lockstep_env(["simulator", "detector", "fuzzy_servo"], None, {}) == {"TREPANG_SIMULATOR_LOCKSTEP": "true"}
    assert lockstep_env(["simulator", "vehicle_gateway"], None, {}) == {}
    assert lockstep_env(["simulator", "detector"], False, {}) == {"TREPANG_SIMULATOR_LOCKSTEP": "false"}
    assert lockstep_env(["simulator", "detector"], None, {"TREPANG_SIMULATOR_LOCKSTEP": "false"}) == {}


# --------------------------------------------------------------------------- the service on a bus

LEAD_S = 0.15
TIMEOUT_S = 3.0


class Consumer:
    """The test as the detector: answers the newest frame while ``answering`` is set."""

    def __init__(self, bus) -> None:
        self.frames: list[tuple[float, float]] = []     # (stamp s, host arrival s)
        self.lock = threading.Lock()
        self.pub = bus.publisher(topics.DETECTIONS)
        self.newest = None
        self.answered_s = -math.inf
        self.answered_at = -math.inf
        bus.subscribe(topics.CAMERA_FORWARD, self._on_frame)

    def _on_frame(self, header, data) -> None:
        with self.lock:
            self.frames.append((header.stamp_ns / 1e9, time.monotonic()))
            self.newest = header

    def newest_stamp(self) -> float:
        with self.lock:
            return self.frames[-1][0] if self.frames else -math.inf

    def answer_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with self.lock:
                header = self.newest
            if header is not None and header.stamp_ns / 1e9 > self.answered_s:
                self.pub.put(Detections(image_seq=header.seq, image_stamp_ns=header.stamp_ns,
                                        width=header.width, height=header.height, detector="test"))
                self.answered_s, self.answered_at = header.stamp_ns / 1e9, time.monotonic()
            time.sleep(0.02)

    def frames_beyond(self, stamp_s: float) -> list[tuple[float, float]]:
        with self.lock:
            return [f for f in self.frames if f[0] > stamp_s + 1e-6]


@pytest.mark.timeout(120)
def test_the_simulator_waits_for_its_consumer_and_free_runs_when_it_goes_silent(spawn, make_bus):
    bus = make_bus("lockstep-test")
    consumer = Consumer(bus)
    stats: list[dict] = []
    bus.subscribe(topics.STATS, lambda s: stats.append(s.detail) if s.service == "simulator" else None)
    port = free_port()
    sim = spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "2",
                 "--camera-hz", "10", "--speedup", "2", "--lockstep", "--lockstep-lead", str(LEAD_S),
                 "--lockstep-timeout", str(TIMEOUT_S)],
                env={"TREPANG_SIMULATOR_CAMERA_WIDTH": "160", "TREPANG_SIMULATOR_CAMERA_HEIGHT": "120"},
                name="simulator")
    wait_until(lambda: len(consumer.frames) >= 5, 60, message="frames from the simulator")
    wait_port("127.0.0.1", port, timeout=30)
    heartbeats: list[float] = []
    link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    reading = threading.Event()
    reading.set()

    def read_heartbeats() -> None:
        while reading.is_set():
            msg = link.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is not None:
                heartbeats.append(time.monotonic())

    reader = threading.Thread(target=read_heartbeats, daemon=True)
    reader.start()
    # Nobody has answered yet: the world runs.
    assert wait_until(lambda: stats and stats[-1]["lockstep"]["state"] == WAITING_FOR_CONSUMER, 10,
                      message="the simulator's stats")

    # Answered: the world runs, never more than the lead ahead of the answers.
    consumer.answer_for(1.5)
    assert consumer.answered_s > 0
    wait_until(lambda: stats[-1]["lockstep"]["state"] == LOCKED, 10, message="lockstep to lock")

    # Silent: it holds (no frame beyond the last answer + the lead), for as long as we stay silent.
    held_at, stopped_at = consumer.answered_s, consumer.answered_at
    time.sleep(1.0)
    late = consumer.frames_beyond(held_at + LEAD_S)
    assert all(arrived >= stopped_at + TIMEOUT_S for _, arrived in late), \
        f"frames past {held_at + LEAD_S:.2f} s while the answers stopped: {late}"

    # Answering again releases it.
    consumer.answer_for(1.0)
    assert consumer.answered_s > held_at + LEAD_S, "answers released the world"

    # Silent for longer than the timeout: the world free-runs, not earlier.
    held_at, stopped_at = consumer.answered_s, consumer.answered_at
    wait_until(lambda: consumer.frames_beyond(held_at + LEAD_S + 1.0), 30, message="the world to free-run")
    first_late = consumer.frames_beyond(held_at + LEAD_S)[0]
    assert first_late[1] >= stopped_at + TIMEOUT_S, "released before the timeout"
    # while held no simulated time passed, yet the vehicle kept its link alive: a HEARTBEAT a wall second
    held = [t for t in heartbeats if stopped_at + 0.5 <= t <= first_late[1]]
    assert len(held) >= 2, (held, stopped_at, first_late)
    wait_until(lambda: stats[-1]["lockstep"]["state"] == FREE_RUNNING, 10, message="stats to say free-running")
    assert stats[-1]["lockstep"]["free_runs"] == 1      # the short silence did not count
    assert stats[-1]["real_time_factor_recent"] > 0.2   # the pace it achieved, free-running
    assert stats[-1]["lockstep"]["longest_pause_s"] >= TIMEOUT_S - 0.5   # the pause began once it reached the lead

    # Answers return: it locks again.
    consumer.answer_for(1.0)
    wait_until(lambda: stats[-1]["lockstep"]["state"] == LOCKED, 10, message="lockstep to lock again")
    assert sim.poll() is None
    reading.clear()
    reader.join(timeout=2)
    link.close()
    log = sim.log_path.read_text()
    assert log.count("the world free-runs until answers come again") == 1, log[-3000:]


def test_the_sim_flags_and_settings():
    import argparse

    from services.simulator.service import SimulatorSettings, add_sim_arguments, env_from_args

    parser = argparse.ArgumentParser()
    add_sim_arguments(parser)
    env = env_from_args(parser.parse_args(["--lockstep", "--lockstep-lead", "0.2", "--lockstep-timeout", "1.5"]))
    assert env == {"TREPANG_SIMULATOR_LOCKSTEP": "true", "TREPANG_SIMULATOR_LOCKSTEP_LEAD_S": "0.2",
                   "TREPANG_SIMULATOR_LOCKSTEP_TIMEOUT_S": "1.5"}
    assert SimulatorSettings().lockstep is False
    with pytest.raises(ValueError, match="does not answer camera frames"):
        SimulatorSettings(lockstep_topic="vehicle/telemetry")
    with pytest.raises(ValueError):
        SimulatorSettings(lockstep_lead_s=0.0)


@pytest.mark.timeout(120)
def test_a_short_hold_trips_no_failsafe_a_long_one_does(spawn, make_bus):
    """The gateway bounds a command's age by 1 s of host time; a controller on the vehicle
    clock (as the fuzzy servo) sends nothing while the world is held. A hold of a few hundred
    ms must leave the vehicle under command; a hold past the bound puts it in neutral (safe)."""
    bus = make_bus("lockstep-test")
    consumer = Consumer(bus)
    port = free_port()
    sim = spawn(["services.simulator.service", "--mavlink", f"tcp:127.0.0.1:{port}", "--seed", "2",
                 "--camera-hz", "10", "--lockstep", "--lockstep-lead", str(LEAD_S), "--lockstep-timeout", "5"],
                env={"TREPANG_SIMULATOR_CAMERA_WIDTH": "160", "TREPANG_SIMULATOR_CAMERA_HEIGHT": "120"},
                name="simulator")
    spawn(["services.vehicle_gateway.service"], env={"TREPANG_VEHICLE_GATEWAY_CONNECTION": f"tcp:127.0.0.1:{port}"},
          name="gateway")
    pilot = bus.publisher(topics.CMD_PILOT)
    failsafes: list[tuple[float, str]] = []
    clock = {"vehicle_s": None}

    def on_telemetry(tele) -> None:
        if tele.failsafe:
            failsafes.append((time.monotonic(), tele.failsafe))
        if tele.vehicle_time_s is not None and (clock["vehicle_s"] is None or tele.vehicle_time_s > clock["vehicle_s"]):
            clock["vehicle_s"] = tele.vehicle_time_s      # a controller steps on the vehicle clock only
            pilot.put(Command(surge=0.2))

    bus.subscribe(topics.TELEMETRY, on_telemetry)
    answering = threading.Event()
    answering.set()
    done = threading.Event()

    def answer() -> None:
        while not done.is_set():
            if answering.is_set():
                consumer.answer_for(0.05)
            else:
                time.sleep(0.01)

    worker = threading.Thread(target=answer, daemon=True)
    worker.start()
    try:
        wait_until(lambda: clock["vehicle_s"] is not None and consumer.answered_s > 0, 60,
                   message="telemetry from the gateway and frames answered")
        time.sleep(1.5)                                   # under command, locked

        def hold(seconds: float) -> list[str]:
            answering.clear()
            started = time.monotonic()
            time.sleep(0.1)                               # the answer in flight, if any, is out
            held_at = consumer.answered_s
            time.sleep(seconds - 0.1)
            assert not consumer.frames_beyond(held_at + LEAD_S), "the world was not held"
            answering.set()
            time.sleep(1.5)
            return [kind for at, kind in failsafes if at >= started]

        assert hold(0.3) == []
        assert "pilot_silent" in hold(1.8)               # past the 1 s host bound: neutral
        assert hold(0.3) == []                           # and back under command after it
    finally:
        done.set()
        worker.join(timeout=2)
    assert sim.poll() is None
    assert "Lost manual control" not in sim.log_path.read_text()   # the autopilot's 3 s failsafe: simulated time
