"""One process per station: exclusive locks on the data directory and the spool directory, and a
lock keyed by the station's name in its database (on PostgreSQL a session advisory lock; on
SQLite a lock file beside the database file).

All are taken before the server touches any data (no migration, no token file, no "mark the
runs interrupted"), so a second ``riso serve`` for a station that is already served, or for a
directory another server uses, refuses to start and changes nothing. All are released by the
operating system or the database when the holder dies, even by ``kill -9``: a crashed station can
be started again at once.

The station's lock in the database also tells whether *another* station is served right now
(:func:`hold_if_unserved`): a run left ``running`` by a station that no server serves any more
(it crashed, and came back under another name) can then be marked interrupted by whoever
starts next, instead of staying ``running`` for ever.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import socket
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.config import STATION_NAME

log = logging.getLogger(__name__)

LOCK_FILE_NAME = "station.lock"
#: In the spool directory, wherever it is (inside the data directory or not): two servers must
#: never spill into, and replay from, one directory.
SPOOL_LOCK_FILE_NAME = "spool.lock"


class StationBusy(RuntimeError):
    """The station (or its data directory) is held by another process; the message names it."""


@dataclass
class StationLock:
    """The locks one server holds for its station until :meth:`release`.

    Attributes:
        station: The station's name.
        fds: Open lock files (data directory, spool directory, and on SQLite the station's file
            beside the database).
        pg_connection: The PostgreSQL connection that owns the advisory lock (a session lock
            lives as long as its connection), or ``None`` on SQLite.
    """

    station: str
    fds: list[int]
    pg_connection: sa.Connection | None = None

    def release(self) -> None:
        if self.pg_connection is not None:
            with contextlib.suppress(Exception):
                # Closed for real, not handed back to the engine's pool: the session lock lives
                # as long as its database connection, and a pooled one would keep the station
                # held for as long as this process lives.
                self.pg_connection.invalidate()
            with contextlib.suppress(Exception):
                self.pg_connection.close()
            self.pg_connection = None
        for fd in self.fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self.fds = []


def private_dir(path: Path) -> None:
    """Creates ``path`` (and parents) and makes it 0700: participant data is for this user only."""
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    with contextlib.suppress(PermissionError):
        if path.stat().st_mode & 0o077:
            path.chmod(0o700)


def _holder_text(station: str) -> str:
    return json.dumps(
        {"pid": os.getpid(), "host": socket.gethostname(), "station": station, "since": time.time()}
    )


def _describe(raw: str) -> str:
    try:
        data = json.loads(raw)
        return f"riso pid {data['pid']} on host {data['host']} (station {data['station']!r})"
    except (ValueError, KeyError, TypeError):
        return "another process (no holder recorded)"


def _lock_file(path: Path, station: str, refusal: Callable[[str], str]) -> int:
    """Takes the exclusive lock on ``path`` (made 0600 if missing) and writes this process into
    it as the holder; returns its descriptor.

    Raises:
        StationBusy: ``refusal(<the holder, described>)`` when another process holds it.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        os.close(fd)
        raise StationBusy(refusal(_describe(holder))) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, _holder_text(station).encode(), 0)
    return fd


# Per role of a directory: its lock file's name, and what to do instead when it is taken.
_DIRECTORY_LOCKS: dict[str, tuple[str, str]] = {
    "data": (LOCK_FILE_NAME, "give this one its own RISO_DATA_DIR (and RISO_STATION)"),
    "spool": (SPOOL_LOCK_FILE_NAME, "give this one its own RISO_SPOOL_DIR"),
}


def lock_directory(
    directory: Path, station: str, *, role: Literal["data", "spool"] = "data"
) -> int:
    """Takes the exclusive lock of ``directory`` in its role to this server (``station.lock``
    in a data directory, ``spool.lock`` in a spool directory); returns its descriptor.

    Raises:
        StationBusy: When another process holds it, naming that process.
    """
    private_dir(directory)
    name, hint = _DIRECTORY_LOCKS[role]
    return _lock_file(
        directory / name,
        station,
        lambda holder: (
            f"{directory} is in use as a {role} directory by {holder}; stop that "
            f"server first, or {hint}"
        ),
    )


def sqlite_station_file(database: Path, station: str) -> Path:
    """The lock file of ``station`` on the SQLite database file ``database``.

    Beside the database, not in the data directory: two servers given one database file (an
    explicit ``RISO_DATABASE_URL``) and two data directories still meet here.
    """
    return database.parent / f"{database.name}.stations" / f"{station}.lock"


def _sqlite_database(engine: sa.Engine) -> Path | None:
    """The file of a SQLite engine's database, or ``None`` (not SQLite, or in memory)."""
    if engine.dialect.name != "sqlite":
        return None
    database = engine.url.database
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database).expanduser().resolve()


def lock_sqlite_station(database: Path, station: str) -> int:
    """Takes the lock of ``station`` on a SQLite database file; returns its descriptor.

    Raises:
        StationBusy: When another process serves the station on that database, naming it.
    """
    path = sqlite_station_file(database, station)
    private_dir(path.parent)
    return _lock_file(
        path,
        station,
        lambda holder: (
            f"station {station!r} is already served on {database} by {holder}; "
            "stop it first, or name this server's station with RISO_STATION"
        ),
    )


# The key mixes in the database and the schema: two deployments in two schemas of one database
# (as the tests run) are two different labs, whatever their stations are called.
_KEY = (
    "hashtextextended(current_database() || '/' || coalesce(current_schema(), '') "
    "|| '/riso-station/' || %(station)s, 0)"
)
_KEY_SQL = f"SELECT {_KEY}"
# A transaction's lock on the same key: whether another station is served (hold_if_unserved).
_TRY_XACT_SQL = f"SELECT pg_try_advisory_xact_lock({_KEY})"
_HOLDER_SQL = (
    "SELECT a.pid, a.application_name, host(a.client_addr), a.backend_start "
    "FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid "
    "WHERE l.locktype = 'advisory' AND l.granted AND l.objsubid = 1 "
    "AND l.classid::bigint = %(hi)s AND l.objid::bigint = %(lo)s"
)


def lock_postgres_station(engine: sa.Engine, station: str) -> sa.Connection:
    """Takes the session advisory lock of ``station`` on its own connection and returns it.

    The connection carries ``application_name`` ``riso <station> pid=<pid> host=<host>`` so that
    a refused second server (and ``pg_stat_activity``) can name the holder.

    Raises:
        StationBusy: When another session holds the station, naming it.
    """
    connection = engine.connect()
    try:
        name = f"riso {station} pid={os.getpid()} host={socket.gethostname()}"[:63]
        connection.exec_driver_sql(
            "SELECT set_config('application_name', %(n)s, false)", {"n": name}
        )
        key = int(connection.exec_driver_sql(_KEY_SQL, {"station": station}).scalar_one())
        got = connection.exec_driver_sql(
            "SELECT pg_try_advisory_lock(%(key)s)", {"key": key}
        ).scalar_one()
        if not got:
            holder = connection.exec_driver_sql(
                _HOLDER_SQL, {"hi": (key >> 32) & 0xFFFFFFFF, "lo": key & 0xFFFFFFFF}
            ).first()
            connection.rollback()
            who = (
                f"{holder[1] or 'a client'} (PostgreSQL backend {holder[0]} from "
                f"{holder[2] or 'a local socket'}, since {holder[3]:%Y-%m-%d %H:%M:%S %Z})"
                if holder is not None
                else "another session"
            )
            raise StationBusy(
                f"station {station!r} is already served on this database by {who}; stop it "
                "first, or name this server's station with RISO_STATION"
            )
        # A session lock outlives the transaction that took it; end that transaction so the
        # connection holds no snapshot for the server's lifetime.
        connection.commit()
    except BaseException:
        connection.close()
        raise
    return connection


def hold_station(
    station: str, *, data_dir: Path, spool_dir: Path, engine: sa.Engine | None
) -> StationLock:
    """Takes every lock of a station, in the order that touches least: files first, then the
    database. On any refusal the locks already taken are released again.

    Args:
        station: The station's name.
        data_dir: The data directory (created 0700 if missing).
        spool_dir: The spool directory (created 0700 if missing); its own lock file, so that it
            is one server's even when it lies inside another server's data directory.
        engine: The database's engine: on PostgreSQL the station's advisory lock, on a SQLite
            file the station's lock file beside it. ``None``: the directories only.

    Raises:
        StationBusy: Naming the process that holds the station.
    """
    lock = StationLock(station, [])
    try:
        lock.fds.append(lock_directory(data_dir, station))
        lock.fds.append(lock_directory(spool_dir, station, role="spool"))
        if engine is not None:
            database = _sqlite_database(engine)
            if database is not None:
                lock.fds.append(lock_sqlite_station(database, station))
            elif engine.dialect.name == "postgresql":
                lock.pg_connection = lock_postgres_station(engine, station)
    except BaseException:
        lock.release()
        raise
    log.info("holding station %r (data dir %s)", station, data_dir)
    return lock


def hold_if_unserved(session: Session, station: str, held: ExitStack) -> bool:
    """Whether no server serves ``station`` on the session's database right now; if none does,
    none can start for it until the session's transaction ends and ``held`` is closed.

    PostgreSQL: the station's advisory lock, taken for the transaction (released at its commit
    or rollback). SQLite: the station's lock file beside the database, released when ``held``
    closes; close it after the transaction. A server of the station that starts meanwhile is
    refused, naming this process, and can be started again a moment later.
    """
    bind = session.get_bind()
    engine = bind if isinstance(bind, sa.Engine) else bind.engine
    if engine.dialect.name == "postgresql":
        got = session.connection().exec_driver_sql(_TRY_XACT_SQL, {"station": station})
        return bool(got.scalar_one())
    database = _sqlite_database(engine)
    if database is None or not STATION_NAME.match(station):
        # A name no server can have (written straight into the database) is no file name.
        return False
    try:
        fd = lock_sqlite_station(database, station)
    except StationBusy:
        return False
    held.callback(os.close, fd)
    return True
