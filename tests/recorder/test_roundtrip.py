"""A 10 s live recording by the recorder service, replayed and exported.

The stack is synthetic but well formed and on a real bus: 30 Hz 640x480 JPEG
camera (cv2), 90 Hz gaze, 50 Hz telemetry, 25 Hz pilot commands, 10 Hz
detections, capture events every 3 s, plus garbage at 10 Hz on cmd/pilot and
JSON on a key no topic names. The recording is made once for the module.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from services.recorder import reader
from shared import dataset as ds
from tests.recorder import synthetic
from shared import topics as t
from shared.bus import open_bus
from shared.schemas import RecorderRequest
from shared.settings import BusSettings
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parents[2]
DURATION_S = 10.0
EPISODE_S = 3.0


def recorder_env(router_endpoint: str, vehicle: str, directory: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"PYTHONUNBUFFERED": "1", "TREPANG_VEHICLE": vehicle, "TREPANG_BUS__MODE": "client",
                "TREPANG_BUS__CONNECT": json.dumps([router_endpoint]), "TREPANG_STATE_DIR": str(directory / "state"),
                "TREPANG_RECORDER_DIRECTORY": str(directory)})
    env.update(extra)
    return env


def start_recorder(router_endpoint, vehicle, directory, log_path, preexec=None, argv_prefix=(), **extra):
    log = open(log_path, "ab")
    proc = subprocess.Popen([*argv_prefix, sys.executable, "-m", "services.recorder.service"],
                            env=recorder_env(router_endpoint, vehicle, directory, **extra), cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT, preexec_fn=preexec)
    proc.log_file = log  # type: ignore[attr-defined]
    return proc


def stop_process(proc) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    proc.log_file.close()


def wait_recorder(bus, timeout=20.0):
    wait_until(lambda: bus.alive("recorder", timeout_s=0.3), timeout, message="the recorder service")


def publishers(bus):
    def publish(topic, msg):
        bus.publisher(topic).put(msg)

    def publish_image(topic, header, data):
        bus.publisher(topic).put_image(header, data)

    return publish, publish_image


@pytest.fixture(scope="module")
def live(router_endpoint, tmp_path_factory):
    vehicle = f"t{uuid.uuid4().hex[:10]}"
    directory = tmp_path_factory.mktemp("recordings")
    proc = start_recorder(router_endpoint, vehicle, directory, directory / "recorder.log")
    bus = open_bus(BusSettings(connect=[router_endpoint]), vehicle, "stack")
    try:
        wait_recorder(bus)
        captured: list = []
        bus.subscribe_raw(t.all_keys(vehicle), captured.append)
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="live"))
        assert reply.ok and reply.status.active, reply.message
        time.sleep(0.5)  # the recorder's subscription reaches the router
        garbage_key, unknown_key = t.CMD_PILOT.key(vehicle), f"trepang/{vehicle}/newarea/thing"

        def extra(t_s: float) -> None:
            bus.put_raw(garbage_key, b"\xff\xfe garbage %d" % int(t_s * 10))
            bus.put_raw(unknown_key, json.dumps({"stamp_ns": time.time_ns(), "t": t_s}).encode())

        publish, publish_image = publishers(bus)
        counts = synthetic.run(publish, publish_image, DURATION_S, EPISODE_S, extra=extra)
        time.sleep(0.5)
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="stop"))
        assert reply.ok and not reply.status.active
        status_reply = reply
        sent_keys = {t.CAMERA_FORWARD.key(vehicle), t.GAZE_SAMPLE.key(vehicle), t.TELEMETRY.key(vehicle),
                     t.CMD_PILOT.key(vehicle), t.DETECTIONS.key(vehicle), t.CAPTURE.key(vehicle), unknown_key}
        yield {"vehicle": vehicle, "dir": directory, "file": Path(reply.files[0]), "reply": status_reply,
               "captured": [c for c in captured if c.key in sent_keys], "counts": counts, "sent_keys": sent_keys,
               "router": router_endpoint}
    finally:
        bus.close()
        stop_process(proc)


def test_every_message_is_recorded_byte_exact_in_order(live):
    recorded = [m for m in reader.iter_messages([live["file"]]) if m.key in live["sent_keys"]]
    live_wire = live["captured"]
    assert len(live_wire) > 2000
    # Per publisher, order is the wire's. (The garbage goes out at another Zenoh priority than
    # the pilot's publisher, so the two may interleave differently at two subscribers.)
    def stream(key, payload):
        return key, payload.startswith(b"\xff\xfe")

    for key, garbage in {stream(c.key, c.payload) for c in live_wire}:
        ours = [(c.payload, c.attachment) for c in live_wire if stream(c.key, c.payload) == (key, garbage)]
        theirs = [m.wire() for m in recorded if stream(m.key, m.wire()[0]) == (key, garbage)]
        assert ours and theirs == ours, f"{key}: {len(theirs)} recorded of {len(ours)} on the wire"
    assert len({c.key for c in live_wire}) == len(live["sent_keys"])
    # the garbage is recorded (as raw) and counted
    assert live["reply"].raw == sum(1 for m in recorded if m.kind == "raw") == live["counts"]["extra"]
    assert live["reply"].overflow == 0 and live["reply"].status.error == ""


def test_recording_opens_with_foxglove_schemas_and_info(live):
    from mcap.reader import make_reader

    with open(live["file"], "rb") as handle:
        summary = make_reader(handle).get_summary()
    by_topic = {c.topic: summary.schemas.get(c.schema_id) for c in summary.channels.values()}
    v = live["vehicle"]
    assert by_topic[t.CAMERA_FORWARD.key(v)].name == "foxglove.CompressedImage"
    assert any(k.startswith(f"trepang/{v}/log/recorder") and s.name == "foxglove.Log" for k, s in by_topic.items())
    assert by_topic[t.GAZE_SAMPLE.key(v)].name == "trepang.GazeSample"
    assert by_topic[t.CMD_PILOT.key(v) + "/_raw"] is None
    out = subprocess.run([sys.executable, "-m", "shared.cli", "record", "info", str(live["file"]),
                          "--json"], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    rates = {row["topic"]: row["rate_hz"] for row in info["topics"]}
    assert info["complete"] and 9.5 < info["duration_s"] < 13
    assert abs(rates[t.CAMERA_FORWARD.key(v)] - 30) < 1.5
    assert abs(rates[t.GAZE_SAMPLE.key(v)] - 90) < 4
    assert abs(rates[t.TELEMETRY.key(v)] - 50) < 2.5
    meta = info["metadata"]["trepang.recording"]
    assert meta["vehicle"] == v and meta["trepang_version"]
    assert "TOKEN" not in meta["environment"]


def test_replay_is_byte_identical_in_order_with_timing(live, tmp_path):
    target = f"r{uuid.uuid4().hex[:10]}"
    recorded = list(reader.iter_messages([live["file"]]))
    got: list = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.append(sample)

    with open_bus(BusSettings(connect=[live["router"]]), target, "listener") as bus:
        bus.subscribe_raw(t.all_keys(target), on_sample)
        time.sleep(0.3)
        report = tmp_path / "report.json"
        out = subprocess.run([sys.executable, "-m", "shared.cli", "replay", str(live["file"]),
                              "--vehicle-id", target, "--router", live["router"], "--report", str(report)],
                             capture_output=True, text=True, cwd=REPO, timeout=60)
        assert out.returncode == 0, out.stderr
        wait_until(lambda: len(got) >= len(recorded), 5, message="every replayed message")
        time.sleep(0.3)
    prefix = f"trepang/{live['vehicle']}/"
    expected = [(f"trepang/{target}/" + m.key[len(prefix):], *m.wire()) for m in recorded]
    assert [(g.key, g.payload, g.attachment) for g in got] == expected
    # relative timing: arrival at the listener against the recorded arrival times
    sent = np.array([m.log_time for m in recorded], dtype=np.int64)
    recv = np.array([g.received_ns for g in got], dtype=np.int64)
    error_ms = ((recv - recv[0]) - (sent - sent[0])) / 1e6
    error_ms -= np.median(error_ms)
    lateness = json.loads(report.read_text())["lateness_ms"]
    p = {q: float(np.percentile(abs(error_ms), q)) for q in (50, 90, 99)}
    print(f"replay timing: listener error p50 {p[50]:.2f} ms, p90 {p[90]:.2f} ms, p99 {p[99]:.2f} ms, "
          f"max {abs(error_ms).max():.2f} ms; sender lateness {lateness}")
    # The behaviour: messages come out at their recorded spacing, not in a burst or drifting
    # (a burst would put errors in the hundreds of ms). The speed target itself (p99 < 5 ms) is
    # measured by `make bench-recorder`; this bound leaves room for a 2-core machine busy with
    # other jobs (p90 5.4 ms was seen with two trainings running).
    assert lateness["p50"] < 2.0 and p[50] < 3.0
    assert p[90] < 15.0


def test_replay_filter_speed_and_offset(live):
    target = f"r{uuid.uuid4().hex[:10]}"
    got: list = []
    with open_bus(BusSettings(connect=[live["router"]]), target, "listener") as bus:
        bus.subscribe_raw(t.all_keys(target), got.append)
        time.sleep(0.3)
        started = time.monotonic()
        out = subprocess.run([sys.executable, "-m", "shared.cli", "replay", str(live["file"]),
                              "--vehicle-id", target, "--router", live["router"], "--speed", "4", "--start", "6",
                              "--topics", "gaze/*", "--warmup", "0.3"],
                             capture_output=True, text=True, cwd=REPO, timeout=60)
        took = time.monotonic() - started
        assert out.returncode == 0, out.stderr
        time.sleep(0.3)
    recorded = list(reader.iter_messages([live["file"]]))
    t0 = recorded[0].log_time
    expected = [m.wire()[0] for m in recorded if m.key.endswith("/gaze/sample") and m.log_time >= t0 + 6e9]
    assert {g.key for g in got} == {t.GAZE_SAMPLE.key(target)}
    assert [g.payload for g in got] == expected
    span = (recorded[-1].log_time - t0 - 6e9) / 1e9
    assert took < 0.3 + span / 4 + 3.0  # at 4x speed (plus start-up)


def test_export_makes_a_dataset_with_episodes_phases_and_split(live, tmp_path):
    out_dir = tmp_path / "dataset"
    out = subprocess.run([sys.executable, "-m", "shared.cli", "export", str(live["file"]),
                          "--out", str(out_dir), "--quiet"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    info = ds.read_info(out_dir)
    assert info["fps"] == 33.0 and info["total_episodes"] == 3  # captures at 3, 6, 9 s; the rest incomplete
    assert info["splits"] == {"train": "0:2", "test": "2:3"}
    for name in ("observation.image", "observation.depth", "observation.gaze", "action", "phase"):
        assert name in info["features"]
    assert info["features"]["observation.image"]["shape"] == [480, 640, 3]
    assert info["features"]["action"]["names"] == ["surge", "sway", "heave", "yaw"]
    episodes = ds.read_episodes(out_dir)
    assert [e["split"] for e in episodes] == ["train", "train", "test"]
    recorded_jpegs = {m.wire()[0] for m in reader.iter_messages([live["file"]], topics=["trepang/*/camera/*"])}
    agree = total = 0
    for e in episodes:
        assert e["success"] and e["phase_source"] == "heuristic"
        assert 2.8 < (e["end_ns"] - e["start_ns"]) / 1e9 < 3.8  # the first also holds the 0.5 s before the stack
        episode = ds.load_episode(out_dir, e["episode_index"])
        n = len(episode["frame_index"])
        assert 0.9 * 33 * 3 <= n <= 33 * 3 + 2
        assert episode["action"].shape == (n, 4) and episode["observation.gaze"].shape == (n, 2)
        assert episode["observation.gaze_valid"].mean() > 0.95
        phases = episode["phase"]
        assert list(np.unique(phases)) == [0, 1, 2] and np.all(np.diff(phases) >= 0)  # searching -> landing
        expected = np.array([synthetic.phase_at(ts, EPISODE_S)[1] for ts in episode["timestamp"]])
        agree += int((np.array(ds.PHASES)[phases] == expected).sum())
        total += n
        # the script: yaw while searching, surge while approaching, heave down while landing
        assert episode["action"][phases == 0, 3].mean() > 0.3 and episode["action"][phases == 1, 0].mean() > 0.4
        assert episode["action"][phases == 2, 2].mean() < -0.4
        assert episode["observation.depth"][phases == 2].max() > 2.3
        for path in episode["image_paths"][:: max(1, n // 5)]:
            assert Path(path).read_bytes() in recorded_jpegs
        gaze = ds.load_gaze(out_dir, e["episode_index"])
        assert 80 * 3 < len(gaze["log_time_ns"]) < 100 * 3
    assert agree / total > 0.9, f"phase labels agree with the script on {agree}/{total} frames"
    stats = json.loads((out_dir / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 4


def test_export_refuses_clearly(live, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    out = subprocess.run([sys.executable, "-m", "shared.cli", "export", str(live["file"]),
                          "--out", str(tmp_path / "full"), "--quiet"], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert out.returncode == 1 and "not empty" in out.stderr
    bad = tmp_path / "labels.json"
    bad.write_text(json.dumps({"version": 1, "episodes": [{"start_s": 5, "end_s": 2}]}))
    out = subprocess.run([sys.executable, "-m", "shared.cli", "export", str(live["file"]),
                          "--out", str(tmp_path / "o"), "--labels", str(bad), "--quiet"], capture_output=True,
                         text=True, cwd=REPO, timeout=60)
    assert out.returncode == 1 and "start_s < end_s" in out.stderr
