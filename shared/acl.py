"""The bus's access control, generated from the services' declarations.

A locked-down router (``trepang router --acl auto --users FILE``) authenticates every
session by user name and password (one user per service: the user name is the
service name) and then lets each user do only what its
:class:`~shared.registry.ServiceSpec` declares, on Zenoh's access-control list with
default deny:

* **publishes** — put on each declared output, on its own ``log/<service>`` stream and
  ``stats/<service>/<instance>``;
* **reads** — subscribe to each declared input and receive its messages (the recorder's
  ``Input("**")``: every key of the vehicle);
* **serves** / **calls** — answer / ask each declared query;
* **health** — hold its own liveliness token ``health/<service>/<instance>`` and see it (a
  container's health check logs in as its service); **watches** — see the tokens of the
  services it declares in ``watches``;
* every service **learns where readers are**: the router tells a publisher which keys have
  subscribers and queryables (Zenoh sends a publication only where one is declared). That
  names keys; it carries no data.

So only the control plane may put ``cmd/pilot``, only the fuzzy servo ``cmd/servo`` and
only the learned policy ``cmd/policy``, and only the gateway and the
recorder receive ``cmd/*``. Another Trepang router linked to this one (the topside's, over
the tether) is trusted with the whole vehicle: it authenticates as user
:data:`ROUTER_USER`, and a router recognises the routers it connects to itself by the
certificate they present over TLS or by the interface the link leaves by
(:class:`LinkedRouters`): Zenoh authenticates only the side that connects.

The flows are the router's: ``ingress`` is what a session sends the router, ``egress``
what the router sends the session. This module only builds the document; the router
(:mod:`shared.router`) loads it and :mod:`shared.bus` hands it to Zenoh. It also reads
and writes the ``user:password`` dictionary and per-service password files.
"""

from __future__ import annotations

import json
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from shared.registry import EVERY_SERVICE, EVERY_TOPIC, RUNTIME_OUTPUTS, ServiceSpec
from shared.settings import write_atomic

ROUTER_USER = "router"
EVERY_VEHICLE = "*"
ROOT = "trepang"  # = shared.topics.ROOT (kept literal: this module reads specs only, no schemas)

# Zenoh's access-control message kinds (zenoh 1.x), grouped by what a service does.
PUBLISH = ("put",)
SUBSCRIBE_IN, SUBSCRIBE_OUT = ("declare_subscriber",), ("put",)
SERVE_IN, SERVE_OUT = ("declare_queryable", "reply"), ("query",)
CALL_IN, CALL_OUT = ("query",), ("reply",)
TOKEN = ("liveliness_token",)
WATCH_IN, WATCH_OUT = ("liveliness_query", "declare_liveliness_subscriber"), ("liveliness_token",)
READERS_OUT = ("declare_subscriber", "declare_queryable")
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


@dataclass(frozen=True)
class Rule:
    """One allow rule: ``messages`` on ``keys`` in the router's ``flow``."""

    id: str
    flow: str
    messages: tuple[str, ...]
    keys: tuple[str, ...]

    def document(self) -> dict:
        return {"id": self.id, "permission": "allow", "flows": [self.flow], "messages": list(self.messages),
                "key_exprs": list(self.keys)}


@dataclass(frozen=True)
class LinkedRouters:
    """How this router recognises the Trepang routers it links with.

    A router that connects to this one authenticates as :data:`ROUTER_USER` (always
    trusted). One that this router connects to presents no user name (Zenoh
    authenticates the connecting side only): over ``tls/`` it is known by its
    certificate's common name (``tls_common_names``), over ``tcp/`` by the interface
    the link leaves by (``interfaces``; no client may connect over it)."""

    tls_common_names: tuple[str, ...] = ()
    interfaces: tuple[str, ...] = ()

    def subjects(self) -> list[dict]:
        found = [{"id": "routers that connect here", "usernames": [ROUTER_USER]}]
        if self.tls_common_names:
            found.append({"id": "routers this one connects to over TLS",
                          "cert_common_names": list(self.tls_common_names)})
        if self.interfaces:
            found.append({"id": "routers this one connects to over its link interface",
                          "interfaces": list(self.interfaces)})
        return found


def _key(vehicle: str, name: str) -> str:
    return f"{ROOT}/{vehicle}/{name}"


def _read_keys(vehicle: str, topic: str) -> str:
    """What a subscription to ``topic`` covers: per-service topics (log, stats) are every
    service's streams, ``**`` every key of the vehicle."""
    if topic == EVERY_TOPIC:
        return _key(vehicle, "**")
    if topic in RUNTIME_OUTPUTS:
        return _key(vehicle, f"{topic}/**")
    return _key(vehicle, topic)


def _own_runtime_keys(vehicle: str, service: str) -> tuple[str, ...]:
    """The log and stats keys the runtime publishes for ``service`` (shared.logs, shared.runtime)."""
    return _key(vehicle, f"log/{service}"), _key(vehicle, f"stats/{service}/*")


def service_rules(spec: ServiceSpec, vehicle: str = EVERY_VEHICLE) -> list[Rule]:
    """The allow rules of one service's user: exactly what its ServiceSpec declares."""
    name = spec.name
    outputs = tuple(_key(vehicle, t) for t in spec.outputs) + _own_runtime_keys(vehicle, name)
    inputs = tuple(dict.fromkeys(_read_keys(vehicle, i.topic) for i in spec.inputs))
    serves = tuple(_key(vehicle, q) for q in spec.serves)
    calls = tuple(_key(vehicle, q) for q in spec.calls)
    # its own health is always readable: a container's health check logs in as the service
    own_health = _key(vehicle, f"health/{name}/*")
    watched = tuple(dict.fromkeys((own_health, *(_key(vehicle, f"health/{w}/*") for w in spec.watches))))
    rules = [Rule(f"{name} publishes", "ingress", PUBLISH, outputs),
             Rule(f"{name} holds its health token", "ingress", TOKEN, (own_health,))]
    # each use: the keys, what the session sends (ingress) and what it is sent (egress)
    for keys, sends, is_sent in (
            (inputs, ("subscribes", SUBSCRIBE_IN), ("receives", SUBSCRIBE_OUT)),
            (serves, ("serves", SERVE_IN), ("is asked", SERVE_OUT)),
            (calls, ("calls", CALL_IN), ("is answered", CALL_OUT)),
            (watched, ("asks for health", WATCH_IN), ("sees health", WATCH_OUT))):
        if keys:
            rules += [Rule(f"{name} {sends[0]}", "ingress", sends[1], keys),
                      Rule(f"{name} {is_sent[0]}", "egress", is_sent[1], keys)]
    return rules


def readers_rule(vehicle: str = EVERY_VEHICLE) -> Rule:
    return Rule("every service learns where readers are", "egress", READERS_OUT, (_key(vehicle, "**"),))


def router_rules(vehicle: str = EVERY_VEHICLE) -> list[Rule]:
    every = (_key(vehicle, "**"),)
    return [Rule("linked routers send the vehicle's traffic", "ingress", ALL_MESSAGES, every),
            Rule("linked routers receive the vehicle's traffic", "egress", ALL_MESSAGES, every)]


def generate(specs: Iterable[ServiceSpec], vehicle: str = EVERY_VEHICLE,
             routers: LinkedRouters | None = None) -> dict:
    """The ``access_control`` object of a locked-down router: default deny, one subject
    (user name) and policy per service, and the linked routers trusted."""
    specs = list(specs)
    if vehicle != EVERY_VEHICLE and not re.fullmatch(r"[A-Za-z0-9_.\-]+", vehicle):
        raise ValueError(f"vehicle id {vehicle!r} must be one plain key chunk (or {EVERY_VEHICLE!r}: every vehicle)")
    routers = routers or LinkedRouters()
    shared_rule = readers_rule(vehicle)
    rules: list[Rule] = [shared_rule, *router_rules(vehicle)]
    subjects: list[dict] = []
    policies: list[dict] = []
    for spec in specs:
        own = service_rules(spec, vehicle)
        rules += own
        subjects.append({"id": spec.name, "usernames": [spec.name]})
        policies.append({"id": spec.name, "rules": [r.id for r in own] + [shared_rule.id], "subjects": [spec.name]})
    router_subjects = routers.subjects()
    subjects += router_subjects
    policies.append({"id": "linked routers", "rules": [r.id for r in router_rules(vehicle)],
                     "subjects": [s["id"] for s in router_subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": [r.document() for r in rules],
            "subjects": subjects, "policies": policies}


def render(acl: dict, vehicle: str = EVERY_VEHICLE) -> str:
    """The document as JSON5 for a person to review (and for ``trepang router --acl FILE``):
    one rule per line, each service's rules under its name."""
    which = "every vehicle" if vehicle == EVERY_VEHICLE else f"vehicle {vehicle}"
    owner: dict[str, str] = {}
    for policy in acl["policies"]:
        for rule_id in policy["rules"]:
            name = policy.get("id", ", ".join(policy["subjects"]))
            owner[rule_id] = "every service" if owner.get(rule_id, name) != name else name
    lines = [
        "// Trepang's bus access control (Zenoh access_control), generated from the installed",
        f"// services' ServiceSpecs by `trepang router acl --print` ({which}). Default deny: each",
        "// user (the service's name) may do only what its rules allow; flows are the router's",
        "// (ingress: from the session, egress: to it). Load it with `trepang router --acl FILE`.",
        "{",
        f'  "enabled": {json.dumps(acl["enabled"])},',
        f'  "default_permission": {json.dumps(acl["default_permission"])},',
    ]
    for section in ("rules", "subjects", "policies"):
        lines.append(f'  "{section}": [')
        items, last_owner = acl[section], None
        for n, item in enumerate(items):
            if section == "rules" and owner.get(item["id"]) != last_owner:
                last_owner = owner.get(item["id"])
                lines.append(f"    // {last_owner}")
            lines.append(f"    {json.dumps(item)}{',' if n < len(items) - 1 else ''}")
        lines.append("  ]" + ("," if section != "policies" else ""))
    return "\n".join(lines + ["}"]) + "\n"


def parse(text: str) -> dict:
    """A document :func:`render` wrote (its ``//`` comment lines dropped), for checks and tests."""
    return json.loads("\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//")))


def may(acl: dict, user: str, flow: str, message: str, key: str) -> bool:
    """Whether ``user`` may send (``ingress``) or be sent (``egress``) ``message`` on the concrete
    ``key`` under this document: a reviewer's question answered from the document itself.
    Wildcards in rule keys (``*``, ``**``) are matched; the key asked about is concrete."""
    subjects = {s["id"] for s in acl["subjects"] if user in s.get("usernames", ())}
    rule_ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    for rule in acl["rules"]:
        if (rule["id"] in rule_ids and flow in rule["flows"] and message in rule["messages"]
                and any(key_matches(pattern, key) for pattern in rule["key_exprs"])):
            return rule["permission"] == "allow"
    return acl["default_permission"] == "allow"


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression inclusion of a concrete ``key`` by ``pattern`` (``*`` one chunk,
    ``**`` any number of chunks)."""
    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])

    return match(pattern.split("/"), key.split("/"))


# ---------------------------------------------------------------------- credentials
_USER = re.compile(r"^[A-Za-z0-9_.\-]+$")


class CredentialsError(ValueError):
    """A users file or password file that cannot be used; the message says which line and why."""


def read_users(path: Path) -> dict[str, str]:
    """The ``user:password`` dictionary (one pair per line) a router checks sessions against."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise CredentialsError(f"users file {path} cannot be read ({exc.strerror}): it holds one "
                               "user:password per line") from None
    users: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, colon, password = line.partition(":")
        if not colon or not _USER.match(user) or not password:
            raise CredentialsError(f"{path}:{number}: not user:password (a user name of letters, digits, "
                                   "'_', '-', '.', a colon, a non-empty password)")
        if user in users:
            raise CredentialsError(f"{path}:{number}: user {user!r} is listed twice")
        users[user] = password
    if not users:
        raise CredentialsError(f"users file {path} lists no user: a router with it would refuse everyone")
    return users


def users_without_password(specs: Iterable[ServiceSpec], users: dict[str, str]) -> list[str]:
    """The services the ACL knows that the users file cannot authenticate."""
    return [spec.name for spec in specs if spec.name not in users]


@dataclass
class Credentials:
    """Generated credentials in one folder: ``users.txt`` for the router, one password file
    per user (``bus_<user>``, mode 0600) for the process that logs in as it."""

    folder: Path
    users: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def users_file(self) -> Path:
        return self.folder / "users.txt"

    def password_file(self, user: str) -> Path:
        return self.folder / f"bus_{user}"


def make_credentials(folder: Path, users: Iterable[str]) -> Credentials:
    """A random password for each user (kept if its file is already there), written to
    ``folder`` with owner-only permissions, and the router's users file beside them."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    made = Credentials(folder)
    for user in users:
        if not _USER.match(user):
            raise CredentialsError(f"user name {user!r}: letters, digits, '_', '-', '.' only")
        path = made.password_file(user)
        password = path.read_text().strip() if path.exists() else ""
        if not password:
            password = secrets.token_urlsafe(24)
            write_atomic(path, password + "\n", mode=0o600)
        made.users[user] = password
    write_atomic(made.users_file, "".join(f"{u}:{p}\n" for u, p in made.users.items()), mode=0o600)
    return made


# ---------------------------------------------------------------------- Zenoh's denial log
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_CACHING = re.compile(r"ThreadId\((?P<thread>\d+)\).*access_control: ACL \((?P<flow>\w+)\): caching permissions "
                      r"for `(?P<key>[^`]*)`")
_DECISION = re.compile(r"ThreadId\((?P<thread>\d+)\).*access_control: (?P<cached>Using cached result: )?"
                       r"(?P<zid>[0-9a-f]+)(?: on (?P<who>\S+))? is (?P<verdict>un)?"
                       r"authorized to (?P<message>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_USERNAME = re.compile(r"Username\(([^)]*)\)")


@dataclass(frozen=True)
class Denial:
    """One message Zenoh's access control refused."""

    user: str          # the session's user name ("(no user)" for a link without one)
    message: str       # "Put", "Query", "Declare/Undeclare Subscriber", ...
    flow: str          # "ingress" (the session sent it) or "egress" (the router would have sent it)
    key: str

    def __str__(self) -> str:
        sent = "sent" if self.flow == "ingress" else "was to receive"
        return f"access denied: {self.user} {sent} {self.message} on {self.key} ({self.flow})"


class DenialLog:
    """Reads Zenoh's access-control trace (``zenoh::net::routing::interceptor::access_control=trace``)
    and yields the messages it refused.

    That trace also evaluates every kind of message for a key when a key is first declared
    ("caching permissions for `K`", then one line per kind, allowed or not): those lines are
    the cache being filled, not refusals, and are skipped."""

    def __init__(self) -> None:
        self._caching: dict[str, tuple[str, int]] = {}   # thread -> (key, lines still to skip)
        self._users: dict[str, str] = {}                 # session id -> user name, as first seen

    def feed(self, line: str) -> Denial | None:
        line = _ANSI.sub("", line)
        if "access_control" not in line:
            return None
        caching = _CACHING.search(line)
        if caching:
            self._caching[caching["thread"]] = (caching["key"], len(ALL_MESSAGES))
            return None
        decision = _DECISION.search(line)
        if decision is None:
            return None
        if decision["who"]:  # "<id> on Interface(lo)+Username(recorder)+...": who the session is
            user = _USERNAME.search(decision["who"])
            self._users[decision["zid"]] = user.group(1) if user else "(no user)"
        key, left = self._caching.get(decision["thread"], ("", 0))
        if left and decision["key"] == key and not decision["cached"]:
            self._caching[decision["thread"]] = (key, left - 1)
            return None
        self._caching.pop(decision["thread"], None)
        if not decision["verdict"]:
            return None
        user = self._users.get(decision["zid"], f"session {decision['zid'][:8]}")
        return Denial(user, decision["message"], decision["flow"], decision["key"])

    @staticmethod
    def is_zenoh_trace(line: str) -> bool:
        """A line of Zenoh's access-control trace (the router shows only its refusals)."""
        return "zenoh::net::routing::interceptor::access_control" in line
