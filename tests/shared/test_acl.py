"""The access control generated from the ServiceSpecs, the credentials files, the
reading of Zenoh's denial trace and the settings that carry a client's credentials
(no bus here; the router enforcing all this is in test_locked_bus.py)."""

from __future__ import annotations

import os
import stat

import pytest

from shared import acl, router
from shared.registry import RUNTIME_OUTPUTS, discover
from shared.settings import BusSettings, ServiceSettings

SPECS = list(discover().values())
USERS = [s.name for s in SPECS]
V = "rov1"


def key(name: str) -> str:
    return f"trepang/{V}/{name}"


@pytest.fixture(scope="module")
def document():
    return acl.generate(SPECS)


def publishers(document, topic: str) -> list[str]:
    return [u for u in USERS + [acl.ROUTER_USER] if acl.may(document, u, "ingress", "put", key(topic))]


def readers(document, topic: str) -> list[str]:
    return [u for u in USERS if acl.may(document, u, "ingress", "declare_subscriber", key(topic))
            and acl.may(document, u, "egress", "put", key(topic))]


def test_only_each_commands_source_may_publish_it_and_only_the_gateway_and_recorder_read_it(document):
    assert publishers(document, "cmd/pilot") == ["control_plane", acl.ROUTER_USER]
    assert publishers(document, "cmd/servo") == ["fuzzy_servo", acl.ROUTER_USER]
    assert publishers(document, "cmd/policy") == ["policy", acl.ROUTER_USER]
    for command in ("cmd/pilot", "cmd/servo", "cmd/policy"):
        assert sorted(readers(document, command)) == ["recorder", "vehicle_gateway"], command
        for user in USERS:   # nobody else receives a command, not even by subscribing to everything
            assert acl.may(document, user, "egress", "put", key(command)) == (user in ("recorder", "vehicle_gateway"))


def test_each_user_may_publish_exactly_its_declared_outputs_and_its_own_log_and_stats(document):
    streams = {o for s in SPECS for o in s.outputs}
    for spec in SPECS:
        for topic in streams:
            assert acl.may(document, spec.name, "ingress", "put", key(topic)) == (topic in spec.outputs), \
                (spec.name, topic)
        assert acl.may(document, spec.name, "ingress", "put", key(f"log/{spec.name}"))
        assert acl.may(document, spec.name, "ingress", "put", key(f"stats/{spec.name}/{spec.name}-1a2b"))
        other = "vehicle_gateway" if spec.name != "vehicle_gateway" else "simulator"
        assert not acl.may(document, spec.name, "ingress", "put", key(f"log/{other}"))
        assert not acl.may(document, spec.name, "ingress", "put", key(f"stats/{other}/{other}-1a2b"))


def test_queries_and_health_follow_the_declarations(document):
    for spec in SPECS:
        for query in {q for s in SPECS for q in (*s.serves, *s.calls)}:
            assert acl.may(document, spec.name, "ingress", "declare_queryable", key(query)) == (query in spec.serves)
            assert acl.may(document, spec.name, "ingress", "query", key(query)) == (query in spec.calls)
        assert acl.may(document, spec.name, "ingress", "liveliness_token", key(f"health/{spec.name}/x-1"))
        assert not acl.may(document, spec.name, "ingress", "liveliness_token", key("health/vehicle_gateway2/x-1"))
        # its container's health check logs in as the service and asks for its own token
        assert acl.may(document, spec.name, "ingress", "liveliness_query", key(f"health/{spec.name}/x-1"))
        assert acl.may(document, spec.name, "egress", "liveliness_token", key(f"health/{spec.name}/x-1"))
    assert acl.may(document, "control_plane", "egress", "liveliness_token", key("health/fuzzy_servo/f-1"))
    assert acl.may(document, "detector", "egress", "liveliness_token", key("health/detector/d-2"))
    assert not acl.may(document, "detector", "egress", "liveliness_token", key("health/fuzzy_servo/f-1"))
    assert not acl.may(document, "recorder", "ingress", "liveliness_query", key("health/fuzzy_servo/f-1"))


def test_unknown_users_get_nothing_and_linked_routers_everything(document):
    assert not any(acl.may(document, "intruder", flow, m, key("cmd/pilot"))
                   for flow in ("ingress", "egress") for m in acl.ALL_MESSAGES)
    assert all(acl.may(document, acl.ROUTER_USER, flow, m, key("camera/forward"))
               for flow in ("ingress", "egress") for m in acl.ALL_MESSAGES)
    assert document["default_permission"] == "deny" and document["enabled"] is True
    assert RUNTIME_OUTPUTS == ("log", "stats")   # the keys _own_runtime_keys grants


def test_one_vehicle_only_and_linked_routers_by_certificate_or_interface():
    one = acl.generate(SPECS, vehicle="rov2", routers=acl.LinkedRouters(("router",), ("eth1",)))
    assert acl.may(one, "control_plane", "ingress", "put", "trepang/rov2/cmd/pilot")
    assert not acl.may(one, "control_plane", "ingress", "put", "trepang/rov3/cmd/pilot")
    subjects = {s["id"]: s for s in one["subjects"]}
    assert subjects["routers this one connects to over TLS"]["cert_common_names"] == ["router"]
    assert subjects["routers this one connects to over its link interface"]["interfaces"] == ["eth1"]
    with pytest.raises(ValueError, match="one plain key chunk"):
        acl.generate(SPECS, vehicle="rov/2")


def test_the_printed_document_is_the_generated_one_one_rule_a_line(document):
    text = acl.render(document)
    assert acl.parse(text) == document
    rule_lines = [line for line in text.splitlines() if line.strip().startswith('{"id"')]
    assert len(rule_lines) == len(document["rules"]) + len(document["subjects"]) + len(document["policies"])
    assert "    // control_plane" in text and "    // every service" in text


def test_key_matching():
    assert acl.key_matches("trepang/*/cmd/pilot", "trepang/rov1/cmd/pilot")
    assert acl.key_matches("trepang/*/**", "trepang/rov1/stats/a/b")
    assert acl.key_matches("trepang/*/stats/**", "trepang/rov1/stats")
    assert not acl.key_matches("trepang/*/cmd/pilot", "trepang/rov1/cmd/servo")
    assert not acl.key_matches("trepang/*/health/*/*", "trepang/rov1/health/x")


# ---------------------------------------------------------------------- credentials
def test_users_file_errors_name_the_line(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("vehicle_gateway:s3cret\n\ncontrol_plane:a:b\n")
    assert acl.read_users(users) == {"vehicle_gateway": "s3cret", "control_plane": "a:b"}
    for text, reason in (("vehicle_gateway s3cret\n", ":1: not user:password"), ("a:x\nbad user:y\n", ":2: not"),
                         ("a:x\na:y\n", ":2: user 'a' is listed twice"), ("\n", "lists no user"),
                         ("a:\n", ":1: not user:password")):
        users.write_text(text)
        with pytest.raises(acl.CredentialsError, match=reason):
            acl.read_users(users)
    with pytest.raises(acl.CredentialsError, match="cannot be read"):
        acl.read_users(tmp_path / "missing.txt")


def test_made_credentials_are_owner_only_and_kept(tmp_path):
    made = acl.make_credentials(tmp_path / "secrets", ["vehicle_gateway", "recorder"])
    assert stat.S_IMODE(os.stat(tmp_path / "secrets").st_mode) == 0o700
    for path in (made.users_file, made.password_file("recorder")):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert acl.read_users(made.users_file) == made.users
    again = acl.make_credentials(tmp_path / "secrets", ["vehicle_gateway", "recorder", "control_plane"])
    assert again.users["recorder"] == made.users["recorder"] and len(set(again.users.values())) == 3
    assert "control_plane" in acl.read_users(again.users_file)
    assert made.users["recorder"] not in repr(made)


# ---------------------------------------------------------------------- a client's settings
def test_bus_credentials_from_the_environment_never_in_a_dump(tmp_path, monkeypatch):
    secret = tmp_path / "bus_vehicle_gateway"
    secret.write_text("hunter2-long-password\n")
    monkeypatch.setenv("TREPANG_BUS__USER", "vehicle_gateway")
    monkeypatch.setenv("TREPANG_BUS__PASSWORD_FILE", str(secret))
    settings = ServiceSettings()
    assert settings.bus.user == "vehicle_gateway" and settings.bus.password() == "hunter2-long-password"
    assert "hunter2" not in settings.model_dump_json() and "hunter2" not in repr(settings)


def test_a_missing_or_empty_password_file_is_an_error_naming_the_setting(tmp_path):
    with pytest.raises(ValueError, match=r"TREPANG_BUS__PASSWORD_FILE=.*nope cannot be read .*bus user 'recorder'"):
        BusSettings(user="recorder", password_file=tmp_path / "nope")
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="TREPANG_BUS__PASSWORD_FILE=.* is empty"):
        BusSettings(user="recorder", password_file=tmp_path / "empty")
    with pytest.raises(ValueError, match="TREPANG_BUS__USER and TREPANG_BUS__PASSWORD_FILE go together"):
        BusSettings(user="recorder")
    with pytest.raises(ValueError, match="TREPANG_BUS__TLS_CA=.*cannot be read"):
        BusSettings(tls_ca=tmp_path / "ca.pem")


# ---------------------------------------------------------------------- the router's options
def router_error(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as stop:
        router.main(list(argv))
    assert stop.value.code == 2
    return capsys.readouterr().err


def test_router_options_that_cannot_work_are_refused_with_what_to_give(tmp_path, capsys):
    users = tmp_path / "users.txt"
    users.write_text("router:x\n")
    assert "--acl needs --users FILE" in router_error(capsys, "--acl", "auto")
    assert "give --link-interface IF" in router_error(capsys, "--acl", "auto", "--users", str(users),
                                                      "--connect", "tcp/10.77.0.1:7447")
    assert "no session may reach it there" in router_error(capsys, "acl", "--print", "--connect", "tcp/10.77.0.1:7447",
                                                           "--link-interface", "lo", "--listen", "tcp/127.0.0.1:7447")
    assert "no such interface" in router_error(capsys, "acl", "--print", "--link-interface", "nonexistent0")
    assert "needs --tls-cert FILE --tls-key FILE" in router_error(capsys, "--listen", "tls/127.0.0.1:7447")
    assert "needs --tls-ca FILE" in router_error(capsys, "--connect", "tls/127.0.0.1:7447")
    assert "--user needs --password-file" in router_error(capsys, "--user", "topside")
    (tmp_path / "empty.pw").write_text("")
    assert "--password-file" in router_error(capsys, "--password-file", str(tmp_path / "empty.pw"))


def test_trepang_router_acl_print_is_the_generated_document(capsys):
    assert router.main(["acl", "--print", "--vehicle-id", V]) == 0
    assert acl.parse(capsys.readouterr().out) == acl.generate(SPECS, vehicle=V)


# ---------------------------------------------------------------------- Zenoh's denial trace
TRACE = "\x1b[2m2026-12-22T00:58:20.948811Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 ThreadId(09) " \
        "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m "
WHO = "c8685113c892ae2c50e834eec92daf90"


def test_the_denial_trace_reports_refusals_only_not_the_permission_cache():
    log = acl.DenialLog()
    lines = [TRACE + "ACL (ingress): caching permissions for `trepang/rov1/cmd/pilot` ..."]
    lines += [TRACE + f"{WHO} on Interface(lo)+Username(recorder)+Transport(Tcp)+{WHO} is unauthorized to "
                      f"{m} (ingress) on trepang/rov1/cmd/pilot" for m in ["Query", "Reply", "Put", "Delete",
                      "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable", "Declare/Undeclare Liveliness "
                      "Token", "Liveliness Query", "Declare Liveliness Subscriber"]]
    assert [log.feed(line) for line in lines] == [None] * len(lines)   # the cache being filled
    refused = log.feed(TRACE + f"Using cached result: {WHO} is unauthorized to Put (ingress) on trepang/rov1/cmd/pilot")
    assert refused == acl.Denial("recorder", "Put", "ingress", "trepang/rov1/cmd/pilot")
    assert str(refused) == "access denied: recorder sent Put on trepang/rov1/cmd/pilot (ingress)"
    assert log.feed(TRACE + f"Using cached result: {WHO} is authorized to Put (egress) on trepang/rov1/x") is None
    assert log.feed("2026 router INFO listening") is None
    unknown = log.feed(TRACE + "Using cached result: 0123456789abcdef is unauthorized to Query (ingress) on k")
    assert unknown.user == "session 01234567"
