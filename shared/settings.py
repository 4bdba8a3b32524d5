"""Settings for every Trepang process: environment, an optional config file, defaults.

Precedence, highest first: values given in code or on the command line,
``TREPANG_*`` environment variables, the config file, the defaults.

* Settings every process shares have fixed names: ``TREPANG_VEHICLE``,
  ``TREPANG_BUS__MODE``, ``TREPANG_BUS__CONNECT='["tcp/127.0.0.1:7447"]'``,
  ``TREPANG_LOG_LEVEL``, ``TREPANG_STATE_DIR``, ``TREPANG_CONFIG``.
* A service's own settings carry its name: the gateway's ``heartbeat_hz`` is
  ``TREPANG_VEHICLE_GATEWAY_HEARTBEAT_HZ``. One environment can so configure the
  whole stack without two services reading each other's values.
* The config file (TOML or JSON, ``--config FILE`` or ``TREPANG_CONFIG``) holds
  the shared keys at top level and each service's keys in a table named after it::

      vehicle = "rov1"
      [bus]
      connect = ["tcp/127.0.0.1:7447"]
      [vehicle_gateway]
      heartbeat_hz = 1.0

Persisted settings (the control-plane token, tuned rule sets) are written with
:func:`write_atomic` so a crash mid-write never leaves half a file.
"""

from __future__ import annotations

import dataclasses

import json
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class BusSettings(BaseModel):
    """How a process joins the Zenoh bus.

    The default is ``client`` mode to one router on loopback (the router that
    ``trepang up`` starts, or a zenohd). Multicast scouting is off unless asked
    for: Trepang never discovers peers by multicast on its own.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["client", "peer"] = "client"
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ROUTER_ENDPOINT],
                               description="Zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7447")
    listen: list[str] = Field(default_factory=list, description="Zenoh endpoints to listen on (peer mode)")
    multicast_scouting: bool = Field(default=False, description="never on in tests or the local launcher")
    connect_timeout_s: float = Field(default=5.0, gt=0.0)
    user: str | None = Field(default=None, description="user name this process authenticates with on a "
                             "locked-down bus (a service's is its name: vehicle_gateway)")
    password_file: Path | None = Field(default=None, description="file holding that user's password (a "
                                       "secret, e.g. /run/secrets/bus_vehicle_gateway); read when the "
                                       "session opens, never logged")
    tls_ca: Path | None = Field(default=None, description="CA certificate that verifies the router on "
                                "tls/HOST:PORT endpoints")

    @model_validator(mode="after")
    def _credentials_readable(self) -> "BusSettings":
        # Said when the settings are read, naming the variable, not as a refused session later.
        if (self.user is None) != (self.password_file is None):
            raise ValueError("TREPANG_BUS__USER and TREPANG_BUS__PASSWORD_FILE go together: give both "
                             "(the user name and the file of its password) or neither")
        if self.password_file is not None:
            self.password()
        if self.tls_ca is not None and not os.access(self.tls_ca, os.R_OK):
            raise ValueError(f"TREPANG_BUS__TLS_CA={self.tls_ca} cannot be read: give the CA certificate "
                             "(PEM) that signed the router's")
        return self

    def password(self) -> str | None:
        """The password in ``password_file``, or None without one. Kept out of every dump of
        the settings: only the file's name is a setting."""
        if self.password_file is None:
            return None
        return read_secret_file(self.password_file, f"TREPANG_BUS__PASSWORD_FILE={self.password_file}",
                                f"the password of bus user {self.user!r}")


def read_secret_file(path: Path, what: str, holds: str) -> str:
    """The secret a file holds (a password, a token: its first non-blank line, spaces
    stripped): a ValueError that names ``what`` (the setting or option) and says what the file
    ``holds`` when it cannot be read or is empty."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ValueError(f"{what} cannot be read ({exc.strerror}): it must hold {holds}") from None
    secret = text.strip().splitlines()[0].strip() if text.strip() else ""
    if not secret:
        raise ValueError(f"{what} is empty: it must hold {holds}")
    return secret


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "trepang"


_CONFIG_FILE_OVERRIDE: list[Path] = []


def set_config_file(path: Path | None) -> None:
    """Select the config file for settings created from now on (``--config``)."""
    _CONFIG_FILE_OVERRIDE.clear()
    if path is not None:
        _CONFIG_FILE_OVERRIDE.append(Path(path))


def config_file() -> Path | None:
    if _CONFIG_FILE_OVERRIDE:
        return _CONFIG_FILE_OVERRIDE[0]
    env = os.environ.get("TREPANG_CONFIG")
    return Path(env) if env else None


def load_config_file(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"config file {path} does not exist (set by --config or TREPANG_CONFIG)")
    text = path.read_text()
    if path.suffix.lower() == ".json":
        data = json.loads(text)
    else:
        data = tomllib.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a table/object at top level")
    return data


def load_tables(path: Path | None, tables: tuple[str, ...], what: str = "config") -> dict[str, dict[str, Any]]:
    """The named tables of a TOML or JSON file (each {} when absent; all {} for no file); a
    missing file or a table not in ``tables`` is an error that names the file (training configs)."""
    if path is None:
        return {name: {} for name in tables}
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    data = load_config_file(path)
    unknown = set(data) - set(tables)
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)} (expected {', '.join(f'[{t}]' for t in tables)})")
    return {name: dict(data.get(name, {})) for name in tables}


def config_from_dict(cls, data: dict, what: str):
    """A config dataclass from a dict (a table of :func:`load_tables`, a checkpoint's config),
    refusing keys it does not have: a typo in a TOML file must fail, not be ignored."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown {what} config keys {sorted(unknown)}; known: {sorted(known)}")
    return cls(**data)


class _ConfigFileSource(PydanticBaseSettingsSource):
    def __init__(self, settings_cls: type[BaseSettings]) -> None:
        super().__init__(settings_cls)
        path = config_file()
        self._data = load_config_file(path) if path else {}

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:  # pragma: no cover
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        service = getattr(self.settings_cls, "SERVICE_NAME", "")
        common = {k: v for k, v in self._data.items() if k in ServiceSettings.model_fields}
        own = self._data.get(service, {}) if service else {}
        if not isinstance(own, dict):
            raise ValueError(f"[{service}] in the config file must be a table")
        merged = {**common, **own}
        return {k: v for k, v in merged.items() if k in self.settings_cls.model_fields}


def _shared(name: str, *args: Any, **kwargs: Any) -> Any:
    env = f"TREPANG_{name.upper()}"
    return Field(*args, validation_alias=AliasChoices(env, name), **kwargs)


class ServiceSettings(BaseSettings):
    """Settings every process has. A service subclasses it, sets ``SERVICE_NAME``
    and adds its own fields (read from ``TREPANG_<SERVICE_NAME>_<FIELD>``)."""

    SERVICE_NAME: ClassVar[str] = ""

    model_config = SettingsConfigDict(env_prefix="TREPANG_", env_nested_delimiter="__",
                                      extra="ignore", populate_by_name=True)

    vehicle: str = _shared("vehicle", "rov1", description="vehicle id, the second chunk of every key")
    bus: BusSettings = _shared("bus", default_factory=BusSettings, description="Zenoh session")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = _shared("log_level", "INFO")
    state_dir: Path = _shared("state_dir", default_factory=default_state_dir,
                              description="where tokens and learned state are kept")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("SERVICE_NAME")
        if name:
            cls.model_config = {**cls.model_config, "env_prefix": f"TREPANG_{name.upper()}_"}

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return (init_settings, env_settings, _ConfigFileSource(settings_cls))

    @classmethod
    def env_name(cls, field_name: str) -> str:
        if field_name in ServiceSettings.model_fields:
            return f"TREPANG_{field_name.upper()}"
        return f"{cls.model_config.get('env_prefix', 'TREPANG_')}{field_name.upper()}"


def write_atomic(path: Path, data: bytes | str, mode: int = 0o644) -> None:
    """Write a file so readers see the old or the new content, never half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class VersionedSettings(BaseModel):
    """A persisted settings document (BlueOS style): versioned, written atomically.

    Subclasses set ``VERSION`` and may override :meth:`migrate` to upgrade an
    older document; a newer one is refused rather than misread.
    """

    VERSION: ClassVar[int] = 1
    version: int = 1

    @classmethod
    def migrate(cls, data: dict[str, Any]) -> dict[str, Any]:
        return data

    @classmethod
    def load(cls, path: Path):
        data = json.loads(Path(path).read_text())
        version = int(data.get("version", 1))
        if version > cls.VERSION:
            raise ValueError(f"{path} is settings version {version}; this Trepang knows up to {cls.VERSION}")
        if version < cls.VERSION:
            data = cls.migrate(data)
        data["version"] = cls.VERSION
        return cls.model_validate(data)

    def save(self, path: Path, mode: int = 0o644) -> None:
        self.version = self.VERSION
        write_atomic(path, self.model_dump_json(indent=2), mode)
