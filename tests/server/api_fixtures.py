"""A whole server (context, app, client) on SQLite or on the real PostgreSQL, for API tests.

The server is built with ``build_context`` exactly as ``riso serve`` builds it, from a ``Settings``
whose database URL is a SQLite file in a temporary directory, or on PostgreSQL the ``test``
database with a throwaway schema first on ``search_path`` (dropped at the end). Unlike the
rolled-back sessions of ``conftest.py``, these tests need committed data: the server's own threads
(sample writer, database worker, exports) read and write on their own connections.
"""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from server.config import Settings
from server.context import ServerContext, build_context
from tests.server.conftest import POSTGRES_URL

ADMIN_TOKEN = "test-admin-token-" + "x" * 16
AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


@contextlib.contextmanager
def server_context(
    kind: str, data_dir: Path, *, start_loop: bool = True
) -> Iterator[ServerContext]:
    """A running server context on ``kind`` ("sqlite" or "postgresql"); closed and removed after.

    Args:
        kind: The database kind.
        data_dir: The server's data directory (the SQLite file goes here).
        start_loop: Start the 100 Hz control loop thread.
    """
    if kind == "sqlite":
        settings = Settings(database_url=None, data_dir=data_dir, admin_token=ADMIN_TOKEN)
        ctx = build_context(settings, start_loop=start_loop)
        try:
            yield ctx
        finally:
            ctx.close()
        return
    schema = f"riso_api_{secrets.token_hex(4)}"
    admin = sa.create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
        # libpq's `options` puts the schema first on search_path for every connection the server
        # makes, so the server runs unchanged from a plain RISO_DATABASE_URL.
        url = make_url(POSTGRES_URL).update_query_dict({"options": f"-csearch_path={schema}"})
        settings = Settings(
            database_url=url.render_as_string(hide_password=False),
            data_dir=data_dir,
            admin_token=ADMIN_TOKEN,
        )
        ctx = build_context(settings, start_loop=start_loop)
        try:
            yield ctx
        finally:
            ctx.close()
    finally:
        with admin.connect() as connection:
            connection.exec_driver_sql(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        admin.dispose()


@contextlib.contextmanager
def served_client(
    kind: str, data_dir: Path, *, start_loop: bool = True
) -> Iterator[tuple[TestClient, ServerContext]]:
    """A :func:`server_context` with its app behind a ``TestClient``; server errors come back as
    500 responses, as a browser sees them, not as exceptions in the test."""
    from server.app import create_app

    with server_context(kind, data_dir, start_loop=start_loop) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with TestClient(app, raise_server_exceptions=False) as client:
            yield client, ctx
