"""The server's one settings object, read from `RISO_*` environment variables.

Tests override :func:`get_settings` (it is cached) through FastAPI's dependency overrides or by
calling ``get_settings.cache_clear()`` after changing the environment.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

SQLITE_FILE_NAME = "riso.sqlite3"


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
        viser_port: Port of the viser 3D view.
        viser_host: Interface the 3D view binds to (``RISO_VISER_HOST``), loopback by default.
        backend: ``"sim"`` (the simulator, the default) or ``"hardware"`` (the rig).
        rig: Path of the ``rig.toml`` describing the hardware, if any.
        loop_hz: Control loop rate in Hz.
        input_timeout_s: Operator input older than this is treated as zero input, in seconds.
    """

    model_config = SettingsConfigDict(env_prefix="RISO_", extra="ignore")

    database_url: str | None = None
    data_dir: Path = Field(default_factory=lambda: Path("./data").resolve())
    admin_token: str | None = None
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    # The 3D view has no authentication of its own: loopback unless a container needs it
    # published (and then only to the host's loopback, see docker-compose.yml).
    viser_host: str = "127.0.0.1"
    backend: Literal["sim", "hardware"] = "sim"
    rig: Path | None = None
    loop_hz: float = Field(default=100.0, gt=0)
    input_timeout_s: float = Field(default=0.25, gt=0)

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
            data directory is not created here; ``server.db.make_engine`` does that for SQLite.
        """
        if self.database_url is not None:
            return self.database_url
        return f"sqlite:///{self.data_dir / SQLITE_FILE_NAME}"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Returns the process-wide settings, read from the environment on first call."""
    return Settings()
