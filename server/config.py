"""The server's one settings object, read from `RISO_*` environment variables.

Tests override :func:`get_settings` (it is cached) through FastAPI's dependency overrides or by
calling ``get_settings.cache_clear()`` after changing the environment.
"""

from __future__ import annotations

import re
import socket
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

SQLITE_FILE_NAME = "riso.sqlite3"
#: A station name: what a lab would write on the rig's label (it keys the station's locks).
STATION_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class Settings(BaseSettings):
    """Configuration of `riso serve`, from the environment (prefix ``RISO_``).

    Attributes:
        database_url: SQLAlchemy URL (``RISO_DATABASE_URL``), e.g.
            ``postgresql+psycopg://user@host/db``. ``None`` selects the SQLite file
            ``riso.sqlite3`` in :attr:`data_dir`.
        data_dir: Directory for the SQLite database, the generated admin token and other files
            (``RISO_DATA_DIR``); resolved to an absolute path.
        admin_token: Bearer token for the REST API (``RISO_ADMIN_TOKEN``); when unset one is
            generated on first start and kept in :attr:`data_dir` (see ``server.security``).
        host: Interface the HTTP server binds to.
        port: HTTP port of the console and the API.
        view_port: Port of the 3D view's own origin (``RISO_VIEW_PORT``): a second listener of
            this server, on :attr:`host`, that serves only the view the console and the
            dashboard frame (``server.viewer.origin``: another origin renders in another
            browser process, so the view cannot starve the console's input).
        viser_port: Port of the viser 3D view's own process, on loopback; only this server's
            proxy reaches it.
        viser_host: Interface the 3D view binds to (``RISO_VISER_HOST``), loopback by default.
        backend: ``"sim"`` (the simulator, the default) or ``"hardware"`` (the rig).
        rig: Path of the ``rig.toml`` describing the hardware, if any.
        loop_hz: Control loop rate in Hz.
        input_timeout_s: Operator input older than this is treated as zero input, in seconds.
        station: The station's name (``RISO_STATION``): one rig or simulator, held by one process
            at a time. ``None`` derives ``<backend>-<host name>`` (see :meth:`station_name`).
        spool_dir: Where samples go while the database cannot take them (``RISO_SPOOL_DIR``);
            ``None`` is ``data_dir/spool``. On its own filesystem it survives a full data disk.
        max_body_bytes: Largest request body accepted; a larger one gets 413 before it is read.
        max_sockets_per_run: Operator WebSockets one run may have open at once (tabs, viewers).
        allowed_origins: Extra ``Origin`` values the operator WebSocket accepts besides the
            server's own (``RISO_ALLOWED_ORIGINS``, comma-separated).
    """

    model_config = SettingsConfigDict(env_prefix="RISO_", extra="ignore")

    database_url: str | None = None
    data_dir: Path = Field(default_factory=lambda: Path("./data").resolve())
    admin_token: str | None = None
    host: str = "127.0.0.1"
    port: int = 8000
    view_port: int = Field(default=8001, ge=1, le=65535)
    viser_port: int = 8080
    # viser has no authentication of its own: loopback, reached only through this server's
    # proxy (a non-loopback interface needs --allow-lan, and sockets still need its secret).
    viser_host: str = "127.0.0.1"
    backend: Literal["sim", "hardware"] = "sim"
    rig: Path | None = None
    loop_hz: float = Field(default=100.0, gt=0)
    input_timeout_s: float = Field(default=0.25, gt=0)
    station: str | None = None
    spool_dir: Path | None = None
    # Ours: the largest body the API takes is a study or trial note, far below 1 MiB.
    max_body_bytes: int = Field(default=1_048_576, gt=0)
    # Ours: a console, a spare tab and a few observers; 200 sockets starved the state feed.
    max_sockets_per_run: int = Field(default=8, gt=0)
    allowed_origins: str = ""

    @field_validator("station")
    @classmethod
    def _valid_station(cls, value: str | None) -> str | None:
        if not value:
            return None
        if not STATION_NAME.match(value):
            raise ValueError(
                "RISO_STATION must be 1-64 letters, digits, '.', '_' or '-', starting with a "
                f"letter or digit; got {value!r}"
            )
        return value

    @field_validator("spool_dir")
    @classmethod
    def _resolve_spool_dir(cls, value: Path | None) -> Path | None:
        return None if value is None else value.expanduser().resolve()

    @field_validator("data_dir")
    @classmethod
    def _resolve_data_dir(cls, value: Path) -> Path:
        # Resolved once so that a later chdir cannot move the database or the token file.
        return value.expanduser().resolve()

    @field_validator("database_url", "admin_token")
    @classmethod
    def _empty_is_unset(cls, value: str | None) -> str | None:
        # `RISO_DATABASE_URL=` in a shell or compose file means "not set", not "empty URL".
        return value or None

    def resolved_database_url(self) -> str:
        """Returns the SQLAlchemy URL to connect to.

        Returns:
            :attr:`database_url` when set, else a SQLite URL for ``data_dir/riso.sqlite3``. The
            data directory is not created here; ``server.db.engine.make_engine`` does that for
            SQLite.
        """
        if self.database_url is not None:
            return self.database_url
        return f"sqlite:///{self.data_dir / SQLITE_FILE_NAME}"

    def station_name(self) -> str:
        """The station's name: ``RISO_STATION``, else ``<backend>-<host name>``.

        The default names the machine, so that two simulators on two PCs sharing one PostgreSQL
        are two stations without any setting; two servers on one PC need ``RISO_STATION``.
        """
        if self.station is not None:
            return self.station
        host = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()) or "localhost"
        return f"{self.backend}-{host}"[:64]

    def resolved_spool_dir(self) -> Path:
        """Where the sample spool lives: :attr:`spool_dir`, else ``data_dir/spool``."""
        return self.spool_dir if self.spool_dir is not None else self.data_dir / "spool"

    def extra_origins(self) -> frozenset[str]:
        """The :attr:`allowed_origins` as a set of ``scheme://host[:port]`` strings."""
        return frozenset(
            o.strip().rstrip("/") for o in self.allowed_origins.split(",") if o.strip()
        )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Returns the process-wide settings, read from the environment on first call."""
    return Settings()
