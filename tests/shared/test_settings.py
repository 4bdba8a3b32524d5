import json
import os
import stat
from typing import ClassVar

import pytest

from shared.settings import ServiceSettings, VersionedSettings, set_config_file, write_atomic


class DemoSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "demo_service"
    rate_hz: float = 10.0
    name: str = "x"


@pytest.fixture(autouse=True)
def _clean(monkeypatch):
    for key in list(os.environ):
        if key.startswith("TREPANG_"):
            monkeypatch.delenv(key)
    yield
    set_config_file(None)


def test_defaults_env_and_file_precedence(tmp_path, monkeypatch):
    cfg = tmp_path / "trepang.toml"
    cfg.write_text('vehicle = "from_file"\n[bus]\nconnect = ["tcp/127.0.0.1:1"]\n'
                   '[demo_service]\nrate_hz = 5.0\nname = "file"\n[other]\nrate_hz = 99\n')
    assert DemoSettings().rate_hz == 10.0
    set_config_file(cfg)
    settings = DemoSettings()
    assert (settings.vehicle, settings.rate_hz, settings.name) == ("from_file", 5.0, "file")
    assert settings.bus.connect == ["tcp/127.0.0.1:1"]
    monkeypatch.setenv("TREPANG_DEMO_SERVICE_RATE_HZ", "7.5")
    monkeypatch.setenv("TREPANG_VEHICLE", "rov9")
    monkeypatch.setenv("TREPANG_BUS__MODE", "peer")
    settings = DemoSettings()
    assert (settings.vehicle, settings.rate_hz, settings.name, settings.bus.mode) == ("rov9", 7.5, "file", "peer")
    assert DemoSettings(rate_hz=1.0).rate_hz == 1.0
    assert DemoSettings.env_name("rate_hz") == "TREPANG_DEMO_SERVICE_RATE_HZ"


def test_multicast_scouting_is_off_by_default():
    assert DemoSettings().bus.multicast_scouting is False


def test_missing_config_file_is_a_clear_error(tmp_path):
    set_config_file(tmp_path / "nope.toml")
    with pytest.raises(FileNotFoundError, match="nope.toml does not exist"):
        DemoSettings()


def test_write_atomic_and_versioned(tmp_path):
    path = tmp_path / "deep" / "s.json"
    write_atomic(path, "one", mode=0o600)
    assert path.read_text() == "one" and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert list(path.parent.iterdir()) == [path], "no temporary file left behind"

    class Doc(VersionedSettings):
        VERSION: ClassVar[int] = 2
        gain: float = 1.0

        @classmethod
        def migrate(cls, data):
            data["gain"] = data.pop("old_gain", 1.0)
            return data

    path.write_text(json.dumps({"version": 1, "old_gain": 3.0}))
    assert Doc.load(path).gain == 3.0
    Doc(gain=4.0).save(path)
    assert Doc.load(path).gain == 4.0
    path.write_text(json.dumps({"version": 9}))
    with pytest.raises(ValueError, match="version 9"):
        Doc.load(path)
