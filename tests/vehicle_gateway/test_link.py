"""The MAVLink link over real TCP sockets: banner and garbage skipping, link state,
reconnection, COMMAND_ACK handling, GCS pass-through, MAVLink 2 on the wire.

The boot banner and the vehicle's refusals come from Trepang's simulator (set to refuse
arming as a failing pre-arm check does); the scripted peer only does what no vehicle does
on purpose: garbage bytes, silence, dropped connections, unanswered commands."""

from __future__ import annotations

import socket
import time

import pytest

from services.vehicle_gateway.ardusub import ManualControl
from services.vehicle_gateway.link import MavlinkLink, mavlink2
from shared.launcher import free_port
from tests.helpers import wait_until
from tests.vehicle_gateway.peer import MavPeer

PREARM = "Leak detected"


@pytest.fixture
def peer():
    p = MavPeer(heartbeat_hz=4.0)
    yield p
    p.close()


def make_link(url, **kwargs):
    kwargs.setdefault("lost_after_s", 1.0)
    kwargs.setdefault("reconnect_after_s", 1.5)
    link = MavlinkLink(url, **kwargs)
    link.start()
    return link


def test_the_simulators_boot_banner_is_skipped_and_its_refusals_come_back_clearly(spawn):
    """ArduSub SITL's first TCP client reads a plain-text banner before any MAVLink; a failing
    pre-arm check answers arming with "PreArm: ..." and MAV_RESULT_FAILED."""
    from services.simulator.ardusub_link import ARDUSUB_BOOT_BANNER

    port = free_port()
    link = make_link(f"tcp:127.0.0.1:{port}", lost_after_s=3.0)  # first, so it is the first client
    try:
        spawn(["services.simulator.service", "--no-bus", "--no-camera", "--mavlink", f"tcp:127.0.0.1:{port}",
               "--prearm-failure", PREARM, "--refuse-mode", "STABILIZE"], name="simulator")
        wait_until(lambda: link.state() == "up", 20, message="link up through the banner")
        assert link.stats["bad_bytes"] >= len(ARDUSUB_BOOT_BANNER) - 5
        assert link.target_system == 1
        outcome = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=3.0)
        assert not outcome.ok and outcome.result == "MAV_RESULT_FAILED"
        assert f"PreArm: {PREARM}" in outcome.message
        outcome = link.command_long(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, 0.0), timeout_s=3.0)   # STABILIZE
        assert not outcome.ok and outcome.result == "MAV_RESULT_FAILED"
        outcome = link.command_long(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, 2.0), timeout_s=3.0)   # ALT_HOLD
        assert outcome.ok and outcome.result == "MAV_RESULT_ACCEPTED"
        outcome = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 21196.0), timeout_s=3.0)
        assert outcome.ok, "force-arm skips the pre-arm checks"
        link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), timeout_s=3.0)
        assert link.state() == "up"
    finally:
        link.stop()


def test_garbage_is_skipped_and_counted(peer):
    seen = []
    link = make_link(peer.url, on_message=lambda msg, now: seen.append(msg.get_type()))
    try:
        wait_until(lambda: link.state() == "up", 5, message="link up")
        peer.send_raw(bytes(range(256)) * 4 + b"\xfd\x09garbage that starts like MAVLink 2")
        peer.send_raw(b"\xfe\x05\x00\x01\x01\x00")  # a truncated MAVLink 1 frame
        before = seen.count("HEARTBEAT")
        wait_until(lambda: seen.count("HEARTBEAT") >= before + 3, 5, message="heartbeats after garbage")
        assert link.stats["bad_bytes"] >= 256
        assert link.stats["bad_packets"] >= 2
        assert link.state() == "up"
        assert link.target_system == 1
    finally:
        link.stop()


def test_gcs_heartbeat_at_1hz_in_mavlink2_from_sysid_255(peer):
    link = make_link(peer.url)
    try:
        wait_until(lambda: len(peer.messages("HEARTBEAT")) >= 3, 5, message="three GCS heartbeats")
        beats = peer.messages("HEARTBEAT")
        gaps = [b[0] - a[0] for a, b in zip(beats, beats[1:])]
        assert all(0.8 <= g <= 1.3 for g in gaps), gaps
        msg = beats[-1][1]
        assert msg.get_srcSystem() == 255 and msg.type == mavlink2.MAV_TYPE_GCS
        assert msg.get_msgbuf()[0] == 0xFD  # a MAVLink 2 frame
    finally:
        link.stop()


def test_link_lost_after_silence_and_back(peer):
    states = []
    link = make_link(peer.url, on_state=lambda old, new: states.append((time.monotonic(), new)))
    try:
        wait_until(lambda: link.state() == "up", 5)
        peer.heartbeats.clear()
        stopped = time.monotonic()
        wait_until(lambda: any(s == "lost" for _, s in states), 3, message="link lost reported")
        lost_at = next(t for t, s in states if s == "lost")
        assert 0.9 <= lost_at - stopped <= 1.0 + 0.25 + 0.1  # lost_after_s + heartbeat period + margin
        peer.heartbeats.set()
        wait_until(lambda: len(states) == 3, 3, message="link back reported")
        assert [s for _, s in states] == ["up", "lost", "up"]
        assert link.monitor.lost_count == 1
    finally:
        link.stop()


def test_reconnects_after_the_peer_drops_the_tcp_connection(peer):
    link = make_link(peer.url)
    try:
        wait_until(lambda: link.state() == "up", 5)
        peer.accepting.clear()
        peer.drop_client()
        wait_until(lambda: link.state() == "lost", 3, message="lost after the cut")
        peer.accepting.set()
        wait_until(lambda: link.state() == "up", 6, message="up after reconnecting")
        assert link.stats["connects"] >= 2
    finally:
        link.stop()


def test_connection_refused_is_retried_not_fatal():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    link = make_link(f"tcp:127.0.0.1:{port}")
    try:
        wait_until(lambda: link.stats["connect_failures"] >= 2, 5, message="retries")
        assert link.state() == "never"
        peer = MavPeer(heartbeat_hz=4.0)
        try:
            link.connection = peer.url  # the vehicle appears at the address it was told
            wait_until(lambda: link.state() == "up", 6, message="up once the vehicle listens")
        finally:
            peer.close()
    finally:
        link.stop()


def test_command_ack_accepted_and_timeout(peer):
    # (refusals: the simulator's, in test_the_simulators_boot_banner_is_skipped_and_its_refusals_come_back_clearly)
    link = make_link(peer.url)
    try:
        wait_until(lambda: link.state() == "up", 5)
        outcome = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=2.0)
        assert outcome.ok and outcome.result == "MAV_RESULT_ACCEPTED"

        peer.ack_enabled = False
        started = time.monotonic()
        outcome = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=0.9, retries=3)
        assert not outcome.ok and outcome.result == "TIMEOUT"
        assert 0.85 <= time.monotonic() - started <= 1.5
        tries = [m for _, m in peer.messages("COMMAND_LONG")][-3:]
        assert [m.confirmation for m in tries] == [0, 1, 2]
    finally:
        link.stop()


def test_no_link_is_answered_at_once():
    link = MavlinkLink("tcp:127.0.0.1:9")  # never started, never up
    outcome = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
    assert outcome.result == "NO_LINK" and not outcome.ok


def test_manual_control_reaches_the_wire_addressed_to_the_vehicle(peer):
    link = make_link(peer.url)
    try:
        wait_until(lambda: link.state() == "up", 5)
        assert link.send_manual_control(ManualControl(250, -500, 750, 1000, 1 << 9))
        got = wait_until(lambda: peer.messages("MANUAL_CONTROL"), 3)
        msg = got[-1][1]
        assert (msg.target, msg.x, msg.y, msg.z, msg.r, msg.buttons) == (1, 250, -500, 750, 1000, 512)
        assert msg.get_srcSystem() == 255
    finally:
        link.stop()


def test_gcs_passthrough_forwards_both_ways_and_blocks_a_second_pilot(peer):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    gcs_port = gcs.getsockname()[1]
    blocked = []

    def decide(msg):
        blocked.append(msg.get_type())
        return False

    link = make_link(peer.url, passthrough=f"udpout:127.0.0.1:{gcs_port}", on_passthrough_control=decide)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    try:
        wait_until(lambda: link.state() == "up", 5)
        types, address = set(), None
        deadline = time.monotonic() + 5
        while "HEARTBEAT" not in types and time.monotonic() < deadline:
            try:
                data, address = gcs.recvfrom(65536)
            except socket.timeout:
                continue
            types |= {m.get_type() for m in parser.parse_buffer(data) or []}
        assert "HEARTBEAT" in types, "the vehicle's heartbeat reached the GCS"
        qgc = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
        gcs.sendto(bytes(mavlink2.MAVLink_param_request_list_message(1, 1).pack(qgc)), address)
        gcs.sendto(bytes(mavlink2.MAVLink_manual_control_message(1, 900, 0, 500, 0, 0).pack(qgc)), address)
        wait_until(lambda: peer.messages("PARAM_REQUEST_LIST"), 3, message="GCS request reaches the vehicle")
        wait_until(lambda: blocked == ["MANUAL_CONTROL"], 3, message="GCS control shown to the gateway")
        time.sleep(0.2)
        assert not [m for _, m in peer.messages("MANUAL_CONTROL") if m.get_srcSystem() == 254]
        assert link.stats["gcs_control_blocked"] == 1
    finally:
        link.stop()
        gcs.close()


def test_serial_device_link_over_a_pty():
    """A serial vehicle (/dev/ttyACM0 on a real ROV): a pseudo-terminal pair stands in for the cable."""
    import os
    import threading

    master, slave = os.openpty()
    device = os.ttyname(slave)
    vehicle = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()
    received = bytearray()

    def autopilot():
        while not stop.is_set():
            beat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      0, 19, mavlink2.MAV_STATE_STANDBY, 3)
            os.write(master, b"\x00noise\xff" + bytes(beat.pack(vehicle)))
            import select as _select
            while _select.select([master], [], [], 0)[0]:
                received.extend(os.read(master, 4096))
            stop.wait(0.25)

    thread = threading.Thread(target=autopilot, daemon=True)
    thread.start()
    link = make_link(device, baud=57600)
    try:
        wait_until(lambda: link.state() == "up", 5, message="serial link up")
        link.send_manual_control(ManualControl(100, 0, 500, 0))
        def manual_controls():
            parser = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            return [m for m in parser.parse_buffer(bytes(received)) or [] if m.get_type() == "MANUAL_CONTROL"]

        sent = wait_until(manual_controls, 3, message="MANUAL_CONTROL on the serial line")
        assert sent[0].x == 100 and sent[0].get_srcSystem() == 255
        assert link.stats["bad_bytes"] > 0
    finally:
        stop.set()
        thread.join(timeout=1)
        link.stop()
        os.close(master)
        os.close(slave)
