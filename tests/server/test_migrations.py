"""Migrations: an empty database upgrades to head and then matches the models exactly."""

from __future__ import annotations

import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from server.db import alembic_config, upgrade_to_head
from server.models import Base


def _differences(engine: sa.Engine) -> list[object]:
    with engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        return list(compare_metadata(context, Base.metadata))


def test_empty_database_upgrades_to_head_with_nothing_left_to_autogenerate(
    empty_engine: sa.Engine,
) -> None:
    assert sa.inspect(empty_engine).get_table_names() == []

    upgrade_to_head(empty_engine)

    tables = set(sa.inspect(empty_engine).get_table_names())
    assert tables == {*Base.metadata.tables, "alembic_version"}
    with empty_engine.connect() as connection:
        assert connection.scalar(sa.text("SELECT version_num FROM alembic_version")) == "0001"
    assert _differences(empty_engine) == []


def test_upgrade_is_idempotent_and_downgrade_to_base_empties_the_database(
    empty_engine: sa.Engine,
) -> None:
    upgrade_to_head(empty_engine)
    upgrade_to_head(empty_engine)  # a server restart runs it again: must be a no-op

    config = alembic_config(empty_engine.url)
    with empty_engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "base")
    assert set(sa.inspect(empty_engine).get_table_names()) <= {"alembic_version"}
    upgrade_to_head(empty_engine)
    assert _differences(empty_engine) == []


def test_sqlite_engine_uses_wal_and_enforces_foreign_keys(empty_engine: sa.Engine) -> None:
    if empty_engine.dialect.name != "sqlite":
        return
    with empty_engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
