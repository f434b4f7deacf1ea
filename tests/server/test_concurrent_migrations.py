"""Stations started together on one empty PostgreSQL database: the schema is created once.

Each station upgrades the schema on start (``upgrade_to_head``) after taking only its own station
lock, so several stations powered up at the same moment upgrade one database concurrently. They
must run one after the other (an advisory lock in ``server.db.engine``): the first creates the
schema, the others wait, find it at head and do nothing, rather than failing on a duplicate
table or ``alembic_version`` row.
"""

from __future__ import annotations

import multiprocessing
import threading
import traceback
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import pytest
import sqlalchemy as sa
from alembic.script import ScriptDirectory

from server.db.engine import MIGRATION_LOCK_KEY, alembic_config, make_engine, upgrade_to_head
from server.db.models import Base

if TYPE_CHECKING:
    # Each station process imports this module; tests.server.conftest brings the controller and
    # its JIT along (seconds per process), so it is imported only where a test needs it.
    from tests.server.conftest import PostgresSchemas

pytestmark = pytest.mark.postgres

#: Stations started at once: without the lock, six failed every time on a loaded two-core machine
#: (four sometimes passed, one having finished before the others began).
STATIONS = 6
#: Bound on one station's start (spawning, importing, connecting, upgrading), well above it.
STATION_TIMEOUT_S = 120.0
#: How long an upgrade must stay blocked while another holds the migration lock.
BLOCKED_FOR_S = 1.5


@pytest.fixture
def empty_schema(pg_schemas: PostgresSchemas) -> Iterator[str]:
    """A fresh empty schema in the PostgreSQL test database, dropped after the test."""
    from tests.server.conftest import _postgres_unreachable_reason

    reason = _postgres_unreachable_reason()
    if reason is not None:
        pytest.skip(reason)
    schema = pg_schemas.create()
    try:
        yield schema
    finally:
        pg_schemas.drop(schema)


def _head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None
    return head


def _postgres_url() -> str:
    from tests.server.conftest import POSTGRES_URL

    return POSTGRES_URL


def _assert_at_head_once(schema: str) -> None:
    engine = make_engine(_postgres_url(), schema=schema)
    try:
        tables = set(sa.inspect(engine).get_table_names())
        assert tables == {*Base.metadata.tables, "alembic_version"}
        with engine.connect() as connection:
            versions = connection.scalars(sa.text("SELECT version_num FROM alembic_version")).all()
        assert versions == [_head_revision()]
    finally:
        engine.dispose()


def _station_start(url: str, schema: str, barrier: Any, results: Any) -> None:
    """One station's start in its own process: connect, wait for the others, upgrade."""
    engine = make_engine(url, schema=schema)
    try:
        # Connect before the barrier so that all upgrades begin within milliseconds.
        with engine.connect():
            pass
        barrier.wait(STATION_TIMEOUT_S)
        upgrade_to_head(engine)
        results.put(None)
    except BaseException:
        results.put(traceback.format_exc())
    finally:
        engine.dispose()


def test_stations_started_together_create_the_schema_once(empty_schema: str) -> None:
    url = _postgres_url()
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(STATIONS)
    results = ctx.Queue()
    processes = [
        ctx.Process(target=_station_start, args=(url, empty_schema, barrier, results))
        for _ in range(STATIONS)
    ]
    for process in processes:
        process.start()
    try:
        failures = [
            error for error in (results.get(timeout=STATION_TIMEOUT_S) for _ in processes) if error
        ]
    finally:
        for process in processes:
            process.join(timeout=STATION_TIMEOUT_S)
            if process.is_alive():
                process.kill()
                process.join()
    assert failures == [], f"{len(failures)} of {STATIONS} stations failed:\n" + "\n".join(failures)
    assert [process.exitcode for process in processes] == [0] * STATIONS
    _assert_at_head_once(empty_schema)


def test_an_upgrade_waits_while_another_holds_the_migration_lock(empty_schema: str) -> None:
    holder = make_engine(_postgres_url(), schema=empty_schema)
    engine = make_engine(_postgres_url(), schema=empty_schema)
    errors: list[BaseException] = []

    def upgrade() -> None:
        try:
            upgrade_to_head(engine)
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=upgrade, daemon=True)
    try:
        with holder.begin() as connection:
            connection.execute(
                sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY}
            )
            thread.start()
            thread.join(BLOCKED_FOR_S)
            assert thread.is_alive(), "the upgrade did not wait for the migration lock"
            assert sa.inspect(engine).get_table_names() == []
        # The holder's commit released the lock.
        thread.join(STATION_TIMEOUT_S)
        assert not thread.is_alive()
        assert errors == []
        _assert_at_head_once(empty_schema)
    finally:
        if thread.ident is not None:
            thread.join(STATION_TIMEOUT_S)
        engine.dispose()
        holder.dispose()
