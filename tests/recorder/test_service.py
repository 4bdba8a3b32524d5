"""The recorder service under stress: kill -9, a full disk, an unwritable directory; the REST routes; the CLI."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message

from services.recorder import reader
from shared import schemas as s, topics as t
from shared.jpeg import encode_jpeg
from shared.launcher import free_port
from shared.schemas import RecorderRequest
from tests.helpers import wait_port, wait_until
from tests.recorder.test_roundtrip import REPO, start_recorder, stop_process, wait_recorder


class Pacer(threading.Thread):
    """Publishes telemetry with a known seq at a fixed rate and notes when each went out."""

    def __init__(self, bus, hz: float = 100.0, images: bool = False) -> None:
        super().__init__(daemon=True)
        self.bus, self.period, self.images = bus, 1.0 / hz, images
        self.rng = np.random.default_rng(0)
        self.sent: list[tuple[int, int]] = []   # (seq, wall ns)
        self.stop = threading.Event()

    def run(self) -> None:
        pub = self.bus.publisher(t.TELEMETRY)
        cam = self.bus.publisher(t.CAMERA_FORWARD)
        due = time.monotonic()
        while not self.stop.is_set():
            msg = s.Telemetry(depth_m=1.0)
            pub.put(msg)
            self.sent.append((msg.seq, time.time_ns()))
            if self.images:  # fresh noise every frame: nothing for zstd to squeeze
                noise = self.rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
                cam.put_image(s.ImageHeader(width=160, height=120), encode_jpeg(noise))
            due += self.period
            self.stop.wait(max(0.0, due - time.monotonic()))


def test_kill_9_loses_at_most_the_last_second(make_bus, router_endpoint, vehicle, tmp_path, request):
    proc = start_recorder(router_endpoint, vehicle, tmp_path, tmp_path / "rec.log")
    try:
        bus = make_bus("test")
        wait_recorder(bus)
        assert bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="killed")).ok
        time.sleep(0.5)
        pacer = Pacer(bus)
        pacer.start()
        request.addfinalizer(pacer.stop.set)
        time.sleep(3.0)
        killed_at = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        pacer.stop.set()
        pacer.join()
    finally:
        stop_process(proc)
    path = tmp_path / "killed.mcap"
    # A standard MCAP reader (the mcap package's stream reader) reads it up to where it stops.
    seqs = []
    channels = {}
    with open(path, "rb") as handle:
        try:
            for record in StreamReader(handle).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels[record.channel_id] == t.TELEMETRY.key(vehicle):
                    seqs.append(s.Telemetry.model_validate_json(record.data).seq)
        except Exception:
            pass  # the cut at the end: no summary, no footer
    state = reader.FileState(path)
    ours = [s.Telemetry.model_validate_json(m.data).seq for m in reader.iter_file(path, state)
            if m.key == t.TELEMETRY.key(vehicle)]
    assert not state.complete and ours == seqs
    assert seqs == list(range(len(seqs))), "a gap in the recovered messages"
    sent_before = [seq for seq, ns in pacer.sent if ns < killed_at - 1_000_000_000]
    assert len(sent_before) > 150
    assert len(seqs) >= len(sent_before), f"lost more than the last second: {len(seqs)} of {len(sent_before)}"
    # `trepang record repair` makes it a complete, indexed file with the same messages
    out = subprocess.run([sys.executable, "-m", "shared.cli", "record", "repair", str(path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    fixed = tmp_path / "killed_repaired.mcap"
    with open(fixed, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary.statistics.message_count == len(list(reader.iter_file(path)))
    assert [(m.key, m.log_time, m.data) for m in reader.iter_file(fixed)] == \
        [(m.key, m.log_time, m.data) for m in reader.iter_file(path)]
    assert reader.info(fixed)["metadata"]["trepang.recording"]["vehicle"] == vehicle


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_disk_full_stops_cleanly_with_a_clear_error(make_bus, router_endpoint, vehicle, tmp_path, request):
    limit = 400_000
    proc = start_recorder(router_endpoint, vehicle, tmp_path, tmp_path / "rec.log", preexec=_limit_file_size(limit))
    try:
        bus = make_bus("test")
        wait_recorder(bus)
        statuses: list[s.RecordingStatus] = []
        bus.subscribe(t.RECORDING, statuses.append)
        other: list = []
        listener = make_bus("other_service")
        listener.subscribe(t.TELEMETRY, other.append)
        assert bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="full")).ok
        time.sleep(0.5)
        pacer = Pacer(bus, hz=30, images=True)
        pacer.start()
        request.addfinalizer(pacer.stop.set)
        error = wait_until(lambda: next((st.error for st in statuses if st.error), None), 20,
                           message="an error in the recording status")
        assert "file-size limit" in error and "full.mcap" in error
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="status"))
        assert not reply.status.active and "file-size limit" in reply.status.error
        # the recorder is still up, and the bus carries on for everyone else
        before = len(other)
        time.sleep(1.0)
        assert len(other) >= before + 10  # 30 Hz telemetry still flowing
        assert proc.poll() is None and bus.alive("recorder")
        # a new start in a healthy place would work; here it is refused with the reason, not a crash
        again = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name="full2"))
        assert again.ok or "cannot write" in again.message or "file-size limit" in again.message
        bus.request(t.RECORDER_CONTROL, RecorderRequest(action="stop"))
        pacer.stop.set()
        pacer.join()
    finally:
        stop_process(proc)
    assert (tmp_path / "full.mcap").stat().st_size <= limit
    messages = list(reader.iter_file(tmp_path / "full.mcap"))
    assert len(messages) > 10  # what was written before the limit is readable
    log = (tmp_path / "rec.log").read_text()
    assert "file-size limit" in log and "Traceback" not in log


def test_unwritable_directory_and_bad_names_are_refused(make_bus, router_endpoint, vehicle, tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    proc = start_recorder(router_endpoint, vehicle, tmp_path, tmp_path / "rec.log",
                          TREPANG_RECORDER_DIRECTORY=str(blocker / "recordings"))
    try:
        bus = make_bus("test")
        wait_recorder(bus)
        reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start"))
        assert not reply.ok and "cannot write" in reply.message and "not_a_dir" in reply.message
        for name in ("../escape", "/etc/passwd", "a/b"):
            reply = bus.request(t.RECORDER_CONTROL, RecorderRequest(action="start", name=name))
            assert not reply.ok and "plain file name" in reply.message
        assert proc.poll() is None
    finally:
        stop_process(proc)


def test_rest_routes_start_stop_and_report(make_bus, router_endpoint, vehicle, tmp_path, service_env):
    port = free_port()
    token = "recorder-test-token"
    env = dict(service_env, TREPANG_CONTROL_PLANE_PORT=str(port), TREPANG_CONTROL_PLANE_TOKEN=token)
    log = open(tmp_path / "cp.log", "ab")
    plane = subprocess.Popen([sys.executable, "-m", "services.control_plane.service"], env=env, cwd=REPO,
                             stdout=log, stderr=subprocess.STDOUT)
    recorder = None
    try:
        wait_port("127.0.0.1", port, 30)
        base = f"http://127.0.0.1:{port}/api/v1"
        auth = {"Authorization": f"Bearer {token}"}
        with httpx.Client(timeout=15) as http:
            r = http.get(f"{base}/recording")
            assert r.status_code == 503 and "recorder service is not running" in r.json()["detail"]
            assert http.post(f"{base}/recording/start", headers=auth).status_code == 503
            assert http.post(f"{base}/recording/start").status_code == 401
            recorder = start_recorder(router_endpoint, vehicle, tmp_path, tmp_path / "rec.log")
            wait_recorder(make_bus("test"))
            assert http.post(f"{base}/recording/start").status_code == 401
            assert http.post(f"{base}/recording/start", headers=auth, json={"bogus": 1}).status_code == 422
            r = http.post(f"{base}/recording/start", headers=auth, json={"name": "api", "topics": ["mode/**",
                                                                                                  "control/**"]})
            assert r.status_code == 200, r.text
            assert r.json()["status"]["active"] and r.json()["files"][0].endswith("api.mcap")
            r = http.post(f"{base}/recording/start", headers=auth)
            assert r.status_code == 409 and "already recording" in r.json()["detail"]
            time.sleep(2.5)  # the control plane publishes the mode once a second
            r = http.get(f"{base}/recording")
            assert r.status_code == 200 and r.json()["status"]["active"] and r.json()["status"]["messages"] >= 1
            r = http.post(f"{base}/recording/stop", headers=auth)
            assert r.status_code == 200 and not r.json()["status"]["active"]
        # the same from the command line
        cli = [sys.executable, "-m", "shared.cli", "record"]
        out = subprocess.run([*cli, "start", "--name", "cli_started", "--router", router_endpoint], env=service_env,
                             cwd=REPO, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and json.loads(out.stdout)["status"]["active"], out.stdout + out.stderr
        out = subprocess.run([*cli, "stop", "--router", router_endpoint], env=service_env, cwd=REPO,
                             capture_output=True, text=True, timeout=30)
        reply = json.loads(out.stdout)
        assert out.returncode == 0 and not reply["status"]["active"] and reply["files"][0].endswith("cli_started.mcap")
        assert reader.info(tmp_path / "cli_started.mcap")["complete"]
        summary = reader.info(tmp_path / "api.mcap")
        assert summary["complete"]
        assert {row["key"] for row in summary["topics"]} == {t.MODE.key(vehicle)}
    finally:
        if recorder is not None:
            stop_process(recorder)
        plane.send_signal(signal.SIGTERM)
        try:
            plane.wait(5)
        except subprocess.TimeoutExpired:
            plane.kill()
        log.close()


def test_cli_record_with_topic_filter_and_duration(make_bus, router_endpoint, vehicle, tmp_path, service_env):
    bus = make_bus("stack")
    out = tmp_path / "cli.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "record", "--out", str(out),
                             "--duration", "3", "--topics", "gaze/*", "trepang/*/gaze/sample", "--router", router_endpoint,
                             "--quiet"],
                            env=service_env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.02):
            bus.publish(t.GAZE_SAMPLE, s.GazeSample(u=0.5, v=0.5))
            bus.publish(t.TELEMETRY, s.Telemetry())

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        stop.set()
        thread.join()
    assert proc.returncode == 0, stderr
    result = json.loads(stdout.strip().splitlines()[-1])
    assert result["messages"] > 50 and result["error"] == ""
    summary = reader.info(out)
    assert [row["key"] for row in summary["topics"]] == [t.GAZE_SAMPLE.key(vehicle)]
    # two overlapping filters, each message once
    seqs = [s.GazeSample.model_validate_json(m.data).seq for m in reader.iter_file(out)]
    assert len(seqs) == len(set(seqs)) == summary["messages"]
    # the same file again without --force is refused, the recording kept
    again = subprocess.run([sys.executable, "-m", "shared.cli", "record", "--out", str(out),
                            "--duration", "1", "--router", router_endpoint], env=service_env, cwd=REPO,
                           capture_output=True, text=True, timeout=30)
    assert again.returncode == 1 and "exists already" in again.stderr
    assert reader.info(out)["messages"] == summary["messages"]
