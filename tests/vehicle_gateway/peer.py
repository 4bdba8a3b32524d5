"""A tiny MAVLink peer on a real TCP socket, for the link's unit tests only.

It is not a vehicle model: it sends what a test scripts (heartbeats, garbage bytes, a
second MANUAL_CONTROL source, COMMAND_ACKs or none) and records what the gateway sends,
with receive times — what no vehicle does on purpose. Everything a vehicle does (the boot
banner, CRITICAL after boot, altitude 0 until the origin, refusing arming or a mode) comes
from Trepang's simulator, which the gateway and whole-stack tests use.
"""

from __future__ import annotations

import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402


class _Writer:
    def __init__(self) -> None:
        self.buf = b""

    def write(self, data: bytes) -> None:
        self.buf += bytes(data)


class MavPeer:
    def __init__(self, system: int = 1, heartbeat_hz: float = 2.0) -> None:
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.port = self.server.getsockname()[1]
        self.url = f"tcp:127.0.0.1:{self.port}"
        self.system = system
        self.heartbeat_hz = heartbeat_hz
        self.ack_enabled = True
        self.heartbeats = threading.Event()
        self.heartbeats.set()
        self.armed = False
        self.custom_mode = 19
        self.received: list[tuple[float, object]] = []
        self.connections = 0
        self.accepting = threading.Event()
        self.accepting.set()
        self._client: socket.socket | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._encoder = mavlink2.MAVLink(_Writer(), srcSystem=system, srcComponent=1)
        self._threads = [threading.Thread(target=self._accept, daemon=True),
                         threading.Thread(target=self._beat, daemon=True)]
        for thread in self._threads:
            thread.start()

    # ------------------------------------------------------------------ sending
    def encode(self, msg, system: int | None = None, component: int = 1) -> bytes:
        encoder = self._encoder if system is None else mavlink2.MAVLink(_Writer(), srcSystem=system,
                                                                         srcComponent=component)
        return bytes(msg.pack(encoder))

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            client = self._client
            if client is None:
                return
            try:
                client.sendall(data)
            except OSError:
                pass

    def send(self, msg, system: int | None = None, component: int = 1) -> None:
        self.send_raw(self.encode(msg, system, component))

    def heartbeat_msg(self):
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                  base, self.custom_mode, mavlink2.MAV_STATE_ACTIVE, 3)

    def _beat(self) -> None:
        while not self._stop.wait(1.0 / self.heartbeat_hz):
            if self.heartbeats.is_set():
                self.send(self.heartbeat_msg())

    # ------------------------------------------------------------------ receiving
    def _accept(self) -> None:
        self.server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except OSError:
                continue
            if not self.accepting.is_set():  # a cut cable: the connection goes nowhere
                client.close()
                continue
            with self._lock:
                self._client = client
            self.connections += 1
            self._serve(client)

    def _serve(self, client: socket.socket) -> None:
        parser = mavlink2.MAVLink(_Writer())
        parser.robust_parsing = True
        client.settimeout(0.2)
        while not self._stop.is_set():
            try:
                data = client.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            now = time.monotonic()
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                self.received.append((now, msg))
                if msg.get_type() == "COMMAND_LONG" and self.ack_enabled:
                    self._answer(msg)
        with self._lock:
            if self._client is client:
                self._client = None
        try:
            client.close()
        except OSError:
            pass

    def _answer(self, msg) -> None:
        if msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
        elif msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
            self.custom_mode = int(msg.param2)
        self.send(self.heartbeat_msg())
        self.send(mavlink2.MAVLink_command_ack_message(msg.command, mavlink2.MAV_RESULT_ACCEPTED))

    def messages(self, kind: str) -> list[tuple[float, object]]:
        return [(t, m) for t, m in list(self.received) if m.get_type() == kind]

    def drop_client(self) -> None:
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            try:
                client.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            client.close()

    def close(self) -> None:
        self._stop.set()
        self.drop_client()
        self.server.close()
        for thread in self._threads:
            thread.join(timeout=1.0)
