"""Whole stack: the simulator (camera on) and the vehicle gateway under `Launcher`, recorded by the
recorder service, then replayed and exported."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from services.recorder import codec, reader
from shared import dataset as ds
from shared import schemas as s, topics as t
from shared.bus import open_bus
from shared.jpeg import decode_image
from shared.launcher import Launcher, free_port
from shared.registry import discover
from shared.schemas import RecorderRequest
from shared.settings import BusSettings
from tests.helpers import wait_until
from tests.recorder.test_roundtrip import REPO

pytestmark = pytest.mark.slow


def test_record_replay_export_the_real_stack(router_endpoint, tmp_path):
    specs = discover()
    for name in ("simulator", "vehicle_gateway", "recorder"):
        if name not in specs:
            pytest.fail(f"the whole-stack recorder test needs the {name} service")
    vehicle = f"s{uuid.uuid4().hex[:10]}"
    sim_port = free_port()
    env = {"PYTHONUNBUFFERED": "1", "TREPANG_STATE_DIR": str(tmp_path / "state"),
           "TREPANG_RECORDER_DIRECTORY": str(tmp_path),
           "TREPANG_SIMULATOR_MAVLINK": json.dumps([f"tcp:127.0.0.1:{sim_port}"]),
           "TREPANG_SIMULATOR_CAMERA_HZ": "10", "TREPANG_SIMULATOR_CURRENTS": "false",
           "TREPANG_VEHICLE_GATEWAY_MAVLINK": f"tcp:127.0.0.1:{sim_port}"}
    log = open(tmp_path / "stack.log", "w")
    launcher = Launcher([specs["simulator"], specs["vehicle_gateway"], specs["recorder"]], router_endpoint,
                        start_router=False, env=env, output=log, vehicle=vehicle)
    launcher.start()
    bus = open_bus(BusSettings(connect=[router_endpoint]), vehicle, "stack_test")
    stop = threading.Event()
    try:
        telemetry = bus.latest(t.TELEMETRY)
        frames = bus.latest(t.CAMERA_FORWARD)
        wait_until(lambda: telemetry.get() is not None and telemetry.get().link.value == "up"
                   and telemetry.get().depth_m is not None and frames.get() is not None, 60,
                   message="telemetry with depth and camera frames from the stack")
        wait_until(lambda: bus.alive("recorder", timeout_s=0.3), 20, message="the recorder")
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="stack"))
        assert reply.ok, reply.message

        def pilot() -> None:  # the operator's joystick at 25 Hz
            while not stop.wait(0.04):
                bus.publish(t.CMD_PILOT, s.Command(surge=0.3, yaw=0.1))

        thread = threading.Thread(target=pilot, daemon=True)
        thread.start()
        time.sleep(5.0)
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="stop"))
        assert reply.ok and not reply.status.error
        stop.set()
        thread.join()

        path = tmp_path / "stack.mcap"
        info = reader.info(path)
        by_key = {row["key"]: row for row in info["topics"]}
        cam = by_key[t.CAMERA_FORWARD.key(vehicle)]
        assert cam["schema"] == "foxglove.CompressedImage" and cam["count"] >= 30
        assert by_key[t.TELEMETRY.key(vehicle)]["schema"] == "trepang.Telemetry"
        assert by_key[t.CMD_PILOT.key(vehicle)]["count"] >= 80
        assert any(row["schema"] == "foxglove.Log" for row in info["topics"])
        assert info["messages"] == reply.status.messages and reply.raw == 0
        # the simulator's frames decode, as Foxglove would show them
        first = next(m for m in reader.iter_file(path) if m.kind == codec.KIND_IMAGE)
        header, jpeg = codec.decode_image(first.data)
        image = decode_image(jpeg)
        assert image.shape == (header.height, header.width, 3)

        # replay onto another vehicle: every message back, bytes and order
        target = f"r{uuid.uuid4().hex[:10]}"
        got: list = []
        with open_bus(BusSettings(connect=[router_endpoint]), target, "listener") as listener:
            listener.subscribe_raw(t.all_keys(target), got.append)
            time.sleep(0.3)
            out = subprocess.run([sys.executable, "-m", "shared.cli", "replay", str(path), "--vehicle-id",
                                  target, "--router", router_endpoint], capture_output=True, text=True, cwd=REPO,
                                 timeout=60)
            assert out.returncode == 0, out.stderr
            recorded = list(reader.iter_messages([path]))
            wait_until(lambda: len(got) >= len(recorded), 5, message="the replayed messages")
        assert [(g.key.split("/", 2)[2], g.payload, g.attachment) for g in got] == \
               [(m.key.split("/", 2)[2], *m.wire()) for m in recorded]

        # export: no capture in 5 s, so one unsuccessful episode of ~5 s
        out = subprocess.run([sys.executable, "-m", "shared.cli", "export", str(path), "--out",
                              str(tmp_path / "ds"), "--quiet"], capture_output=True, text=True, cwd=REPO, timeout=60)
        assert out.returncode == 0, out.stderr
        (episode,) = ds.read_episodes(tmp_path / "ds")
        assert not episode["success"] and episode["length"] > 100
        data = ds.load_episode(tmp_path / "ds", 0)
        assert np.allclose(data["action"][:, 0], 0.3) and np.all(np.isfinite(data["observation.depth"]))
    finally:
        stop.set()
        bus.close()
        launcher.stop()
        log.close()
