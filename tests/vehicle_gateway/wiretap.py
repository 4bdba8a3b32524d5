"""A MAVLink wire tap: a TCP relay between the gateway and a vehicle that timestamps
what crosses it, and can cut the cable or inject bytes. No bus imports.

    gateway --tcp--> WireTap(listen) --tcp--> vehicle (ArduSub SITL, `trepang sim`)

Used by the whole-stack tests and ``bench/loop.py`` to measure at the wire (when a
MANUAL_CONTROL left the gateway) with the real vehicle behind, and handy on a bench
with a real ROV to see exactly what Trepang sends::

    python -m tests.vehicle_gateway.wiretap --listen 5761 --mavlink tcp:127.0.0.1:5760
"""

from __future__ import annotations

import argparse
import os
import socket
import threading
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402


class WireTap:
    def __init__(self, upstream: tuple[str, int], listen_port: int = 0, keep: int = 200_000) -> None:
        self.upstream = upstream
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", listen_port))
        self.server.listen(4)
        self.port = self.server.getsockname()[1]
        self.url = f"tcp:127.0.0.1:{self.port}"
        self.keep = keep
        # (monotonic time, message) of everything the gateway sent / the vehicle sent
        self.to_vehicle: list[tuple[float, Any]] = []
        self.to_gateway: list[tuple[float, Any]] = []
        self.connections = 0
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._gateway_side: socket.socket | None = None
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._thread = threading.Thread(target=self._accept, name="wiretap", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ control
    def cut(self) -> None:
        """Cut the cable: close both sides, refuse new connections until :meth:`restore`."""
        self._cut.set()
        with self._lock:
            pairs, self._pairs = self._pairs, []
            self._gateway_side = None
        for a, b in pairs:
            for s in (a, b):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def restore(self) -> None:
        self._cut.clear()

    def inject_to_gateway(self, data: bytes) -> bool:
        with self._lock:
            side = self._gateway_side
            if side is None:
                return False
            try:
                side.sendall(data)
                return True
            except OSError:
                return False

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self.server.close()
        self._thread.join(timeout=1.0)

    def sent(self, kind: str, since: float = 0.0) -> list[tuple[float, Any]]:
        """Messages of one type the gateway sent, with the time they crossed the tap."""
        return [(t, m) for t, m in list(self.to_vehicle) if t >= since and m.get_type() == kind]

    def received(self, kind: str, since: float = 0.0) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in list(self.to_gateway) if t >= since and m.get_type() == kind]

    # ------------------------------------------------------------------ relay
    def _accept(self) -> None:
        self.server.settimeout(0.1)
        while not self._stop.is_set():
            try:
                gateway, _ = self.server.accept()
            except OSError:
                continue
            if self._cut.is_set():
                gateway.close()
                continue
            try:
                vehicle = socket.create_connection(self.upstream, timeout=1.0)
            except OSError:
                gateway.close()
                continue
            for s in (gateway, vehicle):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
            with self._lock:
                self._pairs.append((gateway, vehicle))
                self._gateway_side = gateway
            self.connections += 1
            threading.Thread(target=self._pump, args=(gateway, vehicle, self.to_vehicle, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(vehicle, gateway, self.to_gateway, True), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, record: list, to_gateway: bool) -> None:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                break
            if not data:
                break
            now = time.monotonic()
            try:
                if to_gateway:
                    with self._lock:  # never interleave with injected bytes mid-frame
                        dst.sendall(data)
                else:
                    dst.sendall(data)
            except OSError:
                break
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    record.append((now, msg))
            if len(record) > self.keep:
                del record[: len(record) - self.keep]
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="MAVLink wire tap: relay gateway <-> vehicle over TCP and print "
                                                 "what the gateway sends (MANUAL_CONTROL rate, commands)")
    parser.add_argument("--listen", type=int, default=5761, help="port on 127.0.0.1 the gateway connects to")
    parser.add_argument("--mavlink", default="tcp:127.0.0.1:5760", metavar="tcp:HOST:PORT",
                        help="the vehicle's MAVLink address (TCP only: the tap relays a TCP stream)")
    parser.add_argument("--interval", type=float, default=2.0, help="seconds between summaries")
    args = parser.parse_args(argv)
    kind, _, address = args.mavlink.partition(":")
    host, _, port = address.rpartition(":")
    if kind != "tcp" or not host or not port.isdigit():
        parser.error(f"--mavlink {args.mavlink}: the wire tap relays TCP only, give tcp:HOST:PORT")
    tap = WireTap((host, int(port)), args.listen)
    print(f"wire tap: gateway -> tcp:127.0.0.1:{tap.port} -> {args.mavlink}", flush=True)
    try:
        last = time.monotonic()
        while True:
            time.sleep(args.interval)
            now = time.monotonic()
            mc = tap.sent("MANUAL_CONTROL", last)
            rate = len(mc) / (now - last)
            latest = mc[-1][1] if mc else None
            print(f"MANUAL_CONTROL {rate:.1f} Hz" + (f", last x={latest.x} y={latest.y} z={latest.z} r={latest.r} "
                                                     f"buttons={latest.buttons}" if latest else ""), flush=True)
            last = now
    except KeyboardInterrupt:
        pass
    finally:
        tap.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
