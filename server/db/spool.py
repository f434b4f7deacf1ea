"""A disk spool for samples while the database is away, and its replay once it is back.

When PostgreSQL stops in the middle of a run, the sample writer hands each batch it cannot write
to ``FileSpool.spill``, which appends it to a JSON-lines file in the data directory and fsyncs it
before returning. ``SpoolReplayer`` watches that folder and, once the database answers again,
submits the spooled rows through the same writer. The writer's ``ON CONFLICT DO NOTHING`` insert
means a row that did reach the database before it went away is not doubled.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from server.db.sample_writer import SampleRow, SampleWriter

log = logging.getLogger(__name__)
_BYTES_FIELDS = {f.name for f in fields(SampleRow) if f.type in ("bytes", bytes)}


def _encode(row: SampleRow) -> str:
    data: dict[str, Any] = {}
    for f in fields(SampleRow):
        value = getattr(row, f.name)
        data[f.name] = (
            base64.b64encode(value).decode("ascii") if isinstance(value, bytes) else value
        )
    return json.dumps(data, separators=(",", ":"))


def _decode(line: str) -> SampleRow:
    data = json.loads(line)
    for name in _BYTES_FIELDS:
        data[name] = base64.b64decode(data[name])
    return SampleRow(**data)


def database_fingerprint(url: str | sa.URL) -> str:
    """A short name of the database a spool file's rows belong to (its URL without the
    password, hashed: the file name must not carry the host or the path)."""
    rendered = sa.make_url(url).set(password=None).render_as_string(hide_password=False)
    return hashlib.sha256(rendered.encode("utf-8")).hexdigest()[:16]


class FileSpool:
    """Appends spilled batches to ``directory/spool-<database>-<time>.jsonl`` (one file per
    outage).

    Args:
        directory: The spool directory (it may be shared with other servers by mistake).
        database: The fingerprint of the database the rows are for (``database_fingerprint``).
            A spool directory shared by servers of two databases (a pilot's and the study's)
            must not hand one's samples to the other, whose runs have the same ids: each
            replays only its own files, and the files of no database (written before
            fingerprints, or by tests) by anyone.
    """

    def __init__(self, directory: Path, *, database: str = "") -> None:
        self.directory = directory
        self.database = database
        # 0700: spooled samples are participant data. A server locks its spool directory before
        # it gets here (server.station_lock), so it does not start without one; a spool made
        # without the lock (tests, tools) whose directory cannot be made now is tried again at
        # the first spill.
        try:
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            log.error("spool directory %s cannot be created: %s", directory, exc)
        self._lock = threading.Lock()
        self._current: Path | None = None

    def spill(self, rows: Sequence[SampleRow]) -> None:
        """Appends rows to this outage's file and fsyncs it.

        Raises:
            OSError: When the spool cannot keep them (full, read-only, missing). The part of
                the batch written is cut off again, so that the file holds whole batches and a
                file left empty is not kept to be replayed for ever.
        """
        data = "".join(_encode(row) + "\n" for row in rows).encode("utf-8")
        with self._lock:
            new_file = self._current is None
            if self._current is None:
                self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
                owner = f"{self.database}-" if self.database else ""
                self._current = self.directory / f"spool-{owner}{time.time_ns()}.jsonl"
            path = self._current
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
            try:
                size = os.fstat(fd).st_size
                try:
                    view = memoryview(data)
                    while view:
                        view = view[os.write(fd, view) :]
                    # Durable before the writer counts the rows as safe.
                    os.fsync(fd)
                except OSError:
                    with contextlib.suppress(OSError):
                        os.ftruncate(fd, size)
                    if size == 0:
                        with contextlib.suppress(OSError):
                            path.unlink()
                        self._current = None
                    raise
            finally:
                os.close(fd)
        # Once per outage at warning level: during one the writer spills every batch interval.
        log.log(
            logging.WARNING if new_file else logging.DEBUG,
            "database unavailable: spooled %d sample(s) to %s",
            len(rows),
            self._current,
        )

    def close_file(self) -> None:
        """Start a new file for the next outage (the current one may now be replayed)."""
        with self._lock:
            self._current = None

    def files(self) -> list[Path]:
        """This database's spool files (and those of none), but the one being written."""
        with self._lock:
            current = self._current
        return [p for p in self.pending_files() if p != current]

    def pending_files(self) -> list[Path]:
        return sorted(p for p in self.directory.glob("spool-*.jsonl") if self._owns(p))

    def foreign_files(self) -> list[Path]:
        """Spool files of another database, left alone (a second server's, sharing the dir)."""
        return sorted(p for p in self.directory.glob("spool-*.jsonl") if not self._owns(p))

    def _owns(self, path: Path) -> bool:
        owner, _, _ = path.stem.removeprefix("spool-").rpartition("-")
        return owner in ("", self.database)


def read_spool(path: Path) -> Iterator[SampleRow]:
    with path.open(encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                yield _decode(line)
            except (ValueError, TypeError, KeyError):
                # A line cut short by a crash during spill: everything before it is intact.
                log.error("skipping a damaged line in %s", path)


def _empty(path: Path) -> bool:
    try:
        return path.stat().st_size == 0
    except FileNotFoundError:
        return False


#: Rows per transaction when a spool file is written back (ours: as the writer's own batches).
REPLAY_BATCH_ROWS = 2000


class SpoolReplayer:
    """Replays spool files through the writer whenever the database answers."""

    def __init__(
        self, spool: FileSpool, writer: SampleWriter, engine: sa.Engine, *, interval_s: float = 2.0
    ) -> None:
        self.spool = spool
        self.writer = writer
        self.engine = engine
        self.interval_s = interval_s
        self.replayed = 0
        # The replay thread and a run being finished (server.loop.run_control) both replay; one at a
        # time, so that a file is not read twice and then unlinked twice.
        self._replay_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="spool-replay", daemon=True)
        self._thread.start()

    def _database_up(self) -> bool:
        try:
            with self.engine.connect() as conn:
                conn.execute(sa.text("SELECT 1"))
            return True
        except sa.exc.SQLAlchemyError:
            return False

    def replay_once(self) -> int:
        """Replay every finished spool file now; returns the rows submitted."""
        with self._replay_lock:
            return self._replay_locked()

    def _replay_locked(self) -> int:
        if not self.spool.pending_files() or not self._database_up():
            return 0
        # The database answers: this outage's file is complete.
        self.spool.close_file()
        total = 0
        for path in self.spool.files():
            if _empty(path):
                # Nothing to replay (a spill that failed on a full disk): never retry it.
                with contextlib.suppress(OSError):
                    path.unlink()
                continue
            # Written straight to the database in batches, not through the writer's queue: a
            # database that answers but cannot write (SQLite on a full disk answers SELECT 1)
            # would make the writer spill the rows again, or lose them when the spool is full
            # too, and the file would go all the same. Here any failure keeps the file whole for
            # the next try (a row written twice is stored once: the key is (run_id, tick)).
            rows = 0
            try:
                batch: list[SampleRow] = []
                for row in read_spool(path):
                    batch.append(row)
                    if len(batch) == REPLAY_BATCH_ROWS:
                        rows += sum(self.writer.write_now(batch))
                        batch = []
                if batch:
                    rows += sum(self.writer.write_now(batch))
            except Exception as exc:
                log.warning(
                    "replay of %s did not complete (%s); kept for the next try",
                    path.name,
                    str(exc).splitlines()[0],
                )
                break
            path.unlink()
            total += rows
            log.info("replayed %d spooled sample(s) from %s", rows, path.name)
        self.replayed += total
        return total

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.replay_once()
            except Exception:
                log.exception("spool replay failed; will retry")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
