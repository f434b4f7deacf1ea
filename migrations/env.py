"""Alembic environment: runs migrations for `server.db.models.Base.metadata`.

The URL comes from, in order: a connection handed over in ``config.attributes["connection"]``
(``server.db.engine.upgrade_to_head``), the config's ``sqlalchemy.url``, else the server's settings
(``RISO_DATABASE_URL`` or the SQLite file in ``RISO_DATA_DIR``).
"""

from __future__ import annotations

from logging.config import fileConfig

import sqlalchemy as sa
from alembic import context

from server.config import get_settings
from server.db.engine import lock_migrations, make_engine
from server.db.models import Base

config = context.config
if config.config_file_name is not None:
    # Only when run from the CLI with alembic.ini; keep the application's loggers working.
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def _configure(connection: sa.Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER most things; batch mode rebuilds the table instead.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )


def run_migrations_offline() -> None:
    """Emits SQL to stdout (`alembic upgrade head --sql`)."""
    url = config.get_main_option("sqlalchemy.url") or get_settings().resolved_database_url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Runs the migrations on a live connection."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    url = config.get_main_option("sqlalchemy.url") or get_settings().resolved_database_url()
    engine = make_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as new_connection:
            _configure(new_connection)
            with context.begin_transaction():
                # `alembic upgrade head` from a shell waits for a station that is upgrading too.
                lock_migrations(new_connection)
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
