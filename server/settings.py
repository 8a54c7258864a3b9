"""The server's one settings object, read at the edge (environment ``COILPILOT_*`` or the
command line), never inside ``control/``.

Every field is validated when the settings are built; a bad value is refused with a message
that names the variable and what is allowed (pydantic's validation error, re-raised as
:class:`control.errors.InvalidInput` by :func:`load_settings`).
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from control.errors import InvalidInput
from server.backends import ROBOT_FORMS, TRACKER_FORMS, parse_robot, parse_tracker

DEFAULT_DATA_DIR = Path("~/.local/share/coilpilot")
"""Where the SQLite database and exports live unless ``COILPILOT_DATA_DIR`` says otherwise."""


class Settings(BaseSettings):
    """CoilPilot's configuration (environment variables ``COILPILOT_<FIELD>``).

    Attributes:
        data_dir: directory of the SQLite database and exports (created on start).
        database_url: SQLAlchemy URL; empty = ``sqlite:///<data_dir>/coilpilot.db``. PostgreSQL:
            ``postgresql+psycopg://user:password@host/db``.
        robot: ``auto`` (the default: ``ur-emulator`` where the kernel can hold the 2 ms loop
            through ur_rtde, else ``twin``; server.backends.resolve_robot), ``twin`` (the
            twin in the worker process), ``ur-emulator[:<127.x.y.z>]`` (the twin behind the
            UR controller emulator, driven through ur_rtde like a real UR) or ``ur:<host>``
            (a UR5e; deployments must set it).
        tracker: ``twin``, ``openigtlink:<host>:<port>`` or ``ndi:<host>``.
        host, port: where the console listens (loopback by default: put a TLS reverse proxy in
            front to serve a network).
        viser_port: the 3D view's own port, bound to 127.0.0.1 only (proxied by the server).
        live_rate_hz: telemetry rate of the live stream per client [Hz], 1-60.
        worker_ready_timeout_s: how long to wait for the controller worker to start [s].
        admin_password: the first administrator's password (used only when the database has
            no user; otherwise one is generated and printed once). Never logged.
        trusted_proxies: comma-separated addresses or networks of the reverse proxies whose
            ``X-Forwarded-For`` / ``X-Forwarded-Proto`` are believed (uvicorn's
            ``forwarded_allow_ips``); the client address of anyone else is the peer's.
        installation_file: the site's installation TOML (coil, marker and stylus geometry,
            docs/installation.md); required with a real robot, optional on the twin.
    """

    model_config = SettingsConfigDict(env_prefix="COILPILOT_", extra="ignore")

    data_dir: Path = DEFAULT_DATA_DIR
    database_url: str = ""
    robot: str = "auto"
    tracker: str = "twin"
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    viser_port: int = Field(default=8080, ge=1, le=65535)
    live_rate_hz: float = Field(default=30.0, ge=1.0, le=60.0)
    worker_ready_timeout_s: float = Field(default=60.0, gt=0.0, le=600.0)
    admin_password: SecretStr | None = None
    installation_file: Path | None = None
    trusted_proxies: str = "127.0.0.1,::1"

    @field_validator("robot")
    @classmethod
    def _robot(cls, value: str) -> str:
        try:
            parse_robot(value)
        except InvalidInput as exc:
            raise ValueError(f"{exc} (allowed: {ROBOT_FORMS})") from None
        return value.strip()

    @field_validator("tracker")
    @classmethod
    def _tracker(cls, value: str) -> str:
        try:
            parse_tracker(value)
        except InvalidInput as exc:
            raise ValueError(f"{exc} (allowed: {TRACKER_FORMS})") from None
        return value.strip()

    @field_validator("trusted_proxies")
    @classmethod
    def _proxies(cls, value: str) -> str:
        items = [item.strip() for item in value.split(",") if item.strip()]
        try:
            for item in items:
                ipaddress.ip_network(item, strict=False)
        except ValueError:
            raise ValueError(
                "must be comma-separated IP addresses or networks (e.g. 172.30.250.2 or "
                f"10.0.0.0/24), got {value!r}"
            ) from None
        return ",".join(items)

    @field_validator("database_url")
    @classmethod
    def _database(cls, value: str) -> str:
        value = value.strip()
        if value and not value.startswith(("sqlite:///", "postgresql+psycopg://")):
            raise ValueError(
                "must be empty (SQLite in the data directory), sqlite:///<file> or "
                "postgresql+psycopg://<user>:<password>@<host>/<database>"
            )
        return value

    @property
    def resolved_data_dir(self) -> Path:
        """The data directory with ``~`` expanded."""
        return self.data_dir.expanduser()

    @property
    def resolved_database_url(self) -> str:
        """The database URL in force (the SQLite default filled in)."""
        return self.database_url or f"sqlite:///{self.resolved_data_dir / 'coilpilot.db'}"


def load_settings(**overrides: Any) -> Settings:
    """Settings from the environment with ``overrides`` (the command line's options) on top.

    Raises:
        InvalidInput: a value is not allowed (the message names the variable and why).
    """
    given = {key: value for key, value in overrides.items() if value is not None}
    try:
        return Settings(**given)
    except ValidationError as exc:
        problems = "; ".join(
            f"COILPILOT_{'_'.join(str(p) for p in error['loc']).upper()}: {error['msg']}"
            for error in exc.errors()
        )
        raise InvalidInput(f"invalid settings: {problems}") from None
