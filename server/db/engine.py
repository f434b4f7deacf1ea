"""Engines, sessions and schema upgrades for SQLite and PostgreSQL."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

logger = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"

#: The PostgreSQL advisory lock key that serialises schema upgrades across processes: the ASCII
#: bytes of "riso-mig" as a big-endian signed 64-bit integer (0x7269736F2D6D6967). Fixed and our
#: own; the station locks (server/station_lock.py) use hashes of names in the same key space,
#: which a fixed key meets with negligible odds. Advisory locks are per database, so upgrades in
#: different schemas of one database also wait for each other (harmless: each is short).
MIGRATION_LOCK_KEY = 0x7269736F2D6D6967


def make_engine(url: str | sa.URL, *, schema: str | None = None, **kwargs: Any) -> sa.Engine:
    """Creates an engine configured for this application's use of the database.

    SQLite gets WAL journaling (readers do not block the sample writer), ``synchronous=NORMAL``
    (durable across process crashes, fast enough for 100 Hz logging), enforced foreign keys,
    connections usable from any thread, and SQLAlchemy's recipe that lets SQLAlchemy rather than
    the ``sqlite3`` module emit BEGIN, so that SAVEPOINTs and transactional DDL work. The parent
    directory of a SQLite file is created. PostgreSQL gets ``pool_pre_ping`` so that a restarted
    server does not hand out dead connections.

    Args:
        url: SQLAlchemy URL.
        schema: PostgreSQL only: put this schema first on ``search_path`` for every connection
            (tests and benchmarks use a throwaway schema). Must already exist to be used.
        **kwargs: Passed to :func:`sqlalchemy.create_engine`.

    Returns:
        The engine.

    Raises:
        ValueError: If ``schema`` is given for a database other than PostgreSQL.
    """
    sa_url = make_url(url)
    if sa_url.get_backend_name() == "sqlite":
        if schema is not None:
            raise ValueError("schema= is only supported on PostgreSQL")
        return _make_sqlite_engine(sa_url, **kwargs)
    if schema is not None:
        if sa_url.get_backend_name() != "postgresql":
            raise ValueError("schema= is only supported on PostgreSQL")
        connect_args = dict(kwargs.pop("connect_args", {}))
        connect_args["options"] = f"-csearch_path={schema}"
        kwargs["connect_args"] = connect_args
    kwargs.setdefault("pool_pre_ping", True)
    if sa_url.get_backend_name() == "postgresql":
        # A database host that vanishes from the network must fail fast (the writer then spools)
        # rather than hang each attempt for the TCP timeout.
        connect_args = dict(kwargs.pop("connect_args", {}))
        connect_args.setdefault("connect_timeout", 3)
        kwargs["connect_args"] = connect_args
    return sa.create_engine(sa_url, **kwargs)


def _make_sqlite_engine(url: sa.URL, **kwargs: Any) -> sa.Engine:
    database = url.database
    if database and database != ":memory:" and not database.startswith("file:"):
        Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    connect_args = dict(kwargs.pop("connect_args", {}))
    # The sample writer thread and the request threads share the pool.
    connect_args.setdefault("check_same_thread", False)
    engine = sa.create_engine(url, connect_args=connect_args, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # isolation_level=None stops pysqlite from issuing its own BEGIN/COMMIT; SQLAlchemy's
        # "begin" hook below starts transactions instead (SQLAlchemy's documented recipe).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            # Wait for a concurrent writer instead of failing at once with "database is locked".
            cursor.execute("PRAGMA busy_timeout=5000")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: sa.Connection) -> None:
        # A transaction that reads and then writes must take the write lock up front: a
        # deferred one that read before another thread committed cannot upgrade its snapshot
        # and fails at once with "database is locked", whatever busy_timeout says. Writers ask
        # for that with the execution option ``sqlite_begin="IMMEDIATE"`` (see writing_engine).
        mode = connection.get_execution_options().get("sqlite_begin", "")
        connection.exec_driver_sql("BEGIN IMMEDIATE" if mode == "IMMEDIATE" else "BEGIN")

    return engine


def writing_engine(engine: sa.Engine) -> sa.Engine:
    """The same engine (and pool) for transactions that will write: on SQLite they begin
    IMMEDIATE, so a read-then-write transaction never fails on a stale snapshot."""
    if engine.dialect.name != "sqlite":
        return engine
    return engine.execution_options(sqlite_begin="IMMEDIATE")


def make_session_factory(engine: sa.Engine) -> sessionmaker[Session]:
    """Returns a session factory bound to ``engine``.

    ``expire_on_commit=False`` so that objects returned from a request handler after commit can
    still be serialised without another round trip.
    """
    return sessionmaker(bind=engine, expire_on_commit=False)


def alembic_config(url: str | sa.URL | None = None) -> Config:
    """Builds an Alembic configuration in code, pointing at the repository's ``migrations/``.

    Args:
        url: Database URL for ``sqlalchemy.url``; when ``None``, ``migrations/env.py`` falls back
            to ``Settings.resolved_database_url()``.

    Returns:
        The configuration (no ``alembic.ini`` is read).
    """
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        rendered = url.render_as_string(hide_password=False) if isinstance(url, sa.URL) else url
        # ConfigParser interpolation treats % specially (URL-encoded passwords contain it).
        config.set_main_option("sqlalchemy.url", rendered.replace("%", "%%"))
    return config


def lock_migrations(connection: sa.Connection) -> None:
    """On PostgreSQL, waits for and takes the migration lock for the rest of the transaction.

    Stations that share one database start at the same moment (a lab powers up together); without
    this, two of them upgrading an empty database both find no ``alembic_version`` and both
    create the schema, and the loser fails with a duplicate table or a UniqueViolation on
    ``alembic_version``. A transaction-level lock is released by the commit or rollback that ends
    the upgrade (or by the database when the holder dies), so it can never be left behind. It
    must be taken before Alembic reads the schema: under READ COMMITTED (PostgreSQL's default,
    which make_engine keeps) every statement after the wait sees what the winner committed, so the
    waiter finds the schema at head and Alembic does nothing. SQLite needs nothing: one server
    owns a SQLite file, and its write lock already serialises writers.

    Args:
        connection: The connection the migrations will run on, inside the transaction they run in.
    """
    if connection.dialect.name != "postgresql":
        return
    key = {"key": MIGRATION_LOCK_KEY}
    if connection.scalar(sa.text("SELECT pg_try_advisory_xact_lock(:key)"), key):
        return
    # Say why start-up pauses: another station is upgrading (a large migration can take minutes).
    logger.info("another process is upgrading the database schema; waiting for it to finish")
    connection.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), key)


def upgrade_to_head(engine_or_url: sa.Engine | str | sa.URL, revision: str = "head") -> None:
    """Upgrades the database schema with Alembic, creating it in an empty database.

    On PostgreSQL, concurrent upgrades of one database (stations started together) run one after
    the other (:func:`lock_migrations`); the later ones find the schema upgraded and do nothing.

    Args:
        engine_or_url: An engine (its connection and settings such as a PostgreSQL ``schema=``
            are used) or a URL (an engine is made with :func:`make_engine` and disposed).
        revision: Target revision; ``"head"`` unless testing migrations.
    """
    if isinstance(engine_or_url, sa.Engine):
        engine = engine_or_url
        owned = False
    else:
        engine = make_engine(engine_or_url)
        owned = True
    try:
        config = alembic_config(engine.url)
        with engine.begin() as connection:
            lock_migrations(connection)
            # env.py runs the migrations on this connection instead of making its own engine.
            config.attributes["connection"] = connection
            command.upgrade(config, revision)
        logger.info("database schema at %s", revision)
    finally:
        if owned:
            engine.dispose()
