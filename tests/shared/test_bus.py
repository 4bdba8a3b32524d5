"""The bus across real processes on a real Zenoh router (no mocks)."""

from __future__ import annotations

import json
import time

import pytest

from shared import schemas as s, topics as t
from shared.bus import BusError
from tests.helpers import wait_until
from tests.shared.samples import jpeg_640x480, sample, streamed_topics, suffix

ENVELOPE = {"seq"}


@pytest.fixture
def echo(spawn, make_bus, vehicle):
    """An echo service process: what we publish on `vehicle` comes back on `vehicle`-out."""
    out = f"{vehicle}out"
    proc = spawn(["tests.shared.echo_peer"], env={"TREPANG_ECHO_OUT_VEHICLE": out})
    watcher = make_bus("watcher")
    wait_until(lambda: watcher.alive("echo", timeout_s=0.3), 15, message="echo service health token")
    time.sleep(0.3)  # its subscriptions are declared before its token
    return proc, out


def _stats_of(bus, service):
    latest = {}
    bus.subscribe(t.STATS, lambda st: latest.__setitem__(st.service, st))
    return latest


def test_typed_round_trip_every_schema_across_processes(echo, make_bus):
    proc, out = echo
    sender = make_bus("sender")
    receiver = make_bus("receiver", vehicle=out)
    stats = _stats_of(make_bus("watcher2"), "echo")
    got: dict[str, list] = {}
    for topic in streamed_topics():
        if topic is t.STATS:
            continue
        if topic.kind == "image":
            receiver.subscribe(topic, lambda h, d, n=topic.name: got.setdefault(n, []).append((h, d)), *suffix(topic))
        else:
            receiver.subscribe(topic, lambda m, n=topic.name: got.setdefault(n, []).append(m), *suffix(topic))
    time.sleep(0.3)
    frame = jpeg_640x480()
    assert 40_000 < len(frame) < 200_000
    sent = {}
    for topic in streamed_topics():
        if topic is t.STATS:
            continue
        msg = sample(topic)
        sent[topic.name] = msg
        pub = sender.publisher(topic, *suffix(topic))
        if topic.kind == "image":
            pub.put_image(msg, frame)
            # Image publishers drop (never block) when the link is busy, like a
            # camera should; two 60 kB frames back to back can meet that.
            time.sleep(0.05)
        else:
            pub.put(msg)
    try:
        wait_until(lambda: len(got) == len(sent), 10)
    except AssertionError:
        raise AssertionError(f"not all topics came back: have {sorted(got)}; echo stats {stats.get('echo')}")
    for name, msg in sent.items():
        back = got[name][0]
        if isinstance(back, tuple):
            header, data = back
            assert data == frame, "image bytes changed on the way"
            back = header
        assert type(back) is type(msg)
        assert back.model_dump(exclude=ENVELOPE) == msg.model_dump(exclude=ENVELOPE), name


@pytest.mark.parametrize("bad,reason", [
    (b"\x00\xff garbage \x13\x37", "garbage bytes"),
    (json.dumps({"frame": 1, "pixels": [1, 2]}).encode(), "valid JSON of the wrong schema"),
    (json.dumps({"schema_version": 99, "surge": 0.1}).encode(), "a newer schema version"),
    (json.dumps({"surge": float("nan")}).replace("NaN", "NaN").encode(), "NaN"),
    (json.dumps({"surge": 3.0}).encode(), "out of range"),
    (b'{"surge": 0.1, "pad": "' + b"x" * (2 << 20) + b'"}', "oversized payload"),
])
def test_bad_input_is_dropped_counted_and_the_service_keeps_receiving(echo, make_bus, bad, reason):
    proc, out = echo
    sender = make_bus("sender")
    receiver = make_bus("receiver", vehicle=out)
    watcher = make_bus("watcher")
    stats = _stats_of(watcher, "echo")
    back = []
    receiver.subscribe(t.CMD_PILOT, back.append)
    time.sleep(0.3)
    key = sender.key(t.CMD_PILOT)
    for _ in range(3):
        sender.put_raw(key, bad, block=True)  # block: a busy link must not drop the bad ones we count
    sender.publish(t.CMD_PILOT, s.Command(surge=0.5))
    wait_until(lambda: back, 5, message="the good message after the bad ones")
    assert [m.surge for m in back] == [0.5], reason
    counted = wait_until(lambda: stats.get("echo") and stats["echo"].dropped.get(key, 0) >= 3, 5,
                         message=f"3 drops counted for {reason}")
    assert counted
    assert proc.poll() is None, "the service died on bad input"
    log = proc.log_path.read_text()
    assert log.count("dropped bad message on " + key) == 1, "drops are logged at most once a second per key"


def test_image_without_header_is_dropped(echo, make_bus):
    proc, out = echo
    sender, receiver, watcher = make_bus("sender"), make_bus("receiver", vehicle=out), make_bus("watcher")
    stats = _stats_of(watcher, "echo")
    frames = []
    receiver.subscribe(t.CAMERA_FORWARD, lambda h, d: frames.append(h))
    time.sleep(0.3)
    key = sender.key(t.CAMERA_FORWARD)
    sender.put_raw(key, jpeg_640x480())                          # no attachment
    sender.put_raw(key, jpeg_640x480(), attachment=b"not json")  # garbage header
    sender.publisher(t.CAMERA_FORWARD).put_image(s.ImageHeader(width=640, height=480), jpeg_640x480())
    wait_until(lambda: frames, 5)
    wait_until(lambda: stats.get("echo") and stats["echo"].dropped.get(key, 0) == 2, 5, message="2 drops")
    assert len(frames) == 1


def test_latest_value_reports_age_and_queue_policy(make_bus):
    a, b = make_bus("a"), make_bus("b")
    latest = b.latest(t.TELEMETRY)
    q_old = b.queue(t.CMD_PILOT, maxlen=2, policy="drop_oldest")
    assert latest.get() is None and latest.age_s() == float("inf")
    time.sleep(0.2)
    a.publish(t.TELEMETRY, s.Telemetry(depth_m=1.0))
    a.publish(t.TELEMETRY, s.Telemetry(depth_m=2.0))
    wait_until(lambda: latest.get() is not None and latest.get().depth_m == 2.0, 5)
    time.sleep(0.3)
    value, age = latest.get_with_age()
    assert value.depth_m == 2.0 and 0.25 < age < 2.0
    assert latest.fresh(0.1) is None and latest.fresh(5.0) is value
    for i in range(5):
        a.publish(t.CMD_PILOT, s.Command(surge=i / 10))
    wait_until(lambda: q_old.overflow == 3, 5, message="3 overflows")
    assert [m.surge for m in q_old.drain()] == [0.3, 0.4]
    assert [m.seq for m in [value]] == [1], "publisher assigns sequence numbers"


def test_request_reply_and_errors(make_bus):
    server, client = make_bus("gw"), make_bus("cp")

    def handler(req, blob):
        if req.action == "disarm":
            raise RuntimeError("vehicle busy")
        return s.VehicleReply(ok=True, result="ACCEPTED", message=f"{req.action} {len(blob or b'')}")

    server.serve(t.VEHICLE_REQUEST, handler)
    time.sleep(0.2)
    reply = client.request(t.VEHICLE_REQUEST, s.VehicleRequest(action="arm"), blob=b"1234")
    assert reply.ok and reply.message == "arm 4"
    with pytest.raises(BusError, match="vehicle busy"):
        client.request(t.VEHICLE_REQUEST, s.VehicleRequest(action="disarm"))
    with pytest.raises(BusError, match="no reply"):
        client.request(t.VEHICLE_REQUEST, s.VehicleRequest(action="arm"), "elsewhere", timeout_s=0.3)
    # A malformed request gets an error reply and is counted by the server.
    replies = list(client.session.get(client.key(t.VEHICLE_REQUEST), payload=b"{oops", timeout=2.0))
    assert replies and replies[0].err is not None
    assert server.dropped()[server.key(t.VEHICLE_REQUEST)] == 1


def test_a_slow_handler_on_workers_does_not_stall_the_session(make_bus):
    """A handler that waits (the detector's crop handler waits for its model) answers from the
    bus's worker threads: meanwhile the same session keeps receiving, and surplus requests are
    answered "busy" at once and counted."""
    import threading

    server, client = make_bus("detector"), make_bus("gaze")
    release = threading.Event()

    def slow(req, blob):
        release.wait(5.0)
        return s.VehicleReply(ok=True, result="ACCEPTED", message=req.action)

    server.serve(t.VEHICLE_REQUEST, slow, workers=1, max_waiting=1)
    heard = []
    server.subscribe(t.CMD_PILOT, lambda m: heard.append(time.monotonic()))
    time.sleep(0.3)
    replies: list = []

    def ask(action):
        try:
            replies.append(client.request(t.VEHICLE_REQUEST, s.VehicleRequest(action=action), timeout_s=6.0).message)
        except BusError as exc:
            replies.append(f"error: {exc}")

    askers = [threading.Thread(target=ask, args=(a,)) for a in ("arm", "disarm")]
    for th in askers:
        th.start()
        time.sleep(0.3)          # the first is with the worker, the second waits
    ask("arm")                   # a third: no room, "busy" at once
    assert replies and "busy" in replies[-1], replies
    sent = time.monotonic()
    client.publish(t.CMD_PILOT, s.Command(surge=0.1))
    wait_until(lambda: heard, 2, message="a message while the handler waits")
    assert heard[0] - sent < 1.0
    release.set()
    for th in askers:
        th.join(7)
    assert "busy" in replies[0] and sorted(replies[1:]) == ["arm", "disarm"], replies
    assert server.dropped()[server.key(t.VEHICLE_REQUEST)] == 1


def test_health_tokens_appear_and_vanish(make_bus):
    watcher = make_bus("watcher")
    seen = []
    watcher.watch_health(lambda alive, up: seen.append((alive.service, up)))
    worker = make_bus("worker")
    worker.declare_health()
    wait_until(lambda: [a.service for a in watcher.alive()] == ["worker"], 5)
    worker.close()
    wait_until(lambda: watcher.alive() == [], 5, message="token gone after close")
    wait_until(lambda: ("worker", False) in seen, 5)
    assert ("worker", True) in seen
