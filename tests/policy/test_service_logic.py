"""The policy service's decisions, in-process on a stand-in bus: when it commands, what it
resets, what it does with bad input. The service on the real bus is test_service.py."""

from __future__ import annotations

import collections
import time

import pytest

from services.policy.service import MODEL_DROP_KEY, PolicyService, PolicySettings
from shared import schemas as s
from shared.bus import LatestValue
from tests.policy.checkpoints import pinned_checkpoint
from tests.policy.dataset_maker import FEATURES

T0 = 1_700_000_000.0   # vehicle seconds


class FakeBus:
    """What the service calls on a bus, without a session: inputs to set, outputs to read."""

    def __init__(self) -> None:
        self.values: dict[str, LatestValue] = {}
        self.callbacks: dict[str, object] = {}
        self.out: dict[str, list] = collections.defaultdict(list)
        self.drops: collections.Counter = collections.Counter()

    def input(self, topic, callback=None):
        if callback is not None:
            self.callbacks[topic.name] = callback
            return None
        self.values[topic.name] = LatestValue()
        return self.values[topic.name]

    def subscribe(self, topic, callback, *suffix):
        self.callbacks[topic.name] = callback

    def key(self, topic, *suffix):
        return f"trepang/test/{topic.name}"

    def publisher(self, topic, *suffix):
        sink = self.out[topic.name]
        return type("Pub", (), {"put": staticmethod(sink.append)})()

    def count_drop(self, key, reason):
        self.drops[key] += 1

    def set(self, name, msg):
        self.values[name]._set(msg)


def make_service(model, **settings) -> tuple[PolicyService, FakeBus]:
    bus = FakeBus()
    service = PolicyService(PolicySettings(model=model, **settings), bus)
    service.start()
    return service, bus


def autonomous(bus, controller=s.Controller.policy, revision=1):
    bus.set("control/mode", s.ModeState(mode=s.OperatingMode.autonomous, controller=controller, revision=revision))


def frame(service, t, n=FEATURES, depth_valid=True, model=""):
    """One features message of frame time ``t`` (vehicle s), handled as the worker does."""
    f = s.GazeFeatures(image_seq=0, frame_stamp_ns=round(t * 1e9), features=[0.1] * n, depth_m=3.0,
                       depth_valid=depth_valid, model=model)
    service._handle(f, time.perf_counter())


def telemetry(bus, t):
    bus.set("vehicle/telemetry", s.Telemetry(link=s.LinkState.up, armed=True, depth_m=3.0, stamp_ns=round(t * 1e9)))


def last(bus, name="cmd/policy"):
    return bus.out[name][-1]


@pytest.fixture(scope="module")
def servo_model(tmp_path_factory):
    return pinned_checkpoint(tmp_path_factory.mktemp("policy") / "servo.pt")


def test_neutral_until_autonomous_policy_then_each_frame_is_answered_at_once(servo_model):
    service, bus = make_service(servo_model)
    bus.set("control/mode", s.ModeState(mode=s.OperatingMode.pilot))
    frame(service, T0)
    assert not bus.out["cmd/policy"], "a frame in pilot mode publishes nothing of its own"
    service._tick()
    assert last(bus).is_neutral() and not last(bus).pump and last(bus).source is s.CommandSource.policy
    assert last(bus, "policy/state").phase == "idle" and last(bus, "policy/state").reason == "mode is pilot"
    autonomous(bus, s.Controller.fuzzy)
    service._tick()
    assert last(bus).is_neutral() and "fuzzy" in last(bus, "policy/state").reason

    autonomous(bus)
    frame(service, T0 + 0.07)
    cmd = last(bus)   # published by the frame itself, not by the next tick
    assert (cmd.surge, cmd.sway, cmd.heave, cmd.yaw, cmd.pump) == (0.3, 0.0, 0.0, 0.3, False)
    assert cmd.stamp_ns == round((T0 + 0.07) * 1e9), "stamped on the vehicle clock"
    state = last(bus, "policy/state")
    assert state.phase == "servo" and state.command_class is not None and state.model.startswith("servo.pt")
    service._tick()
    assert last(bus).surge == 0.3, "the ticks repeat the newest fresh command"

    # telemetry runs on, the features stop: stale after 0.5 s of vehicle time, then neutral and a reset
    resets = service.counts["resets"]
    telemetry(bus, T0 + 0.5)
    service._tick()
    assert last(bus).surge == 0.3
    telemetry(bus, T0 + 0.6)
    service._tick()
    assert last(bus).is_neutral() and service.counts["resets"] == resets + 1
    assert "stale" in last(bus, "policy/state").reason and service.runner.state is None


def test_each_entry_and_each_capture_restart_the_lstm(servo_model):
    service, bus = make_service(servo_model)
    autonomous(bus, revision=1)
    frame(service, T0)
    frame(service, T0 + 0.066)
    assert service.runner.state is not None and service.runner.last_t == pytest.approx(T0 + 0.066)
    service.bus.callbacks["capture/event"](s.CaptureEvent(label="sea_urchin"))
    service._tick()
    assert service.runner.state is None and last(bus).is_neutral(), "a capture ends the attempt"
    frame(service, T0 + 0.133)
    assert last(bus).surge == 0.3 and service.runner.state is not None
    autonomous(bus, revision=2)          # asked again (pilot and back between two ticks)
    service._tick()
    assert service.runner.state is None and last(bus).is_neutral()


def test_bad_features_a_failing_model_and_no_depth_give_neutral_and_are_counted(servo_model):
    service, bus = make_service(servo_model)
    autonomous(bus)
    frame(service, T0)
    assert last(bus).surge == 0.3
    frame(service, T0 + 0.066, n=FEATURES + 3)
    assert last(bus).is_neutral() and bus.drops["trepang/test/gaze/features"] == 1
    assert service.counts["bad_features"] == 1 and "features refused" in last(bus, "policy/state").reason
    service._tick()
    assert last(bus).is_neutral(), "the old command is not repeated after a refused frame"
    frame(service, T0 + 0.133)
    assert last(bus).surge == 0.3, "the next good frame commands again"

    def broken(*args, **kwargs):
        raise RuntimeError("CUDA error: an illegal memory access")

    service.runner.model.forward = broken
    frame(service, T0 + 0.2)
    assert last(bus).is_neutral() and bus.drops[MODEL_DROP_KEY] == 1 and service.counts["model_errors"] == 1
    assert service.runner.state is None
    del service.runner.model.forward
    frame(service, T0 + 0.266, depth_valid=False)
    assert last(bus).is_neutral() and "no depth" in last(bus, "policy/state").reason
    frame(service, T0 + 0.333)
    assert last(bus).surge == 0.3


def test_features_from_another_gaze_model_give_neutral_and_are_counted(tmp_path):
    model = pinned_checkpoint(tmp_path / "policy.pt", encoder="default.pt (a, epoch 7)")
    service, bus = make_service(model)
    autonomous(bus)
    frame(service, T0, model="default.pt (a, epoch 7)")
    assert last(bus).surge == 0.3
    frame(service, T0 + 0.066, model="best.pt (b, epoch 3)")
    assert last(bus).is_neutral() and service.counts["wrong_encoder"] == 1
    assert bus.drops["trepang/test/gaze/features"] == 1
    assert "best.pt (b, epoch 3)" in last(bus, "policy/state").reason
    frame(service, T0 + 0.133, model="default.pt (a, epoch 7)")
    assert last(bus).surge == 0.3, "the policy's own encoder commands again"


def test_the_landing_decision_descends_and_pumps(tmp_path):
    service, bus = make_service(pinned_checkpoint(tmp_path / "land.pt", land=True), landing_enter_steps=3)
    autonomous(bus)
    for i in range(3):
        frame(service, T0 + i / 15)
    cmd, state = last(bus), last(bus, "policy/state")
    assert cmd.pump and cmd.heave == -0.4 and cmd.surge == 0.3
    assert state.phase == "land" and state.p_land > 0.99 and "descend and pump" in state.reason


def test_without_a_model_it_is_degraded_and_says_what_to_do(tmp_path):
    service, bus = make_service(tmp_path / "none.pt")
    assert service.state == "degraded"
    autonomous(bus)
    frame(service, T0)
    service._tick()
    state = last(bus, "policy/state")
    assert last(bus).is_neutral() and state.reason == "no policy model loaded"
    assert "no policy model at" in state.model_error and "trepang policy train" in state.model_error
    assert service.stats_detail()["model_error"] == state.model_error


def test_landing_settings_need_hysteresis(tmp_path):
    with pytest.raises(ValueError, match="hysteresis"):
        PolicySettings(model=tmp_path / "x.pt", landing_enter_p=0.4, landing_leave_p=0.5)
