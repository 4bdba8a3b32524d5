"""A controller's process alive but degraded (no model loaded) is not ready: the mode machine
refuses autonomous naming it and its reason, alone and through the real control plane."""

from __future__ import annotations

import time

import httpx
import pytest

from services.control_plane.modes import ModeMachine, TransitionRefused, VehicleReadiness
from shared import schemas as s, topics as t
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until

TOKEN = "test-token-not-a-secret"
NO_MODEL = "no policy model at /m/default.pt: train one with `trepang policy train`"
READY = VehicleReadiness(link_up=True, armed=True, depth_m=2.0, heading_deg=0.0)
POLICY = s.ModeRequest(mode=s.OperatingMode.autonomous, controller=s.Controller.policy)


def test_a_degraded_service_is_refused_with_its_name_and_reason_and_a_ready_one_is_not():
    machine = ModeMachine()
    alive = {"gaze_encoder", "policy", "detector", "fuzzy_servo"}
    with pytest.raises(TransitionRefused) as refused:
        machine.request(POLICY, READY, alive, {"policy": NO_MODEL})
    assert str(refused.value) == ("autonomous with the policy controller needs policy ready; "
                                  f"policy is degraded: {NO_MODEL}")
    assert machine.state.mode is s.OperatingMode.pilot
    # the other controller does not need the policy
    fuzzy = machine.request(s.ModeRequest(mode=s.OperatingMode.autonomous, controller=s.Controller.fuzzy), READY,
                            alive, {"policy": NO_MODEL})
    assert fuzzy.mode is s.OperatingMode.autonomous and fuzzy.controller is s.Controller.fuzzy
    # both degraded: both named
    with pytest.raises(TransitionRefused, match="gaze_encoder and policy ready; gaze_encoder is degraded: x; policy"):
        machine.request(POLICY, READY, alive, {"gaze_encoder": "x", "policy": NO_MODEL})
    assert machine.request(POLICY, READY, alive).mode is s.OperatingMode.autonomous


def test_a_required_service_that_degrades_in_autonomous_hands_back_to_the_pilot():
    machine = ModeMachine()
    alive = {"gaze_encoder", "policy"}
    machine.request(POLICY, READY, alive)
    assert machine.observe(READY, alive, {"detector": "no model"}) is None, "not the policy's business"
    changed = machine.observe(READY, alive, {"gaze_encoder": "no gaze model at /e.pt"})
    assert changed.mode is s.OperatingMode.pilot and changed.reason == "gaze_encoder degraded: no gaze model at /e.pt"


@pytest.fixture
def plane(spawn):
    port = free_port()
    spawn(["services.control_plane.service"],
          env={"TREPANG_CONTROL_PLANE_PORT": str(port), "TREPANG_CONTROL_PLANE_TOKEN": TOKEN})
    wait_port("127.0.0.1", port, 20)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1", headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=10)
    yield client
    client.close()


def test_the_control_plane_reads_degraded_from_the_stats_and_refuses_saying_why(plane, make_bus):
    gateway, encoder, policy = make_bus("vehicle_gateway"), make_bus("gaze_encoder"), make_bus("policy")
    encoder.declare_health()
    policy.declare_health()

    def tick(state: str, detail: dict) -> None:
        gateway.publish(t.TELEMETRY, s.Telemetry(link=s.LinkState.up, armed=True, depth_m=2.0, heading_deg=0.0))
        policy.publish(t.STATS, s.ServiceStats(service="policy", instance=policy.instance, pid=1, state=state,
                                               detail=detail), "policy", policy.instance)

    def policy_state() -> str | None:
        rows = plane.get("/status").json()["services"]
        return next((r.get("state") for r in rows if r["service"] == "policy"), None)

    tick("degraded", {"model_error": NO_MODEL})
    wait_until(lambda: policy_state() == "degraded", 10, message="the policy's stats seen")
    r = plane.put("/mode", json={"mode": "autonomous", "controller": "policy"})
    assert r.status_code == 409 and r.json()["detail"].endswith(f"policy is degraded: {NO_MODEL}"), r.text
    tick("running", {"model": "best.pt (epoch 3)", "model_error": ""})
    wait_until(lambda: policy_state() == "running", 10, message="the policy running")
    time.sleep(0.1)
    r = plane.put("/mode", json={"mode": "autonomous", "controller": "policy"})
    assert r.status_code == 200 and r.json()["controller"] == "policy", r.text
