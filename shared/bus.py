"""The wire: the only module in Trepang that calls Zenoh.

What it gives a service:

* :func:`open_bus` — a Zenoh session from :class:`~shared.settings.BusSettings`
  (client or peer mode, explicit endpoints, multicast scouting off unless asked),
  closed on exit in every case (a Zenoh session left open hangs interpreter exit).
* Typed publish and subscribe: a pydantic model in, a pydantic model out.
  Images travel as the encoded bytes (JPEG) in the payload with the
  :class:`~shared.schemas.ImageHeader` JSON as the attachment: no base64.
* Explicit input policies (dora-rs style): a plain callback, a
  :class:`LatestValue` reader that reports the age of its value (what control
  loops use for staleness), or a bounded :class:`InputQueue` with a declared
  drop policy. :meth:`Bus.input` builds the one its ServiceSpec declares.
* The declared dataflow holds: a service's bus (one opened with the name of an
  installed service) checks every publisher, subscription, queryable and request
  against its :class:`~shared.registry.ServiceSpec`. An undeclared one is logged
  as an error once and counted (:meth:`Bus.undeclared`); with
  ``TREPANG_DATAFLOW_STRICT=1`` it raises :class:`UndeclaredTopic` instead.
* The router: :class:`RouterSession`, a Zenoh session in router mode; with
  :class:`RouterSecurity` it authenticates every session (user and password), applies
  an access-control list (:mod:`shared.acl`) and listens on TLS. A client's
  credentials and the CA it trusts come from :class:`~shared.settings.BusSettings`.
* Request/reply on ``query`` topics (arming, crop detection).
* Health: one liveliness token per service instance, and :meth:`Bus.alive`.

A message that fails to decode or validate — garbage bytes, the wrong schema, a
newer schema version, an oversized payload — is dropped, counted per key
expression (:meth:`Bus.dropped`) and logged at most once a second per key. It
never raises into the service.
"""

from __future__ import annotations

import atexit
import collections
import json
import logging
import os
import threading
import time
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generic, Iterable, Literal, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from shared import registry
from shared import topics as t
from shared.schemas import ImageHeader, Message, now_ns
from shared.settings import BusSettings

log = logging.getLogger("trepang.bus")

M = TypeVar("M", bound=BaseModel)

_OPEN_BUSES: "weakref.WeakSet[Bus]" = weakref.WeakSet()


class BusError(RuntimeError):
    """A bus operation that could not be done (no reply, refused, session closed)."""


class UndeclaredTopic(BusError):
    """A service used a topic its ServiceSpec does not declare (strict mode, or :meth:`Bus.input`)."""


STRICT_ENV = "TREPANG_DATAFLOW_STRICT"
_LOOK_UP = object()  # Bus(dataflow=...) default: find the spec by the service's name


def zenoh_config(settings: BusSettings, keep_dialling: bool = False) -> zenoh.Config:
    """The Zenoh configuration for these settings. Multicast scouting is off unless
    explicitly enabled; endpoints are exactly the ones given.

    ``keep_dialling``: open at once even when no router answers and keep dialling the
    ``connect`` endpoints in the background. A Zenoh client cannot do that (its open
    fails, or blocks for ever with no timeout), so the session is a peer that listens
    nowhere: it reaches the bus through the router only, once one answers."""
    mode = "peer" if keep_dialling else settings.mode
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("listen/endpoints", json.dumps([] if keep_dialling else list(settings.listen)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.multicast_scouting)))
    if keep_dialling:
        config.insert_json5("connect/timeout_ms", "-1")
        config.insert_json5("connect/exit_on_failure", "false")
    else:
        # A client whose router is not there fails fast; the launcher restarts it.
        config.insert_json5("connect/timeout_ms", json.dumps(int(settings.connect_timeout_s * 1000)))
        config.insert_json5("connect/exit_on_failure", "true")
    if mode == "peer":
        # Peers learn of each other through the router's gossip, never by multicast.
        config.insert_json5("scouting/gossip/enabled", "true")
    if settings.user is not None:
        _insert_credentials(config, settings.user, settings.password())
    if settings.tls_ca is not None:
        _insert_tls(config, ca=settings.tls_ca)
    return config


def _insert_credentials(config: zenoh.Config, user: str, password: str | None) -> None:
    """The user name and password this session presents to the router it connects to."""
    config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))


def _insert_tls(config: zenoh.Config, ca: Path | None = None, cert: Path | None = None,
                key: Path | None = None) -> None:
    """TLS: the CA that verifies the other side's certificate, and this side's own (a listener)."""
    for name, path in (("root_ca_certificate", ca), ("listen_certificate", cert), ("listen_private_key", key)):
        if path is not None:
            config.insert_json5(f"transport/link/tls/{name}", json.dumps(str(path)))


@dataclass(frozen=True)
class RouterSecurity:
    """What locks a router down (``trepang router --acl/--users/--tls-*``); empty: an open bus.

    ``acl`` is the ``access_control`` object as JSON5 text (:mod:`shared.acl`);
    ``users_file`` the ``user:password`` dictionary every session must match; ``user`` and
    ``password`` what this router presents to the routers it connects to; ``tls_cert`` and
    ``tls_key`` its certificate on ``tls/`` listeners, ``tls_ca`` the CA that verifies the
    routers it connects to over ``tls/``."""

    acl: str | None = None
    users_file: Path | None = None
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_ca: Path | None = None


def router_config(listen: Iterable[str], connect: Iterable[str] = (),
                  security: RouterSecurity | None = None) -> zenoh.Config:
    """Configuration of a Zenoh session in router mode (Trepang's own zenohd)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    security = security or RouterSecurity()
    if security.users_file is not None:
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(security.users_file)))
    if security.user is not None:
        _insert_credentials(config, security.user, security.password)
    _insert_tls(config, security.tls_ca, security.tls_cert, security.tls_key)
    if security.acl is not None:
        config.insert_json5("access_control", security.acl)
    return config


def enable_zenoh_log(directives: str) -> None:
    """Zenoh's own log to stderr, by ``RUST_LOG``-style directives (the router's
    ``--log-denials``: its access-control decisions). Off unless called: Zenoh's debug
    log prints the whole configuration, credentials included."""
    zenoh.init_log_from_env_or(directives)


class RouterSession:
    """A Zenoh session in router mode (what ``trepang router`` runs); :meth:`close` ends it."""

    def __init__(self, listen: Iterable[str], connect: Iterable[str] = (),
                 security: RouterSecurity | None = None) -> None:
        try:
            self._session = zenoh.open(router_config(listen, connect, security))
        except Exception as exc:
            raise BusError(f"cannot start the Zenoh router on {', '.join(listen)}: {exc}") from exc
        self.id = str(self._session.zid())

    def linked_routers(self) -> int:
        """How many other routers this one is linked to now."""
        return len(list(self._session.info.routers_zid()))

    def close(self) -> None:
        self._session.close()


class _DropCounter:
    """Per-key counts of dropped messages, with a once-a-second log per key."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = collections.defaultdict(int)
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = collections.defaultdict(int)

    def drop(self, key: str, reason: str) -> None:
        with self._lock:
            self.counts[key] += 1
            now = time.monotonic()
            if now - self._last_log.get(key, -1e9) < 1.0:
                self._suppressed[key] += 1
                return
            self._last_log[key] = now
            suppressed = self._suppressed.pop(key, 0)
            total = self.counts[key]
        more = f" ({suppressed} more since last report)" if suppressed else ""
        log.warning("dropped bad message on %s: %s%s; %d dropped on this key so far", key, reason[:300], more, total)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


def _short_reason(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = ".".join(str(p) for p in first.get("loc", ())) or "<root>"
        if loc == "schema_version" and first.get("type") == "less_than_equal":
            return (f"{exc.title}: schema_version {first.get('input')} is newer than the "
                    f"v{first.get('ctx', {}).get('le')} this service knows; upgrade it")
        return f"{exc.title}: {loc}: {first.get('msg', str(exc))} ({len(errors)} error(s))"
    return f"{type(exc).__name__}: {exc}"


class Publisher(Generic[M]):
    """Typed publisher for one key. Assigns ``seq`` and fills ``stamp_ns`` if unset."""

    def __init__(self, bus: "Bus", topic: t.Topic, key: str, zpub: Any) -> None:
        self._bus, self.topic, self.key, self._zpub = bus, topic, key, zpub
        self._seq = 0
        self._lock = threading.Lock()

    def _stamp(self, msg: BaseModel) -> None:
        if isinstance(msg, Message):
            with self._lock:
                msg.seq = self._seq
                self._seq += 1
            if msg.stamp_ns == 0:
                msg.stamp_ns = now_ns()

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.topic.model):
            raise TypeError(f"{self.key} carries {self.topic.model.__name__}, not {type(msg).__name__}")
        if self.topic.kind == "image":
            raise TypeError(f"{self.key} is an image topic: use put_image(header, jpeg_bytes)")
        self._stamp(msg)
        self._zpub.put(msg.__pydantic_serializer__.to_json(msg))

    def put_image(self, header: ImageHeader, data: bytes) -> None:
        if self.topic.kind != "image":
            raise TypeError(f"{self.key} is not an image topic")
        self._stamp(header)
        self._zpub.put(data, attachment=header.__pydantic_serializer__.to_json(header))

    def undeclare(self) -> None:
        try:
            self._zpub.undeclare()
        except Exception:  # session already closed
            pass


class LatestValue(Generic[M]):
    """Holds the newest message of a topic; older ones are simply replaced.

    ``age_s()`` is the time since it was received on this host's monotonic clock
    (what a staleness failsafe needs: a silent source ages even if its stamps
    lie); ``stamp_age_s(now_ns)`` is the age by message stamps, for runs on the
    simulator's clock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: M | None = None
        self._blob: bytes | None = None
        self._received = 0.0
        self.count = 0
        self.timeout_s: float | None = None   # the declared input's timeout (Bus.input)

    def _set(self, value: M, blob: bytes | None = None) -> None:
        with self._lock:
            self._value, self._blob, self._received = value, blob, time.monotonic()
            self.count += 1

    def get(self) -> M | None:
        with self._lock:
            return self._value

    def get_with_age(self) -> tuple[M | None, float]:
        with self._lock:
            return self._value, (time.monotonic() - self._received) if self._value is not None else float("inf")

    def age_s(self) -> float:
        with self._lock:
            return (time.monotonic() - self._received) if self._value is not None else float("inf")

    def stamp_age_s(self, now_stamp_ns: int) -> float:
        with self._lock:
            if self._value is None or not isinstance(self._value, Message):
                return float("inf")
            return (now_stamp_ns - self._value.stamp_ns) / 1e9

    def fresh(self, timeout_s: float | None = None) -> M | None:
        """The value if it is younger than ``timeout_s`` (default: the declared
        input's timeout), else None."""
        if timeout_s is None:
            timeout_s = self.timeout_s
            if timeout_s is None:
                raise ValueError("fresh() needs a timeout: this input declares none")
        value, age = self.get_with_age()
        return value if age <= timeout_s else None

    def clear(self) -> None:
        with self._lock:
            self._value, self._blob = None, None


class InputQueue(Generic[M]):
    """A bounded queue of received messages with an explicit drop policy.

    ``drop_oldest`` keeps the newest ``maxlen`` (right for streams where recent
    data matters); ``drop_newest`` keeps what is already queued (right for
    event logs processed in order). Drops by policy are counted in ``overflow``.
    """

    def __init__(self, maxlen: int, policy: Literal["drop_oldest", "drop_newest"] = "drop_oldest") -> None:
        if maxlen < 1:
            raise ValueError("maxlen must be at least 1")
        self.maxlen, self.policy = maxlen, policy
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.overflow = 0

    def _push(self, item: Any) -> None:
        with self._cond:
            if len(self._items) >= self.maxlen:
                self.overflow += 1
                if self.policy == "drop_newest":
                    return
                self._items.popleft()
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float | None = None) -> Any | None:
        """The next item, or None after ``timeout`` seconds."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def drain(self) -> list[Any]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class _Fanout(list):
    """The local callbacks of one subscribed key."""

    def __call__(self, *args: Any) -> None:
        for callback in list(self):
            try:
                callback(*args)
            except Exception:  # one reader's bug must not starve the others
                log.exception("subscriber callback raised")


@dataclass
class RawSample:
    key: str
    payload: bytes
    attachment: bytes | None
    received_ns: int


@dataclass
class Alive:
    service: str
    instance: str
    key: str


class Bus:
    """One Zenoh session of one service instance on one vehicle."""

    def __init__(self, session: zenoh.Session, settings: BusSettings, vehicle: str,
                 service: str = "client", instance: str | None = None, dataflow: Any = _LOOK_UP,
                 strict: bool | None = None) -> None:
        self.session = session
        self.settings = settings
        self.vehicle = t.check_chunk(vehicle, "vehicle id")
        self.service = t.check_chunk(service, "service name")
        self.instance = t.check_chunk(instance or f"{service}-{uuid.uuid4().hex[:8]}", "instance id")
        self._drops = _DropCounter()
        self._declared: list[Any] = []
        self._publishers: dict[str, Publisher] = {}
        self._fanouts: dict[str, _Fanout] = {}
        self._health_token: Any = None
        self._closed = False
        self._lock = threading.Lock()
        # The declaration this bus is held to: the installed service of this name, if any
        # (tools, tests and the demo open buses under other names and are not held).
        self._dataflow = registry.spec_for(self.service) if dataflow is _LOOK_UP else dataflow
        self._strict = os.environ.get(STRICT_ENV, "") not in ("", "0") if strict is None else strict
        self._undeclared: dict[str, int] = collections.defaultdict(int)
        _OPEN_BUSES.add(self)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
        self._declared.clear()
        try:
            self.session.close()
        except Exception:
            pass
        _OPEN_BUSES.discard(self)

    @property
    def closed(self) -> bool:
        return self._closed

    def routers(self) -> int:
        """How many Zenoh routers this session is connected to now."""
        return len(list(self.session.info.routers_zid()))

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ keys and stats
    def key(self, topic: t.Topic, *suffix: str) -> str:
        return topic.key(self.vehicle, *suffix)

    def dropped(self) -> dict[str, int]:
        """Bad messages dropped so far, per key expression."""
        return self._drops.snapshot()

    def count_drop(self, key: str, reason: str) -> None:
        """Count a message a service itself found unusable after decoding (NaN
        boxes, absurd values): the same counters and rate-limited log."""
        self._drops.drop(key, reason)

    # ------------------------------------------------------------------ the declared dataflow
    @property
    def dataflow(self) -> "registry.ServiceSpec | None":
        """The ServiceSpec this bus is held to, or None (not a service's bus)."""
        return self._dataflow

    def undeclared(self) -> dict[str, int]:
        """Uses the ServiceSpec does not declare, e.g. ``{"publish sim/contact": 1}``."""
        with self._lock:
            return dict(self._undeclared)

    def _hold_to_declaration(self, use: str, topic: str) -> None:
        """Check one use (publish, subscribe, serve, call) of ``topic`` (or the health of the
        service ``topic`` names) against the spec."""
        spec = self._dataflow
        if spec is None:
            return
        declared, field_name = {
            "publish": (spec.publishes(topic), "outputs"),
            "subscribe": (spec.input(topic) is not None, "inputs"),
            "serve": (topic in spec.serves, "serves"),
            "call": (topic in spec.calls, "calls"),
            "watch the health of": (spec.watches_health_of(topic), "watches"),
        }[use]
        if declared:
            return
        what = f"{use} {topic}"
        message = (f"{spec.name} uses {topic!r} ({use}) but its ServiceSpec (services/{spec.name}/__init__.py) "
                   f"does not declare it in {field_name}")
        if self._strict:
            raise UndeclaredTopic(message)
        with self._lock:
            self._undeclared[what] += 1
            first = self._undeclared[what] == 1
        if first:
            log.error("%s; `trepang graph --check` lists every such use", message)

    # ------------------------------------------------------------------ publish
    def publisher(self, topic: t.Topic, *suffix: str, express: bool | None = None) -> Publisher:
        key = self.key(topic, *suffix)
        if key in self._publishers:
            return self._publishers[key]
        self._hold_to_declaration("publish", topic.name)
        interactive = topic.area in ("cmd", "control", "vehicle")
        zpub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP if topic.kind == "image" else zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH if interactive else zenoh.Priority.DATA,
            express=interactive if express is None else express,
        )
        pub = Publisher(self, topic, key, zpub)
        self._declared.append(zpub)
        self._publishers[key] = pub
        return pub

    def publish(self, topic: t.Topic, msg: BaseModel, *suffix: str) -> None:
        self.publisher(topic, *suffix).put(msg)

    def put_raw(self, key: str, payload: bytes, attachment: bytes | None = None, block: bool = False) -> None:
        """Publish bytes exactly as given (replay). Bypasses schemas on purpose.
        ``block=True`` waits for room on a congested link instead of dropping (replay wants every message)."""
        if block:
            self.session.put(key, payload, attachment=attachment, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self.session.put(key, payload, attachment=attachment)

    # ------------------------------------------------------------------ subscribe
    def _decoder(self, topic: t.Topic, deliver: Callable[..., None]) -> Callable[[Any], None]:
        model = topic.model
        limit = topic.max_payload_bytes
        drops = self._drops

        validate = model.model_validate_json
        is_image = topic.kind == "image"

        def on_sample(sample: Any) -> None:
            # The hot path: no key string, no formatting unless the message is bad.
            try:
                payload = sample.payload.to_bytes()
                if len(payload) > limit:
                    drops.drop(str(sample.key_expr),
                               f"payload of {len(payload)} bytes exceeds the {limit}-byte limit of {topic.name}")
                    return
                if is_image:
                    attachment = sample.attachment
                    if attachment is None:
                        drops.drop(str(sample.key_expr), "image without its header attachment")
                        return
                    message = validate(attachment.to_bytes())
                else:
                    message = validate(payload)
            except (ValidationError, ValueError, UnicodeDecodeError) as exc:
                drops.drop(str(sample.key_expr), _short_reason(exc))
                return
            # deliver is a _Fanout: it shields the Zenoh thread from callback errors.
            if is_image:
                deliver(message, payload)
            else:
                deliver(message)

        return on_sample

    def subscribe(self, topic: t.Topic, callback: Callable[..., None], *suffix: str,
                  vehicle: str | None = None) -> Any:
        """Call ``callback(msg)`` (``callback(header, data)`` for images) for each valid
        message. It runs on a Zenoh thread: keep it short, or use :meth:`latest`
        or :meth:`queue`. ``suffix`` may be ``"**"`` for per-service topics."""
        self._hold_to_declaration("subscribe", topic.name)
        if suffix:
            key = f"{topic.key(vehicle or self.vehicle)}/{'/'.join(suffix)}"
        elif topic.per_service:
            key = topic.pattern(vehicle or self.vehicle)
        else:
            key = topic.key(vehicle or self.vehicle)
        # One Zenoh subscriber per key, fanned out to every local callback: a message
        # is decoded, validated (and, if bad, counted) once however many readers it has.
        with self._lock:
            fanout = self._fanouts.get(key)
            if fanout is not None:
                fanout.append(callback)
                return fanout
            fanout = self._fanouts[key] = _Fanout([callback])

        sub = self.session.declare_subscriber(key, self._decoder(topic, fanout))
        self._declared.append(sub)
        return fanout

    def latest(self, topic: t.Topic, *suffix: str) -> LatestValue:
        """A latest-value reader: the newest message wins, older ones are dropped."""
        reader: LatestValue = LatestValue()
        if topic.kind == "image":
            self.subscribe(topic, lambda header, data: reader._set(header, data), *suffix)
        else:
            self.subscribe(topic, reader._set, *suffix)
        return reader

    def queue(self, topic: t.Topic, maxlen: int = 100,
              policy: Literal["drop_oldest", "drop_newest"] = "drop_oldest", *suffix: str) -> InputQueue:
        """A bounded queue with an explicit drop policy; images arrive as (header, data)."""
        q: InputQueue = InputQueue(maxlen, policy)
        if topic.kind == "image":
            self.subscribe(topic, lambda header, data: q._push((header, data)), *suffix)
        else:
            self.subscribe(topic, q._push, *suffix)
        return q

    def input(self, topic: t.Topic, callback: Callable[..., None] | None = None) -> Any:
        """The reader this service's ServiceSpec declares for ``topic``: a
        :class:`LatestValue` (``latest``; ``fresh()`` defaults to the declared timeout),
        an :class:`InputQueue` (``drop_oldest`` / ``drop_newest``, the declared length),
        or ``callback`` subscribed (``callback``). :class:`UndeclaredTopic` if the topic
        is not a declared input: there is no policy to follow."""
        spec = self._dataflow
        declared = spec.input(topic.name) if spec is not None else None
        if declared is None:
            owner = f"the {spec.name} ServiceSpec" if spec is not None else f"no ServiceSpec (bus {self.service!r})"
            raise UndeclaredTopic(f"{topic.name!r} is not an input declared by {owner}")
        if declared.policy == "callback":
            if callback is None:
                raise TypeError(f"input {topic.name!r} is declared 'callback': pass the callback")
            return self.subscribe(topic, callback)
        if callback is not None:
            raise TypeError(f"input {topic.name!r} is declared {declared.policy!r}, not 'callback'")
        if declared.policy == "latest":
            reader = self.latest(topic)
            reader.timeout_s = declared.timeout_s
            return reader
        return self.queue(topic, declared.queue, declared.policy)

    def subscribe_raw(self, key_expr: str, callback: Callable[[RawSample], None]) -> Any:
        """Bytes as they are on the wire (recorder). No validation, no counting."""
        self._hold_to_declaration("subscribe", registry.EVERY_TOPIC)

        def on_sample(sample: Any) -> None:
            try:
                attachment = sample.attachment
                callback(RawSample(str(sample.key_expr), sample.payload.to_bytes(),
                                   attachment.to_bytes() if attachment is not None else None, time.time_ns()))
            except Exception:
                log.exception("raw callback for %s raised", key_expr)

        sub = self.session.declare_subscriber(key_expr, on_sample)
        self._declared.append(sub)
        return sub

    # ------------------------------------------------------------------ request / reply
    def serve(self, topic: t.Topic, handler: Callable[[Any, bytes | None], BaseModel], *suffix: str,
              workers: int = 0, max_waiting: int = 16) -> Any:
        """Answer requests on a query topic: ``handler(request, blob) -> reply``.
        ``blob`` is the binary attachment (a JPEG crop), or None. A bad request is
        answered with an error reply and counted; a handler exception is answered
        with its message.

        ``workers=0`` runs the handler on Zenoh's callback thread: right for handlers that
        return at once (arming, mode changes). A handler that waits — for a model, a
        device — must not: while it holds that thread nothing else arrives on the link
        (frames, health, other replies). ``workers=N`` answers from N threads of this
        bus, the query kept open until the reply; at most ``max_waiting`` requests wait
        for a worker, more are answered "busy" at once and counted."""
        if topic.kind != "query" or topic.reply_model is None:
            raise TypeError(f"{topic.name} is not a query topic")
        self._hold_to_declaration("serve", topic.name)
        key = self.key(topic, *suffix)
        drops = self._drops

        def answer(query: Any, request: Any, blob: bytes | None) -> None:
            try:
                reply = handler(request, blob)
                if isinstance(reply, Message) and reply.stamp_ns == 0:
                    reply.stamp_ns = now_ns()
                query.reply(key, reply.__pydantic_serializer__.to_json(reply))
            except Exception as exc:
                if not self._closed:
                    log.exception("handler for %s raised", key)
                    try:
                        query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
                    except Exception:
                        pass

        jobs: "collections.deque[tuple[Any, Any, bytes | None]]" = collections.deque()
        ready = threading.Condition()

        def work() -> None:
            while True:
                with ready:
                    while not jobs and not self._closed:
                        ready.wait(0.5)
                    if self._closed:
                        return
                    query, request, blob = jobs.popleft()
                try:
                    answer(query, request, blob)
                finally:
                    query.drop()      # the final reply: the requester stops waiting

        def on_query(query: Any) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                if len(payload) > topic.max_payload_bytes:
                    raise ValueError(f"request of {len(payload)} bytes exceeds {topic.max_payload_bytes}")
                request = topic.model.model_validate_json(payload)
                blob = query.attachment.to_bytes() if query.attachment is not None else None
            except (ValidationError, ValueError) as exc:
                reason = _short_reason(exc)
                drops.drop(key, reason)
                query.reply_err(json.dumps({"error": reason}))
                return
            if not workers:
                answer(query, request, blob)
                return
            with ready:
                if len(jobs) >= max_waiting:
                    drops.drop(key, f"busy: {max_waiting} requests already waiting")
                    query.reply_err(json.dumps({"error": f"busy: {max_waiting} requests already waiting"}))
                    return
                jobs.append((query, request, blob))
                ready.notify()

        for n in range(workers):
            threading.Thread(target=work, name=f"serve-{topic.name}-{n}", daemon=True).start()
        queryable = self.session.declare_queryable(key, on_query)
        self._declared.append(queryable)
        return queryable

    def request(self, topic: t.Topic, msg: BaseModel, *suffix: str, blob: bytes | None = None,
                timeout_s: float = 3.0) -> Any:
        """Send a request and return the validated reply; :class:`BusError` if nobody
        answers in time or the server answers with an error."""
        if topic.kind != "query" or topic.reply_model is None:
            raise TypeError(f"{topic.name} is not a query topic")
        self._hold_to_declaration("call", topic.name)
        if isinstance(msg, Message) and msg.stamp_ns == 0:
            msg.stamp_ns = now_ns()
        key = self.key(topic, *suffix)
        replies = self.session.get(key, payload=msg.__pydantic_serializer__.to_json(msg), attachment=blob,
                                   timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return topic.reply_model.model_validate_json(reply.ok.payload.to_bytes())
                except ValidationError as exc:
                    self._drops.drop(key, _short_reason(exc))
                    raise BusError(f"bad reply on {key}: {_short_reason(exc)}") from exc
            err = reply.err.payload.to_bytes().decode(errors="replace")
            try:
                err = json.loads(err).get("error", err)
            except Exception:
                pass
            raise BusError(f"{key}: {err}")
        raise BusError(f"no reply on {key} within {timeout_s:.1f} s (is the serving service running?)")

    # ------------------------------------------------------------------ health
    def declare_health(self) -> None:
        """One liveliness token for this service instance."""
        if self._health_token is None:
            self._health_token = self.session.liveliness().declare_token(
                t.health_key(self.vehicle, self.service, self.instance))
            self._declared.append(self._health_token)

    def alive(self, service: str = "*", timeout_s: float = 1.0) -> list[Alive]:
        """Service instances whose liveliness token is present now."""
        self._hold_to_declaration("watch the health of", service)
        found: dict[str, Alive] = {}
        for reply in self.session.liveliness().get(t.health_key(self.vehicle, service), timeout=timeout_s):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            parts = key.split("/")
            if len(parts) >= 5:
                found[key] = Alive(parts[3], parts[4], key)  # a token may be reported by several routes
        return sorted(found.values(), key=lambda a: (a.service, a.instance))

    def watch_health(self, callback: Callable[[Alive, bool], None], service: str = "*") -> Any:
        """``callback(alive, appeared)`` for every token that appears or disappears
        (including the ones already present when called)."""
        self._hold_to_declaration("watch the health of", service)

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            parts = key.split("/")
            if len(parts) >= 5:
                try:
                    callback(Alive(parts[3], parts[4], key), sample.kind == zenoh.SampleKind.PUT)
                except Exception:
                    log.exception("health callback raised")

        sub = self.session.liveliness().declare_subscriber(t.health_key(self.vehicle, service), on_sample,
                                                           history=True)
        self._declared.append(sub)
        return sub


def open_bus(settings: BusSettings | None = None, vehicle: str = "rov1", service: str = "client",
             instance: str | None = None, dataflow: Any = _LOOK_UP, strict: bool | None = None,
             keep_dialling: bool = False) -> Bus:
    """Open a Zenoh session. Use as a context manager, or call :meth:`Bus.close`;
    any bus still open at interpreter exit is closed by an atexit hook.

    ``dataflow``: the ServiceSpec the bus is held to (default: the installed
    service named ``service``, if any; None: not held). ``strict``: raise on an
    undeclared use instead of logging it (default: ``TREPANG_DATAFLOW_STRICT``).
    ``keep_dialling``: open even with no router, joining one when it answers
    (:func:`zenoh_config`; :meth:`Bus.routers` says when)."""
    settings = settings or BusSettings()
    try:
        session = zenoh.open(zenoh_config(settings, keep_dialling))
    except Exception as exc:
        refused = (f" Or the router refused bus user {settings.user!r}: check TREPANG_BUS__USER and the password "
                   "in TREPANG_BUS__PASSWORD_FILE against the router's --users file." if settings.user else
                   " A router started with --users refuses a session without TREPANG_BUS__USER.")
        raise BusError(f"cannot open the Zenoh session ({settings.mode} to {settings.connect}): {exc}. "
                       "Is the router running? (`trepang up` starts one, or run `trepang router`)"
                       + refused) from exc
    return Bus(session, settings, vehicle, service, instance, dataflow, strict)


@atexit.register
def _close_all() -> None:
    for bus in list(_OPEN_BUSES):
        bus.close()
