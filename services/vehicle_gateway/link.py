"""The MAVLink link to the vehicle: connection, GCS heartbeat, link state, reconnection,
COMMAND_LONG with COMMAND_ACK, and an optional GCS pass-through. No bus imports.

Any pymavlink connection string works (``tcp:HOST:PORT``, ``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``/dev/ttyACM0`` with a baud rate). The link speaks
MAVLink 2 (ardupilotmega dialect) whatever the process environment says: the
MAVLink object of every connection is replaced by a v2 one.

Robustness choices:

* Bytes that are not MAVLink (the plain-text boot banner ArduSub may write to
  the first TCP client, line noise on a serial link) are skipped by pymavlink's
  robust parser and counted in ``stats['bad_bytes']``; they never stop the link.
* Link state (:class:`LinkMonitor`): ``never`` until the first vehicle
  heartbeat, ``up`` while heartbeats arrive, ``lost`` ``lost_after_s`` (3 s)
  after the last one, ``up`` again with the next.
* A TCP connection that ends (EOF, reset) or stays silent past
  ``reconnect_after_s`` is closed and reopened with a backoff (0.2 s doubling
  to 2 s); a serial device that errors is reopened the same way. UDP sockets
  stay open (they have no connection to lose).
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its default wire version
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from services.vehicle_gateway.ardusub import ManualControl  # noqa: E402

log = logging.getLogger("trepang.vehicle_gateway.link")

MAV_RESULT_NAMES = {key: entry.name for key, entry in mavlink2.enums["MAV_RESULT"].items()}
MAV_STATE_NAMES = {key: entry.name for key, entry in mavlink2.enums["MAV_STATE"].items()}


def result_name(result: int) -> str:
    return MAV_RESULT_NAMES.get(int(result), f"MAV_RESULT_{int(result)}")


class LinkMonitor:
    """Heartbeat-based link state: never -> up -> lost (after ``lost_after_s``) -> up."""

    def __init__(self, lost_after_s: float = 3.0) -> None:
        self.lost_after_s = lost_after_s
        self.last_heartbeat: float | None = None
        self.lost_count = 0
        self._reported = "never"

    def heartbeat(self, now: float) -> None:
        self.last_heartbeat = now

    def state(self, now: float) -> str:
        if self.last_heartbeat is None:
            return "never"
        return "up" if now - self.last_heartbeat <= self.lost_after_s else "lost"

    def transition(self, now: float) -> tuple[str, str] | None:
        """(old, new) when the state changed since the last call, else None."""
        current = self.state(now)
        if current == self._reported:
            return None
        old, self._reported = self._reported, current
        if current == "lost":
            self.lost_count += 1
        return old, current


@dataclass
class CommandOutcome:
    ok: bool
    result: str          # MAV_RESULT name, TIMEOUT or NO_LINK
    message: str = ""


@dataclass
class _AckWaiter:
    command: int
    event: threading.Event = field(default_factory=threading.Event)
    result: int | None = None
    progress: bool = False


def _is_vehicle_heartbeat(msg: Any) -> bool:
    return (msg.type != mavlink2.MAV_TYPE_GCS and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID)


class MavlinkLink:
    """One MAVLink connection to one vehicle, run by a reader and a heartbeat thread.

    ``on_message(msg, now)`` is called on the reader thread for every valid message
    from the vehicle link (keep it short). ``on_state(old, new)`` on link-state changes.
    """

    def __init__(self, connection: str, baud: int = 115200, source_system: int = 255,
                 source_component: int = 190, target_system: int = 0, heartbeat_hz: float = 1.0,
                 lost_after_s: float = 3.0, reconnect_after_s: float = 5.0,
                 on_message: Callable[[Any, float], None] | None = None,
                 on_state: Callable[[str, str], None] | None = None,
                 passthrough: str | None = None,
                 on_passthrough_control: Callable[[Any], bool] | None = None) -> None:
        self.connection = connection
        self.baud = baud
        self.source_system = source_system
        self.source_component = source_component
        self.configured_target = target_system
        self.target_system = target_system
        self.target_component = 1
        self.heartbeat_period = 1.0 / heartbeat_hz if heartbeat_hz > 0 else 0.0
        self.reconnect_after_s = reconnect_after_s
        self.monitor = LinkMonitor(lost_after_s)
        self.on_message = on_message
        self.on_state = on_state
        self.passthrough_url = passthrough
        # Returns True when a control message from the GCS may be forwarded.
        self.on_passthrough_control = on_passthrough_control
        self._conn: Any = None
        self._gcs: Any = None
        self._send_lock = threading.Lock()
        self._ack_lock = threading.Lock()
        self._waiters: list[_AckWaiter] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._opened_at = 0.0
        self._last_rx = 0.0
        self.statustext: deque[tuple[float, str]] = deque(maxlen=8)
        self.stats = {"bytes_in": 0, "messages_in": 0, "bad_bytes": 0, "bad_packets": 0, "connects": 0,
                      "connect_failures": 0, "sent": 0, "send_dropped": 0, "manual_control_sent": 0,
                      "gcs_to_vehicle": 0, "vehicle_to_gcs": 0, "gcs_control_blocked": 0}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for name, target in (("mavlink-reader", self._reader), ("mavlink-heartbeat", self._heartbeat)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        if self.passthrough_url:
            thread = threading.Thread(target=self._passthrough_reader, name="mavlink-gcs", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=1.0)
        self._close()
        if self._gcs is not None:
            try:
                self._gcs.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ state
    def state(self, now: float | None = None) -> str:
        return self.monitor.state(time.monotonic() if now is None else now)

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def _check_state(self, now: float) -> None:
        change = self.monitor.transition(now)
        if change is not None:
            log.warning("vehicle link %s -> %s", *change) if change[1] == "lost" else \
                log.info("vehicle link %s -> %s", *change)
            if self.on_state is not None:
                try:
                    self.on_state(*change)
                except Exception:
                    log.exception("link state callback raised")

    # ------------------------------------------------------------------ connection
    def _open(self) -> None:
        conn = mavutil.mavlink_connection(self.connection, baud=self.baud, source_system=self.source_system,
                                          source_component=self.source_component, dialect="ardupilotmega",
                                          autoreconnect=False, retries=0)
        # MAVLink 2 whatever pymavlink's global default is.
        mav = mavlink2.MAVLink(conn, srcSystem=self.source_system, srcComponent=self.source_component)
        mav.robust_parsing = True
        conn.mav = mav
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        self._conn = conn
        self._opened_at = self._last_rx = time.monotonic()
        self.stats["connects"] += 1
        log.info("MAVLink connection %s open", self.connection)

    def _close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass

    def _is_stream(self) -> bool:
        return self.connection.startswith("tcp:")

    def _read_once(self, conn: Any) -> bytes | None:
        """Bytes available now, b'' for none; None when the connection ended."""
        fd = conn.fd if getattr(conn, "fd", None) is not None else conn.port.fileno()
        readable, _, _ = select.select([fd], [], [], 0.05)
        if not readable:
            return b""
        if isinstance(conn, mavutil.mavtcp):
            try:
                data = conn.port.recv(65536)
            except (BlockingIOError, InterruptedError):
                return b""
            except OSError:
                return None
            return data if data else None
        data = conn.recv(65536)
        if isinstance(data, str):  # pymavlink's UDP returns "" when nothing is there
            data = data.encode()
        return bytes(data)

    def _reader(self) -> None:
        backoff = 0.2
        while not self._stop.is_set():
            now = time.monotonic()
            self._check_state(now)
            conn = self._conn
            if conn is None:
                try:
                    self._open()
                    backoff = 0.2
                except Exception as exc:  # refused, no such device: retry with backoff
                    self.stats["connect_failures"] += 1
                    failures = self.stats["connect_failures"]
                    if failures == 1:  # the vehicle may simply not be up yet
                        log.info("cannot open %s yet: %s (retrying)", self.connection, exc)
                    elif failures == 10 or failures % 100 == 0:
                        log.warning("still cannot open %s after %d attempts: %s", self.connection, failures, exc)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 2.0)
                continue
            try:
                data = self._read_once(conn)
            except Exception as exc:  # serial unplugged, socket error
                log.warning("MAVLink read failed on %s: %s; reopening", self.connection, exc)
                data = None
            if data is None:
                log.warning("MAVLink connection %s ended; reconnecting", self.connection)
                self._close()
                self._stop.wait(0.2)
                continue
            now = time.monotonic()
            if data:
                self._last_rx = now
                self.stats["bytes_in"] += len(data)
                self._parse(conn, data, now)
            elif (self._is_stream() and now - max(self._last_rx, self._opened_at) > self.reconnect_after_s):
                log.warning("no bytes from %s for %.1f s; reconnecting", self.connection, self.reconnect_after_s)
                self._close()

    def _parse(self, conn: Any, data: bytes, now: float) -> None:
        try:
            messages = conn.mav.parse_buffer(data) or []
        except Exception as exc:  # robust parsing should not raise; never let it kill the link
            self.stats["bad_packets"] += 1
            log.warning("MAVLink parse error: %s", exc)
            return
        for msg in messages:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.stats["bad_bytes"] += len(getattr(msg, "data", b"") or b"")
                self.stats["bad_packets"] += 1
                continue
            self.stats["messages_in"] += 1
            self._forward_to_gcs(msg)
            self._dispatch(msg, now)

    def _dispatch(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        src_system = msg.get_srcSystem()
        if kind == "HEARTBEAT" and _is_vehicle_heartbeat(msg):
            if self.target_system == 0:
                self.target_system = src_system
                self.target_component = msg.get_srcComponent()
                log.info("vehicle is system %d component %d", self.target_system, self.target_component)
            if src_system == self.target_system:
                self.monitor.heartbeat(now)
                self._check_state(now)
        elif kind == "COMMAND_ACK" and src_system == self.target_system:
            self._deliver_ack(msg)
        elif kind == "STATUSTEXT":
            self.statustext.append((now, str(msg.text).rstrip("\x00")))
        if self.on_message is not None:
            try:
                self.on_message(msg, now)
            except Exception:
                log.exception("message callback raised on %s", kind)

    # ------------------------------------------------------------------ sending
    def _send(self, build: Callable[[Any], Any]) -> bool:
        conn = self._conn
        if conn is None:
            self.stats["send_dropped"] += 1
            return False
        with self._send_lock:
            try:
                msg = build(conn.mav)
                conn.mav.send(msg)
            except Exception as exc:
                self.stats["send_dropped"] += 1
                log.debug("send failed: %s", exc)
                return False
        self.stats["sent"] += 1
        return True

    def _heartbeat(self) -> None:
        if self.heartbeat_period <= 0:
            return
        while not self._stop.is_set():
            self._send(lambda mav: mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                       0, 0, mavlink2.MAV_STATE_ACTIVE))
            self._stop.wait(self.heartbeat_period)

    def send_manual_control(self, mc: ManualControl) -> bool:
        if self.target_system == 0:
            return False
        ok = self._send(lambda mav: mav.manual_control_encode(self.target_system, mc.x, mc.y, mc.z, mc.r,
                                                             mc.buttons))
        if ok:
            self.stats["manual_control_sent"] += 1
        return ok

    def command_long(self, command: int, params: tuple[float, ...], timeout_s: float = 3.0,
                     retries: int = 3) -> CommandOutcome:
        """Send COMMAND_LONG and wait for its COMMAND_ACK, resending (``confirmation``
        incremented) when an attempt's share of ``timeout_s`` passes without one."""
        if self.state() != "up" or self.target_system == 0:
            return CommandOutcome(False, "NO_LINK", f"no vehicle heartbeat on {self.connection}")
        p = list(params) + [0.0] * (7 - len(params))
        attempts = max(1, retries)
        per_try = timeout_s / attempts
        waiter = _AckWaiter(command)
        with self._ack_lock:
            self._waiters.append(waiter)
        since = time.monotonic()
        try:
            for attempt in range(attempts):
                self._send(lambda mav: mav.command_long_encode(self.target_system, self.target_component, command,
                                                              attempt, *p))
                deadline = time.monotonic() + per_try
                while time.monotonic() < deadline:
                    if not waiter.event.wait(max(0.0, deadline - time.monotonic())):
                        break
                    if waiter.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                        waiter.event.clear()
                        deadline = time.monotonic() + per_try  # the vehicle is working on it
                        continue
                    ok = waiter.result == mavlink2.MAV_RESULT_ACCEPTED
                    return CommandOutcome(ok, result_name(waiter.result), "" if ok else self.recent_text(since))
        finally:
            with self._ack_lock:
                self._waiters.remove(waiter)
        return CommandOutcome(False, "TIMEOUT", f"no COMMAND_ACK for command {command} after {attempts} "
                                                f"attempt(s) in {timeout_s:.1f} s")

    def recent_text(self, since: float) -> str:
        """STATUSTEXT lines since ``since`` (why ArduSub refused: 'PreArm: ...')."""
        return "; ".join(text for stamp, text in list(self.statustext) if stamp >= since - 0.5)

    def _deliver_ack(self, msg: Any) -> None:
        with self._ack_lock:
            for waiter in self._waiters:
                if waiter.command == msg.command:
                    waiter.result = msg.result
                    waiter.event.set()

    def send_set_mode(self, custom_mode: int) -> bool:
        """Fire-and-forget SET_MODE (for vehicles that do not ack MAV_CMD_DO_SET_MODE)."""
        return self._send(lambda mav: mav.set_mode_encode(self.target_system,
                                                         mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode))

    # ------------------------------------------------------------------ GCS pass-through
    def _forward_to_gcs(self, msg: Any) -> None:
        gcs = self._gcs
        if gcs is None:
            return
        try:
            gcs.write(msg.get_msgbuf())
            self.stats["vehicle_to_gcs"] += 1
        except Exception:
            pass

    def _passthrough_reader(self) -> None:
        """Forward QGroundControl / MAVProxy traffic to the vehicle and back.

        The GCS's control messages (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE) are
        shown to ``on_passthrough_control``, which decides whether they may pass:
        two pilots on one vehicle is a hazard the operator must know about.
        """
        backoff = 0.5
        while not self._stop.is_set():
            if self._gcs is None:
                try:
                    gcs = mavutil.mavlink_connection(self.passthrough_url, source_system=self.source_system,
                                                     source_component=self.source_component,
                                                     dialect="ardupilotmega", retries=0)
                    gcs.mav = mavlink2.MAVLink(gcs, srcSystem=self.source_system, srcComponent=self.source_component)
                    gcs.mav.robust_parsing = True
                    self._gcs = gcs
                    log.info("GCS pass-through on %s", self.passthrough_url)
                except Exception as exc:
                    log.warning("cannot open GCS pass-through %s: %s", self.passthrough_url, exc)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 5.0)
                    continue
            gcs = self._gcs
            try:
                data = self._read_once(gcs)
            except Exception:
                data = None
            if data is None:
                self._gcs = None
                try:
                    gcs.close()
                except Exception:
                    pass
                continue
            if not data:
                continue
            for msg in gcs.mav.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                if msg.get_type() in ("MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE"):
                    allowed = self.on_passthrough_control(msg) if self.on_passthrough_control else True
                    if not allowed:
                        self.stats["gcs_control_blocked"] += 1
                        continue
                conn = self._conn
                if conn is None:
                    continue
                with self._send_lock:
                    try:
                        conn.write(msg.get_msgbuf())
                        self.stats["gcs_to_vehicle"] += 1
                    except Exception:
                        pass
