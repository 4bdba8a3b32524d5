"""The policy service on the real bus: a real router, the real service process; then with the
real vehicle gateway, control plane and simulator, seen at the MAVLink wire."""

from __future__ import annotations

import os
import secrets
import signal
import threading
import time

import httpx
import pytest

from shared import schemas as s, topics as t
from shared.launcher import free_port
from tests.helpers import wait_port, wait_until
from tests.policy.checkpoints import pinned_checkpoint
from tests.policy.dataset_maker import FEATURES
from tests.vehicle_gateway.wiretap import WireTap

SURGE, YAW = 0.3, 0.3              # what the pinned model commands
FEATURES_STALE_S = 0.5
PERIOD_S = 0.04                    # the service's and the gateway's 25 Hz
MARGIN_S = 0.25                    # a 2-core machine shared with other tests


class Recorder:
    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, msg) -> None:
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def since(self, t0: float) -> list:
        with self._lock:
            return [m for ts, m in self.items if ts >= t0]


class Feeder(threading.Thread):
    """Plays the gaze encoder: features at 15 Hz while ``features_on``, stamped with ``clock()``
    (vehicle ns); without a gateway also its telemetry (20 Hz) and the control plane's ``mode``."""

    def __init__(self, bus, clock=time.time_ns, telemetry: bool = True) -> None:
        super().__init__(daemon=True)
        self.clock, self.own_telemetry = clock, telemetry
        self.features_pub = bus.publisher(t.GAZE_FEATURES)
        self.tele_pub = bus.publisher(t.TELEMETRY) if telemetry else None
        self.mode_pub = bus.publisher(t.MODE) if telemetry else None
        self.mode: s.ModeState | None = None
        self.features_on = True
        self.last_features_ns = 0
        self.stop = threading.Event()

    def run(self) -> None:
        i = 0
        while not self.stop.wait(1 / 60):
            stamp = self.clock()
            if i % 4 == 0 and self.features_on:
                self.features_pub.put(s.GazeFeatures(image_seq=i, frame_stamp_ns=stamp, features=[0.1] * FEATURES,
                                                     depth_m=3.0, depth_norm=-0.4, model="stand-in"))
                self.last_features_ns = stamp
            if i % 3 == 0 and self.tele_pub is not None:
                self.tele_pub.put(s.Telemetry(link=s.LinkState.up, armed=True, depth_m=3.0, stamp_ns=stamp))
            if i % 12 == 0 and self.mode is not None:
                self.mode_pub.put(self.mode.model_copy())
            i += 1


@pytest.fixture
def policy_env(tmp_path):
    model = tmp_path / "models" / "policy.pt"
    return model, {"TREPANG_POLICY_MODEL": str(model), "TREPANG_POLICY_RELOAD_CHECK_S": "0.2",
                   "TREPANG_POLICY_FEATURES_STALE_S": str(FEATURES_STALE_S), "OMP_NUM_THREADS": "1"}


def test_commands_in_autonomous_policy_only_and_neutral_once_the_features_stop(spawn, make_bus, policy_env):
    model, env = policy_env
    pinned_checkpoint(model, command=(SURGE, 0.0, 0.0, YAW))
    proc = spawn(["services.policy.service"], env=env, name="policy")
    bus = make_bus("tester")
    commands, states = Recorder(), Recorder()
    bus.subscribe(t.CMD_POLICY, commands)
    bus.subscribe(t.POLICY_STATE, states)
    wait_until(lambda: bus.alive("policy"), 60, message="the policy's health token")
    feeder = Feeder(bus)
    feeder.mode = s.ModeState(mode=s.OperatingMode.pilot)
    feeder.start()
    try:
        # pilot mode: neutral at 25 Hz, whatever the features
        wait_until(lambda: any(st.reason == "mode is pilot" for st in states.since(0)), 10, message="pilot seen")
        t0 = time.monotonic()
        time.sleep(1.0)
        window = commands.since(t0)
        assert len(window) >= 25 * 0.6, f"only {len(window)} commands in 1 s"
        assert all(c.is_neutral() and not c.pump and c.source is s.CommandSource.policy for c in window)

        # autonomous with the policy controller: the model's command, stamped on the vehicle clock
        feeder.mode = s.ModeState(mode=s.OperatingMode.autonomous, controller=s.Controller.policy, revision=1)
        t1 = time.monotonic()
        wait_until(lambda: any(c.surge == SURGE for c in commands.since(t1)), 5, message="the model's command")
        time.sleep(0.5)
        active = commands.since(t1 + 0.3)
        assert active and all((c.surge, c.yaw, c.heave, c.pump) == (SURGE, YAW, 0.0, False) for c in active)
        assert abs(active[-1].stamp_ns - time.time_ns()) < 0.5e9
        state = states.since(t1)[-1]
        assert state.phase == "servo" and state.model.startswith("policy.pt") and state.features_age_s < 0.5

        # the features stop (telemetry goes on): neutral once the last is older than 0.5 s of vehicle time
        feeder.features_on = False
        time.sleep(0.05)
        last_ns = feeder.last_features_ns
        t2 = time.monotonic()
        time.sleep(FEATURES_STALE_S + 0.5)
        after = [c for c in commands.since(t2)]
        first_neutral = next(i for i, c in enumerate(after) if c.is_neutral())
        assert all(not c.is_neutral() for c in after[:first_neutral])
        assert all(c.is_neutral() for c in after[first_neutral:]), "never the old command again"
        steering_until = max((c.stamp_ns for c in after[:first_neutral]), default=last_ns)
        assert (steering_until - last_ns) / 1e9 <= FEATURES_STALE_S, "a command from features over 0.5 s old"
        assert (after[first_neutral].stamp_ns - last_ns) / 1e9 <= FEATURES_STALE_S + PERIOD_S + MARGIN_S
        assert "stale" in states.since(t2)[-1].reason
        assert proc.poll() is None
    finally:
        feeder.stop.set()


def test_without_a_model_it_is_degraded_with_the_reason_then_runs_once_one_appears(spawn, make_bus, policy_env):
    model, env = policy_env                       # not there yet
    spawn(["services.policy.service"], env=env, name="policy")
    bus = make_bus("tester")
    stats, states = bus.latest(t.STATS, "policy", "*"), Recorder()
    bus.subscribe(t.POLICY_STATE, states)
    wait_until(lambda: (st := stats.get()) is not None and st.state == "degraded"
               and "no policy model at" in st.detail["model_error"], 60, message="degraded, saying why")
    state = wait_until(lambda: states.since(0), 5, message="a policy state")[-1]
    assert state.phase == "idle" and "trepang policy train" in state.model_error
    pinned_checkpoint(model)
    wait_until(lambda: (st := stats.get()) is not None and st.state == "running" and st.detail["model"], 20,
               message="running once the file appeared")
    wait_until(lambda: (st := states.since(0)[-1]).model.startswith("policy.pt") and not st.model_error, 5,
               message="the state names the model")


# ---------------------------------------------------------------------- with the gateway and the simulator

def test_through_the_gateway_refused_without_a_model_then_the_pilot_wins_and_silence_is_neutral(
        spawn, make_bus, policy_env):
    """Simulator <- wire tap <- gateway, the control plane, the policy (no model at first); this
    test plays the gaze encoder, stamping features with the vehicle's clock (its telemetry)."""
    model, env = policy_env
    sim_port, api_port, token = free_port(), free_port(), secrets.token_urlsafe(12)
    tap = WireTap(("127.0.0.1", sim_port))
    stack_env = {"TREPANG_CONTROL_PLANE_PORT": str(api_port), "TREPANG_CONTROL_PLANE_TOKEN": token,
                 "TREPANG_SIMULATOR_MAVLINK": f'["tcp:127.0.0.1:{sim_port}"]', "TREPANG_SIMULATOR_CAMERA": "false",
                 "TREPANG_SIMULATOR_CURRENTS": "false", "TREPANG_VEHICLE_GATEWAY_MAVLINK": tap.url}
    for name in ("simulator", "vehicle_gateway", "control_plane"):
        spawn([f"services.{name}.service"], env=stack_env, name=name)
    policy = spawn(["services.policy.service"], env=env, name="policy")
    bus = make_bus("gaze_encoder")
    bus.declare_health()                           # the gaze encoder the policy controller needs
    telemetry = bus.latest(t.TELEMETRY)
    feeder = Feeder(bus, clock=lambda: telemetry.get().stamp_ns, telemetry=False)
    api = httpx.Client(base_url=f"http://127.0.0.1:{api_port}/api/v1",
                       headers={"Authorization": f"Bearer {token}"}, timeout=10)

    def policy_row():
        return next((r for r in api.get("/status").json()["services"] if r["service"] == "policy"), {})

    def autonomous():
        return api.put("/mode", json={"mode": "autonomous", "controller": "policy"})

    def wire_since(t0, pred):
        return [ts for ts, m in tap.sent("MANUAL_CONTROL", t0) if pred(m)]

    try:
        wait_port("127.0.0.1", api_port, 30)
        wait_until(lambda: api.get("/status").json()["vehicle_link"] == "up", 30, message="the vehicle link")
        assert api.post("/arm").status_code == 200
        wait_until(lambda: telemetry.get() is not None and telemetry.get().armed, 5, message="armed")
        feeder.start()

        # no model: the control plane refuses, naming the service and why
        wait_until(lambda: policy_row().get("state") == "degraded", 60, message="the policy degraded")
        refused = autonomous()
        assert refused.status_code == 409, refused.text
        assert "policy is degraded: no policy model at" in refused.json()["detail"]
        assert "trepang policy train" in refused.json()["detail"]

        pinned_checkpoint(model, command=(SURGE, 0.0, 0.0, YAW))
        wait_until(lambda: policy_row().get("state") == "running", 20, message="the policy running")
        assert autonomous().status_code == 200
        t0 = time.monotonic()
        wait_until(lambda: wire_since(t0, lambda m: m.x == 300 and m.r == 300), 5,
                   message="the policy's surge and yaw at the wire")

        # the pilot wins: input beyond the dead-band takes over at once, and the mode is handed back
        pressed = time.monotonic()
        assert api.put("/pilot", json={"sway": -0.5}).status_code == 200
        wire = wait_until(lambda: wire_since(pressed, lambda m: m.y == -500), 2, message="the pilot's sway")
        assert wire[0] - pressed <= PERIOD_S + MARGIN_S
        assert not wire_since(wire[0], lambda m: m.x == 300), "the policy drove on after the pilot"
        wait_until(lambda: api.get("/mode").json()["mode"] == "pilot", 3, message="handed back to the pilot")
        assert "pilot override" in api.get("/mode").json()["reason"]

        # the features stop: neutral at the wire within features_stale_s
        time.sleep(0.5)                            # the pilot's command times out (0.3 s)
        assert autonomous().status_code == 200
        t1 = time.monotonic()
        wait_until(lambda: wire_since(t1, lambda m: m.x == 300), 5, message="the policy drives again")
        feeder.features_on = False
        stopped = time.monotonic()
        quiet = wait_until(lambda: wire_since(stopped, lambda m: m.x == 0 and m.r == 0 and m.z == 500), 3,
                           interval=0.01, message="neutral at the wire")[0]
        assert quiet - stopped <= FEATURES_STALE_S + 2 * PERIOD_S + MARGIN_S
        assert api.get("/mode").json()["mode"] == "autonomous", "a neutral policy keeps the mode"

        # the policy dies: the gateway's source timeout (0.3 s) gives neutral, then the mode falls back
        feeder.features_on = True
        t2 = time.monotonic()
        wait_until(lambda: wire_since(t2, lambda m: m.x == 300), 5, message="the policy drives again")
        killed = time.monotonic()
        os.kill(policy.pid, signal.SIGKILL)
        dead = wait_until(lambda: wire_since(killed, lambda m: m.x == 0 and m.z == 500), 3, interval=0.01,
                          message="neutral after the kill")[0]
        assert dead - killed <= 0.3 + PERIOD_S + MARGIN_S
        wait_until(lambda: api.get("/mode").json()["mode"] == "pilot", 5, message="autonomous ended")
        print(f"\nfeatures stop -> neutral at the wire after {1000 * (quiet - stopped):.0f} ms; "
              f"kill -9 -> neutral after {1000 * (dead - killed):.0f} ms")
    finally:
        feeder.stop.set()
        try:
            api.post("/disarm")
        except httpx.HTTPError:
            pass
        api.close()
        tap.close()
