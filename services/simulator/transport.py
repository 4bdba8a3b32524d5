"""MAVLink transports like ArduSub SITL's: TCP server, UDP server, UDP client (non-blocking).

Endpoints (``--mavlink``, repeatable):

* ``tcp:HOST:PORT`` — listen for TCP clients (SITL's serial0 is ``tcp:127.0.0.1:5760``);
  any number of clients, each with its own MAVLink parser and sequence numbers.
* ``udp:HOST:PORT`` (or ``udpin:``) — listen on a UDP port; every address that sends us a
  datagram becomes a peer and receives the telemetry (peers silent for 30 s are dropped).
* ``udpout:HOST:PORT`` — send telemetry to that address (SITL's ``--out``) and accept
  what comes back on the same socket.

The first client on each TCP port receives ``banner`` (plain text, SITL's boot console
output) before any MAVLink, as on ArduSub SITL; later clients get MAVLink only.

No socket operation here ever blocks; :meth:`Transports.poll` waits in ``select`` for at
most the given timeout, so the simulation loop stays in control of time.
"""

from __future__ import annotations

import logging
import select
import socket
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger("trepang.simulator.transport")

DEFAULT_ENDPOINT = "tcp:127.0.0.1:5760"
MAX_OUT_BUFFER = 1 << 20
UDP_PEER_TIMEOUT_S = 30.0


class EndpointError(ValueError):
    pass


@dataclass(frozen=True)
class Endpoint:
    kind: str       # tcp | udp | udpout
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> "Endpoint":
        parts = text.strip().split(":")
        if len(parts) != 3:
            raise EndpointError(f"bad MAVLink endpoint {text!r}: use tcp:HOST:PORT, udp:HOST:PORT or udpout:HOST:PORT")
        kind, host, port_text = parts
        kind = {"tcpin": "tcp", "udpin": "udp", "tcp": "tcp", "udp": "udp", "udpout": "udpout"}.get(kind.lower())
        if kind is None:
            raise EndpointError(f"bad MAVLink endpoint {text!r}: the kind must be tcp, udp or udpout")
        try:
            port = int(port_text)
        except ValueError:
            raise EndpointError(f"bad MAVLink endpoint {text!r}: port {port_text!r} is not a number") from None
        if not 0 <= port <= 65535:
            raise EndpointError(f"bad MAVLink endpoint {text!r}: port out of range")
        return cls(kind, host or "127.0.0.1", port)

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


class _Sink:
    """File-like object pymavlink writes packed messages into."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(bytes(data))


class Connection:
    """One MAVLink peer: a parser for what it sends, an encoder (own sequence) for what we send."""

    def __init__(self, name: str, system_id: int, component_id: int) -> None:
        self.name = name
        self.sink = _Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.closed = False
        self.bytes_in = 0
        self.last_rx = time.monotonic()

    def parse(self, data: bytes) -> list:
        self.bytes_in += len(data)
        self.last_rx = time.monotonic()
        try:
            return self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some corrupt frames even when robust
            log.debug("parse error on %s: %s", self.name, exc)
            return [_ParseError(str(exc))]

    def send(self, msg) -> None:
        if self.closed:
            return
        self.mav.send(msg)
        self.flush()

    def flush(self) -> None:  # overridden
        self.sink.chunks.clear()

    def close(self) -> None:
        self.closed = True


class _ParseError:
    def __init__(self, reason: str) -> None:
        self.reason = reason

    def get_type(self) -> str:
        return "BAD_DATA"


class TcpConnection(Connection):
    def __init__(self, sock: socket.socket, name: str, system_id: int, component_id: int) -> None:
        super().__init__(name, system_id, component_id)
        self.sock = sock
        self.out = bytearray()

    def flush(self) -> None:
        if self.sink.chunks:
            self.out.extend(b"".join(self.sink.chunks))
            self.sink.chunks.clear()
        if not self.out or self.closed:
            return
        try:
            sent = self.sock.send(self.out)
            del self.out[:sent]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as exc:
            log.info("MAVLink client %s gone: %s", self.name, exc)
            self.close()
            return
        if len(self.out) > MAX_OUT_BUFFER:
            log.warning("MAVLink client %s is not reading; dropping it", self.name)
            self.close()

    def close(self) -> None:
        if not self.closed:
            super().close()
            try:
                self.sock.close()
            except OSError:
                pass


class UdpPeer(Connection):
    def __init__(self, sock: socket.socket, address: tuple[str, int], name: str,
                 system_id: int, component_id: int) -> None:
        super().__init__(name, system_id, component_id)
        self.sock = sock
        self.address = address

    def flush(self) -> None:
        chunks, self.sink.chunks = self.sink.chunks, []
        for chunk in chunks:
            try:
                self.sock.sendto(chunk, self.address)
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                log.debug("UDP send to %s failed: %s", self.address, exc)


class Transports:
    """All endpoints of one vehicle. ``poll(timeout)`` returns ``[(connection, message), ...]``."""

    def __init__(self, endpoints: list[Endpoint], system_id: int = 1, component_id: int = 1,
                 banner: bytes = b"") -> None:
        self.system_id, self.component_id = system_id, component_id
        self.banner = banner
        self._bannered: set[socket.socket] = set()   # TCP listeners whose first client had the banner
        self.endpoints = endpoints
        self.listeners: dict[socket.socket, Endpoint] = {}
        self.udp: dict[socket.socket, Endpoint] = {}
        self.tcp_clients: dict[socket.socket, TcpConnection] = {}
        self.udp_peers: dict[tuple[socket.socket, tuple[str, int]], UdpPeer] = {}
        self.bound: list[str] = []
        for ep in endpoints:
            self._open(ep)

    def _open(self, ep: Endpoint) -> None:
        if ep.kind == "tcp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((ep.host, ep.port))
            sock.listen(8)
            sock.setblocking(False)
            self.listeners[sock] = ep
            self.bound.append(f"tcp:{ep.host}:{sock.getsockname()[1]}")
        elif ep.kind == "udp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((ep.host, ep.port))
            sock.setblocking(False)
            self.udp[sock] = ep
            self.bound.append(f"udp:{ep.host}:{sock.getsockname()[1]}")
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1" if ep.host in ("127.0.0.1", "localhost") else "", 0))
            sock.setblocking(False)
            self.udp[sock] = ep
            address = (ep.host, ep.port)
            self.udp_peers[(sock, address)] = UdpPeer(sock, address, str(ep), self.system_id, self.component_id)
            self.bound.append(str(ep))

    def connections(self) -> list[Connection]:
        return [c for c in list(self.tcp_clients.values()) + list(self.udp_peers.values()) if not c.closed]

    def broadcast(self, msg) -> None:
        for conn in self.connections():
            conn.send(msg)

    def poll(self, timeout: float) -> list[tuple[Connection, object]]:
        readable = list(self.listeners) + list(self.udp) + list(self.tcp_clients)
        writable = [s for s, c in self.tcp_clients.items() if c.out]
        try:
            ready, can_write, _ = select.select(readable, writable, [], max(0.0, timeout))
        except (OSError, ValueError):
            self._reap()
            return []
        out: list[tuple[Connection, object]] = []
        for sock in can_write:
            conn = self.tcp_clients.get(sock)
            if conn:
                conn.flush()
        for sock in ready:
            if sock in self.listeners:
                self._accept(sock)
            elif sock in self.udp:
                self._read_udp(sock, out)
            elif sock in self.tcp_clients:
                conn = self.tcp_clients[sock]
                try:
                    data = sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    log.info("MAVLink client %s disconnected", conn.name)
                    conn.close()
                    continue
                out.extend((conn, m) for m in conn.parse(data))
        self._reap()
        return out

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                sock, address = listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            name = f"tcp:{address[0]}:{address[1]}"
            conn = TcpConnection(sock, name, self.system_id, self.component_id)
            if self.banner and listener not in self._bannered:
                # SITL buffers its boot console text until the port's first client connects
                self._bannered.add(listener)
                conn.out.extend(self.banner)
                conn.flush()
            self.tcp_clients[sock] = conn
            log.info("MAVLink client connected from %s", name)

    def _read_udp(self, sock: socket.socket, out: list) -> None:
        for _ in range(64):
            try:
                data, address = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            key = (sock, address)
            peer = self.udp_peers.get(key)
            if peer is None:
                ep = self.udp[sock]
                if ep.kind == "udpout":
                    # replies may come from the target address only; anything else is a stranger
                    if address != (ep.host, ep.port) and (sock, (ep.host, ep.port)) in self.udp_peers:
                        peer = self.udp_peers[(sock, (ep.host, ep.port))]
                if peer is None:
                    peer = UdpPeer(sock, address, f"udp:{address[0]}:{address[1]}", self.system_id, self.component_id)
                    self.udp_peers[key] = peer
                    log.info("MAVLink UDP peer %s", peer.name)
            out.extend((peer, m) for m in peer.parse(data))

    def _reap(self) -> None:
        for sock, conn in list(self.tcp_clients.items()):
            if conn.closed:
                del self.tcp_clients[sock]
        now = time.monotonic()
        for key, peer in list(self.udp_peers.items()):
            ep = self.udp.get(key[0])
            if ep is not None and ep.kind == "udp" and now - peer.last_rx > UDP_PEER_TIMEOUT_S:
                del self.udp_peers[key]

    def close(self) -> None:
        for conn in list(self.tcp_clients.values()):
            conn.close()
        for sock in list(self.listeners) + list(self.udp):
            try:
                sock.close()
            except OSError:
                pass
        self.listeners.clear()
        self.udp.clear()
        self.tcp_clients.clear()
        self.udp_peers.clear()
