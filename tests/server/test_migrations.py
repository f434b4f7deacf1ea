"""Migrations: an empty database upgrades to head and then matches the models exactly."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy.orm import Session

from server.db.engine import alembic_config, make_engine, upgrade_to_head
from server.db.export import export_rows
from server.db.models import Base, Sample
from server.db.sample_writer import SAMPLE_COLUMNS
from tests.server.helpers import add_study_tree, sample_row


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
        assert connection.scalar(sa.text("SELECT version_num FROM alembic_version")) == "0004"
    assert _differences(empty_engine) == []


def test_a_database_at_0001_upgrades_with_its_studies_kept_and_provenance_null(
    empty_engine: sa.Engine,
) -> None:
    config = alembic_config(empty_engine.url)
    with empty_engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, "0001")
        connection.execute(
            sa.text(
                "INSERT INTO studies (name, protocol, protocol_spec, created_at) "
                "VALUES ('old', 'riso-2023', '{}', CURRENT_TIMESTAMP)"
            )
        )
    upgrade_to_head(empty_engine)
    with empty_engine.connect() as connection:
        rows = connection.execute(sa.text("SELECT name, provenance FROM studies")).all()
    assert [tuple(r) for r in rows] == [("old", None)]
    assert _differences(empty_engine) == []


def test_samples_at_0003_upgrade_with_no_setpoint_and_new_samples_store_it(
    empty_engine: sa.Engine,
) -> None:
    config = alembic_config(empty_engine.url)
    with empty_engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, "0003")
        # Runs are unchanged since 0003; a sample then had every column but the setpoint.
        with Session(bind=connection) as session:
            tree = add_study_tree(session)
            study_id, run_id = tree.study.id, tree.runs[0].id
        old = sample_row(run_id, 0)
        connection.execute(
            sa.insert(Sample.__table__),
            [{n: getattr(old, n) for n in SAMPLE_COLUMNS if n != "pressure_setpoint_psi"}],
        )
    upgrade_to_head(empty_engine)
    assert _differences(empty_engine) == []
    new = sample_row(run_id, 1)
    with empty_engine.begin() as connection:
        connection.execute(
            sa.insert(Sample.__table__), [{n: getattr(new, n) for n in SAMPLE_COLUMNS}]
        )
        rows = connection.execute(
            sa.text("SELECT tick, pressure_psi, pressure_setpoint_psi FROM samples ORDER BY tick")
        ).all()
    assert [tuple(r) for r in rows] == [(0, 2.25, None), (1, 2.25, new.pressure_setpoint_psi)]
    # The old sample exports with its setpoint empty, the new one with it rounded to 0.01 psi.
    exported = list(export_rows(empty_engine, study_id=study_id, kind="samples"))
    assert [r["pressure_setpoint_psi"] for r in exported] == [None, -4.01]

    with empty_engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "0003")
    columns = {c["name"] for c in sa.inspect(empty_engine).get_columns("samples")}
    assert "pressure_setpoint_psi" not in columns and "pressure_psi" in columns
    with empty_engine.connect() as connection:
        assert connection.scalar(sa.text("SELECT count(*) FROM samples")) == 2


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


def test_sqlite_engine_uses_wal_and_enforces_foreign_keys(tmp_path: Path) -> None:
    # SQLite only: its own engine, not the fixture run on both databases (a PostgreSQL run
    # would pass having checked nothing).
    engine = make_engine(f"sqlite:///{tmp_path / 'pragmas.sqlite3'}")
    try:
        with engine.connect() as connection:
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
    finally:
        engine.dispose()
