"""A locked-down router, for real: ``trepang router --acl auto --users FILE`` and TLS
listeners, with Zenoh sessions of the bus on loopback.

Sessions without credentials, with an unknown user or a wrong password are refused;
an authenticated user may use only what its service declares (the recorder's user
publishing cmd/pilot reaches nobody, and the router names the refusal); a client
verifies a TLS router by the CA of deploy/make-test-ca.sh and refuses one another CA
signed; two locked routers linked over TLS recognise each other."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared import acl
from shared import topics as t
from shared.bus import BusError, open_bus
from shared.launcher import free_port
from shared.schemas import Command, CommandSource
from shared.settings import BusSettings
from tests.helpers import wait_port, wait_until

REPO = Path(__file__).resolve().parents[2]
MAKE_CA = REPO / "deploy" / "make-test-ca.sh"
USERS = ("vehicle_gateway", "control_plane", "recorder")


def start_router(tmp_path: Path, *args: str, name: str = "router") -> tuple[subprocess.Popen, str, Path]:
    port = free_port()
    endpoint = args[args.index("--listen") + 1] if "--listen" in args else f"tcp/127.0.0.1:{port}"
    log_path = tmp_path / f"{name}.log"
    argv = [sys.executable, "-m", "shared.cli", "router", *([] if "--listen" in args else ["--listen", endpoint]), *args]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
    wait_port("127.0.0.1", int(endpoint.rsplit(":", 1)[1]))
    return proc, endpoint, log_path


@pytest.fixture
def locked(tmp_path):
    """A router with the generated access control and every denial reported."""
    credentials = acl.make_credentials(tmp_path / "secrets", USERS)
    proc, endpoint, log_path = start_router(tmp_path, "--acl", "auto", "--users", str(credentials.users_file),
                                            "--log-denials")
    yield endpoint, credentials, log_path
    proc.terminate()
    proc.wait(timeout=10)


def settings_of(endpoint: str, credentials: acl.Credentials | None, user: str | None, **more) -> BusSettings:
    if user is None:
        return BusSettings(connect=[endpoint], connect_timeout_s=1.0, **more)
    return BusSettings(connect=[endpoint], connect_timeout_s=1.0, user=user,
                       password_file=credentials.password_file(user), **more)


def test_no_credentials_an_unknown_user_and_a_wrong_password_are_refused(locked, vehicle, tmp_path):
    endpoint, credentials, _ = locked
    with pytest.raises(BusError, match="refuses a session without TREPANG_BUS__USER"):
        open_bus(settings_of(endpoint, None, None), vehicle, "anonymous")
    wrong = tmp_path / "wrong.pw"
    wrong.write_text("not-the-password\n")
    for user in ("intruder", "vehicle_gateway"):
        with pytest.raises(BusError, match=f"refused bus user '{user}'"):
            open_bus(BusSettings(connect=[endpoint], connect_timeout_s=1.0, user=user, password_file=wrong),
                     vehicle, "guess")
    with open_bus(settings_of(endpoint, credentials, "vehicle_gateway"), vehicle, "gateway") as bus:
        assert bus.routers() == 1


def test_only_the_declared_source_reaches_the_gateway_and_the_router_names_a_refusal(locked, vehicle):
    endpoint, credentials, log_path = locked
    gateway = open_bus(settings_of(endpoint, credentials, "vehicle_gateway"), vehicle, "gateway_test")
    plane = open_bus(settings_of(endpoint, credentials, "control_plane"), vehicle, "plane_test")
    intruder = open_bus(settings_of(endpoint, credentials, "recorder"), vehicle, "intruder")
    try:
        received: list[Command] = []
        gateway.subscribe(t.CMD_PILOT, received.append)
        honest, forged = plane.publisher(t.CMD_PILOT), intruder.publisher(t.CMD_PILOT)
        wait_until(lambda: (honest.put(Command(surge=0.1, source=CommandSource.pilot)), received)[1], 10,
                   message="the control plane's pilot command at the gateway")
        for _ in range(20):
            forged.put(Command(surge=0.9, source=CommandSource.pilot))
            honest.put(Command(surge=0.1, source=CommandSource.pilot))
            time.sleep(0.01)
        wait_until(lambda: "access denied: recorder sent Put on" in log_path.read_text(), 10,
                   message="the router to report the forged command")
        assert {c.surge for c in received} == {0.1}, "a command of the recorder's user reached the gateway"
        # and the recorder's user still does what it declares: it reads every key, cmd/pilot included
        seen: list = []
        intruder.subscribe_raw(f"trepang/{vehicle}/**", seen.append)
        wait_until(lambda: (honest.put(Command(surge=0.2, source=CommandSource.pilot)),
                            any(s.key.endswith("cmd/pilot") for s in seen))[1], 10, message="the recorder's read")
    finally:
        for bus in (gateway, plane, intruder):
            bus.close()
    assert f"trepang/{vehicle}/cmd/pilot" in log_path.read_text()


def test_a_reviewed_acl_file_works_like_auto(tmp_path, vehicle):
    credentials = acl.make_credentials(tmp_path / "secrets", USERS)
    document = tmp_path / "acl.json5"
    document.write_text(subprocess.run([sys.executable, "-m", "shared.cli", "router", "acl", "--print",
                                        "--vehicle-id", vehicle], cwd=REPO, capture_output=True, text=True,
                                       check=True).stdout)
    proc, endpoint, _ = start_router(tmp_path, "--acl", str(document), "--users", str(credentials.users_file))
    try:
        with open_bus(settings_of(endpoint, credentials, "vehicle_gateway"), vehicle, "gw") as gateway, \
                open_bus(settings_of(endpoint, credentials, "control_plane"), vehicle, "cp") as plane, \
                open_bus(settings_of(endpoint, credentials, "vehicle_gateway"), "other", "gw") as other_gateway, \
                open_bus(settings_of(endpoint, credentials, "control_plane"), "other", "cp") as other_plane:
            received: list[Command] = []
            gateway.subscribe(t.CMD_PILOT, received.append)
            wait_until(lambda: (plane.publish(t.CMD_PILOT, Command(surge=0.3)), received)[1], 10,
                       message="a pilot command under the reviewed file")
            # the file names one vehicle: the same users on another vehicle id reach nothing
            elsewhere: list[Command] = []
            other_gateway.subscribe(t.CMD_PILOT, elsewhere.append)
            for _ in range(10):
                other_plane.publish(t.CMD_PILOT, Command(surge=0.4))
                plane.publish(t.CMD_PILOT, Command(surge=0.3))
                time.sleep(0.03)
            wait_until(lambda: len(received) >= 10, 5, message="the named vehicle's commands")
            assert elsewhere == [] and {c.surge for c in received} == {0.3}
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# ---------------------------------------------------------------------- TLS
def make_ca(folder: Path, *names: str) -> Path:
    subprocess.run(["bash", str(MAKE_CA), str(folder), *names], check=True, capture_output=True, timeout=60)
    return folder


def test_a_tls_router_is_joined_with_its_ca_and_refused_with_another(tmp_path, vehicle):
    good, other = make_ca(tmp_path / "ca"), make_ca(tmp_path / "other-ca")
    credentials = acl.make_credentials(tmp_path / "secrets", USERS)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    proc, endpoint, _ = start_router(tmp_path, "--listen", endpoint, "--tls-cert", str(good / "router.pem"),
                                     "--tls-key", str(good / "router.key"), "--acl", "auto",
                                     "--users", str(credentials.users_file))
    try:
        with open_bus(settings_of(endpoint, credentials, "vehicle_gateway", tls_ca=good / "ca.pem"), vehicle,
                      "gw") as gateway, \
                open_bus(settings_of(endpoint, credentials, "control_plane", tls_ca=good / "ca.pem"), vehicle,
                         "cp") as plane:
            received: list[Command] = []
            gateway.subscribe(t.CMD_PILOT, received.append)
            wait_until(lambda: (plane.publish(t.CMD_PILOT, Command(surge=0.5)), received)[1], 10,
                       message="a pilot command over TLS")
        with pytest.raises(BusError):
            open_bus(settings_of(endpoint, credentials, "control_plane", tls_ca=other / "ca.pem"), vehicle, "cp")
        with pytest.raises(BusError):   # no CA: the system's roots do not know a test CA
            open_bus(settings_of(endpoint, credentials, "control_plane"), vehicle, "cp")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_make_test_ca_writes_a_ca_and_a_router_pair_for_the_names_given(tmp_path):
    folder = make_ca(tmp_path / "ca", "10.77.0.1", "onboard.local")
    text = subprocess.run(["openssl", "x509", "-in", str(folder / "router.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "IP Address:127.0.0.1" in text and "IP Address:10.77.0.1" in text and "DNS:onboard.local" in text
    assert "CN = router" in text or "CN=router" in text
    assert oct((folder / "router.key").stat().st_mode & 0o777) == "0o600"
    usage = subprocess.run(["bash", str(MAKE_CA)], capture_output=True, text=True)
    assert usage.returncode == 2 and "make-test-ca.sh DIR" in usage.stdout


def test_two_locked_routers_linked_over_tls_know_each_other(tmp_path, vehicle):
    """The topside router dials the onboard one over TLS and knows it by its certificate's
    common name; the onboard one knows the topside one as user ``router``."""
    ca = make_ca(tmp_path / "ca")
    credentials = acl.make_credentials(tmp_path / "secrets", [*USERS, acl.ROUTER_USER])
    users = str(credentials.users_file)
    onboard_tls = f"tls/127.0.0.1:{free_port()}"
    onboard, _, _ = start_router(tmp_path, "--listen", onboard_tls, "--tls-cert", str(ca / "router.pem"),
                                 "--tls-key", str(ca / "router.key"), "--acl", "auto", "--users", users,
                                 name="onboard")
    topside, topside_endpoint, topside_log = start_router(
        tmp_path, "--connect", onboard_tls, "--tls-ca", str(ca / "ca.pem"), "--acl", "auto", "--users", users,
        "--password-file", str(credentials.password_file(acl.ROUTER_USER)), "--log-denials", name="topside")
    try:
        wait_until(lambda: "router linked to 1 router(s)" in topside_log.read_text(), 15, message="the TLS link")
        onboard_settings = settings_of(onboard_tls, credentials, "vehicle_gateway", tls_ca=ca / "ca.pem")
        with open_bus(onboard_settings, vehicle, "gw") as gateway, \
                open_bus(settings_of(topside_endpoint, credentials, "control_plane"), vehicle, "cp") as plane:
            received: list[Command] = []
            gateway.subscribe(t.CMD_PILOT, received.append)
            wait_until(lambda: (plane.publish(t.CMD_PILOT, Command(surge=0.6)), received)[1], 10,
                       message="a pilot command from the topside router's client to the onboard one's")
        assert "access denied" not in topside_log.read_text()
    finally:
        for proc in (topside, onboard):
            proc.terminate()
            proc.wait(timeout=10)
