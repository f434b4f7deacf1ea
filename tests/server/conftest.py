"""Database fixtures, each test run on SQLite (a temporary file) and on the real PostgreSQL.

PostgreSQL tests use a throwaway schema ``riso_test_<random>`` in the ``test`` database (or the
one in ``RISO_TEST_POSTGRES_URL``), dropped at the end, so that they never touch other data.
Tests that write through a session run inside a transaction rolled back at their end
(SQLAlchemy's "joining a Session into an external transaction" recipe).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.db.engine import make_engine, make_session_factory, upgrade_to_head
from server.db.models import Study
from tests.server.helpers import add_study_tree

POSTGRES_URL = os.environ.get(
    "RISO_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _postgres_unreachable_reason() -> str | None:
    engine = sa.create_engine(POSTGRES_URL, connect_args={"connect_timeout": 3})
    try:
        with engine.connect():
            return None
    except sa.exc.OperationalError as exc:
        first_line = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        return f"PostgreSQL at {POSTGRES_URL} is not reachable: {first_line}"
    finally:
        engine.dispose()


@dataclass
class PostgresSchemas:
    """Creates and drops throwaway schemas in the PostgreSQL test database."""

    admin: sa.Engine

    def create(self) -> str:
        name = f"riso_test_{secrets.token_hex(4)}"
        with self.admin.connect() as connection:
            connection.exec_driver_sql(f'CREATE SCHEMA "{name}"')
        return name

    def drop(self, name: str) -> None:
        with self.admin.connect() as connection:
            connection.exec_driver_sql(f'DROP SCHEMA IF EXISTS "{name}" CASCADE')


@pytest.fixture(
    scope="session", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]
)
def backend(request: pytest.FixtureRequest) -> str:
    """The database kind under test; PostgreSQL tests skip if the server is down.

    The PostgreSQL case carries the ``postgres`` marker (``pytest -m postgres`` selects it).
    """
    name: str = request.param
    if name == "postgresql":
        reason = _postgres_unreachable_reason()
        if reason is not None:
            pytest.skip(reason)
    return name


@pytest.fixture(scope="session")
def pg_schemas() -> Iterator[PostgresSchemas]:
    admin = sa.create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    yield PostgresSchemas(admin)
    admin.dispose()


@pytest.fixture
def empty_engine(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> Iterator[sa.Engine]:
    """An engine on an empty database (no tables), removed after the test."""
    if backend == "sqlite":
        engine = make_engine(f"sqlite:///{tmp_path / 'empty.sqlite3'}")
        yield engine
        engine.dispose()
        return
    schemas: PostgresSchemas = request.getfixturevalue("pg_schemas")
    schema = schemas.create()
    engine = make_engine(POSTGRES_URL, schema=schema)
    try:
        yield engine
    finally:
        engine.dispose()
        schemas.drop(schema)


@pytest.fixture(scope="session")
def engine(
    backend: str, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> Iterator[sa.Engine]:
    """An engine on a database migrated to head, shared by the test session."""
    if backend == "sqlite":
        path = tmp_path_factory.mktemp("db") / "riso.sqlite3"
        sqlite_engine = make_engine(f"sqlite:///{path}")
        upgrade_to_head(sqlite_engine)
        yield sqlite_engine
        sqlite_engine.dispose()
        return
    schemas: PostgresSchemas = request.getfixturevalue("pg_schemas")
    schema = schemas.create()
    pg_engine = make_engine(POSTGRES_URL, schema=schema)
    try:
        upgrade_to_head(pg_engine)
        yield pg_engine
    finally:
        pg_engine.dispose()
        schemas.drop(schema)


@pytest.fixture
def session(engine: sa.Engine) -> Iterator[Session]:
    """A session whose work is rolled back at the end of the test.

    ``session.commit()`` inside the test only releases a SAVEPOINT; the outer transaction is
    rolled back afterwards.
    """
    connection = engine.connect()
    transaction = connection.begin()
    db_session = Session(bind=connection, join_transaction_mode="create_savepoint")
    try:
        yield db_session
    finally:
        db_session.close()
        transaction.rollback()
        connection.close()


@pytest.fixture
def committed_run(engine: sa.Engine) -> Iterator[int]:
    """A committed run (for the sample writer, whose thread uses its own connections).

    Deleted with its study, samples included (ON DELETE CASCADE), after the test.
    """
    factory = make_session_factory(engine)
    with factory() as db_session, db_session.begin():
        tree = add_study_tree(db_session)
        study_id, run_id = tree.study.id, tree.runs[0].id
    yield run_id
    with factory() as db_session, db_session.begin():
        db_session.delete(db_session.get_one(Study, study_id))
