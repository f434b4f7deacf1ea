"""Storage faults (issue 13 §4) on a real small filesystem: the data directory fills up mid-run.

The data directory (SQLite database, WAL, token, lock) is a tmpfs of a few MB mounted for the
test (root only; skipped with the reason otherwise) and unmounted in a finalizer. A real
``riso serve`` records a run driven over the operator socket; a filler file then takes every
free byte. With the spool on its own filesystem (``RISO_SPOOL_DIR``) no sample may be lost; with
the spool on the full disk too, the arm must hold and the run must say exactly which ticks it
lacks. Figures (alert delay, samples lost, finish time) print with ``-s``.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import signal
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.config import SQLITE_FILE_NAME
from tests.server.processes import _operator, new_run, serve, stop
from tests.server.test_crash_safety import _report, _wait_until

pytestmark = pytest.mark.timeout(300)

#: Size of the small data filesystem (ours: room for the schema and a few seconds of samples).
SMALL_FS = "4m"


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A freshly mounted tmpfs of :data:`SMALL_FS`, unmounted after the test."""
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={SMALL_FS},mode=0700", "tmpfs", str(mount_point)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def _fill(directory: Path) -> Path:
    """Writes a file until the filesystem has not one byte left; returns it."""
    filler = directory / "filler.bin"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        size = 1 << 16
        while size >= 1:
            try:
                os.write(fd, b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                size //= 2
    finally:
        os.close(fd)
    return filler


def _rows(db_path: Path, sql: str, *params: object) -> list[tuple[Any, ...]]:
    connection = sqlite3.connect(db_path, timeout=5.0)
    try:
        return connection.execute(sql, params).fetchall()
    finally:
        connection.close()


def _holes(ticks: list[int]) -> list[tuple[int, int]]:
    return [(a + 1, b - 1) for a, b in itertools.pairwise(ticks) if b > a + 1]


@pytest.mark.parametrize("fault", ["full", "full-with-spool"])
def test_the_data_disk_fails_mid_run(fault: str, small_fs: Path, tmp_path: Path) -> None:
    """``full``: the data disk fills up, the spool is on its own volume; ``full-with-spool``:
    the spool is on the full disk too.

    (A filesystem cannot be remounted read-only while the server holds files open for writing,
    EBUSY, so a disk turning read-only mid-run is not staged; SQLite reports it with the same
    OperationalError as a full disk, which takes the same path.)
    """
    spool = "same-full-disk" if fault == "full-with-spool" else "own-volume"
    data_dir = small_fs / "data"
    spool_dir = tmp_path / "spool" if spool == "own-volume" else small_fs / "spool"
    served = serve(data_dir, {"RISO_SPOOL_DIR": str(spool_dir)}, log_dir=tmp_path)
    filler: Path | None = None
    try:
        run = new_run(served.api, "disk")
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        operator.hold([0.0, -0.5, 0.0, 0.0], 0.5)
        assert not operator.state["alerts"]

        filler = _fill(small_fs)
        full_s = time.monotonic()
        deadline_s = full_s + 5.0
        while not operator.state.get("alerts"):
            operator.send([0.0, -0.5, 0.0, 0.0])
            assert time.monotonic() < deadline_s, "no alert within 5 s of the disk filling"
            time.sleep(1 / 60)
        alert_s = time.monotonic() - full_s
        alerts = list(operator.state["alerts"])
        loop_alerts = served.api.get("/api/loop").json()["alerts"]
        assert loop_alerts, "the dashboard's loop status shows no alert"

        # Keep driving on the full disk for two seconds.
        operator.hold([0.0, -0.5, 0.0, 0.0], 2.0)
        held = operator.state
        if spool == "same-full-disk":
            # Nowhere to keep a sample: the arm holds still whatever the stick says.
            assert any("LOST" in a for a in held["alerts"]), held["alerts"]
            assert held["velocity"] == [0.0, 0.0, 0.0], held["velocity"]
        else:
            assert any("spool" in a for a in held["alerts"]), held["alerts"]
            assert held["velocity"][0] > 0.05, "the arm stopped though the spool keeps samples"

        # Space comes back: the alert clears without a restart.
        filler.unlink()
        filler = None
        recovered_s = time.monotonic()
        _wait_until(lambda: not operator.state.get("alerts"), "the alert to clear", 15.0)
        clear_s = time.monotonic() - recovered_s
        operator.hold([0.0, 0.5, 0.0, 0.0], 0.5)
        operator.close()

        finish_started_s = time.monotonic()
        finished = served.api.post(f"/api/runs/{run['id']}/finish")
        finish_s = time.monotonic() - finish_started_s
        assert finished.status_code == 200, finished.text
        body = finished.json()
        assert body["status"] == "finished"

        sql = "SELECT tick FROM samples WHERE run_id = ? ORDER BY tick"
        ticks = [t for (t,) in _rows(data_dir / SQLITE_FILE_NAME, sql, run["id"])]
        holes = _holes(ticks)
        lost = sum(b - a + 1 for a, b in holes)
        gaps = [(g["first_tick"], g["last_tick"]) for g in body["gaps"] if g["kind"] == "lost"]
        _report("data disk %s (%s spool): alert after %.2f s (%s); cleared %.2f s after space came "
                "back; finish took %.2f s; %d ticks stored, %d lost in %d range(s)", fault, spool,
                alert_s, alerts[0], clear_s, finish_s, len(ticks), lost, len(holes))  # fmt: skip
        assert alert_s <= 1.0
        assert finish_s < 5.0
        if spool == "own-volume":
            # The spool could keep everything: nothing is lost, and the run is complete.
            assert holes == [] and ticks == list(range(len(ticks)))
            assert body["data_complete"] is True and gaps == []
            assert not list(spool_dir.glob("spool-*.jsonl")), "spool files left after replay"
        else:
            assert lost > 0
            # Never a clean "finished": incomplete, with exactly the ranges that are missing.
            assert body["data_complete"] is False
            assert gaps == holes
    finally:
        if filler is not None:
            with contextlib.suppress(OSError):
                filler.unlink()
        served.stop()


def test_an_empty_spool_file_is_dropped_not_retried_for_ever(tmp_path: Path) -> None:
    """A spill that failed on a full disk can leave an empty file. While the writer still has
    a batch it cannot write (the disk still full), the replay must drop that file at once, not
    wait on the writer and keep the file to retry for ever."""
    from server.db.engine import make_engine
    from server.db.sample_writer import SampleWriter
    from server.db.spool import FileSpool, SpoolReplayer
    from tests.server.helpers import sample_row

    # No schema: the database answers, but every sample write fails, so one row stays pending.
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    spool = FileSpool(tmp_path / "spool")
    empty = spool.directory / "spool-1.jsonl"
    empty.touch()
    writer = SampleWriter(engine, retry_max_s=0.2)
    try:
        assert writer.submit(sample_row(1, 0))
        replayer = SpoolReplayer(spool, writer, engine, interval_s=3600.0)
        try:
            started_s = time.monotonic()
            assert replayer.replay_once() == 0
            assert time.monotonic() - started_s < 1.0
            assert not empty.exists()
            assert spool.pending_files() == []
        finally:
            replayer.stop()
    finally:
        writer.close(timeout_s=0.5)
        engine.dispose()


def test_a_replay_into_a_database_that_answers_but_cannot_write_keeps_the_spool_file(
    tmp_path: Path,
) -> None:
    """SQLite on a full disk answers SELECT 1 but refuses every write. Replaying then must keep
    the spooled rows where they are safe, in their file, however the writer would fare with
    them (here its own spool is unusable too, as on the same full disk)."""
    import sqlalchemy as sa
    from sqlalchemy.orm import Session

    from server.db import models
    from server.db.engine import make_engine, upgrade_to_head
    from server.db.sample_writer import SampleWriter
    from server.db.spool import FileSpool, SpoolReplayer, read_spool
    from tests.server.helpers import add_study_tree, sample_row

    db_path = tmp_path / "db.sqlite3"
    writable = make_engine(f"sqlite:///{db_path}")
    upgrade_to_head(writable)
    with Session(writable) as session:
        run_id = add_study_tree(session).runs[0].id
        session.commit()
    read_only = make_engine(f"sqlite:///{db_path}")

    @sa.event.listens_for(read_only, "connect")
    def _refuse_writes(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.execute("PRAGMA query_only = ON")

    spool = FileSpool(tmp_path / "spool")
    spool.spill([sample_row(run_id, tick) for tick in range(300)])
    spool.close_file()
    (spooled,) = spool.files()
    writer = SampleWriter(read_only, retry_max_s=0.05, spill_after_s=0.05, spool=_FullSpool())
    try:
        replayer = SpoolReplayer(spool, writer, read_only, interval_s=3600.0)
        try:
            assert replayer.replay_once() == 0
            assert spooled.exists(), "the spooled rows were deleted without being stored"
            assert sum(1 for _ in read_spool(spooled)) == 300
        finally:
            replayer.stop()
    finally:
        writer.close(timeout_s=0.5)
        read_only.dispose()
    # Space again: the same file goes in whole, once.
    writer = SampleWriter(writable)
    try:
        replayer = SpoolReplayer(spool, writer, writable, interval_s=3600.0)
        try:
            assert replayer.replay_once() == 300
        finally:
            replayer.stop()
        assert not spooled.exists()
        with writable.connect() as connection:
            stored = connection.execute(
                sa.select(sa.func.count()).where(models.Sample.run_id == run_id)
            ).scalar()
        assert stored == 300
    finally:
        writer.close()
        writable.dispose()


class _FullSpool:
    """A spool on a full disk: every spill fails."""

    def spill(self, rows: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")


def test_a_spool_directory_shared_by_two_databases_replays_each_its_own(tmp_path: Path) -> None:
    """A pilot's server and the study's, set up with one RISO_SPOOL_DIR by mistake: run 1 of
    one database must never receive the spooled samples of run 1 of the other."""
    import sqlalchemy as sa
    from sqlalchemy.orm import Session

    from server.db import models
    from server.db.engine import make_engine, upgrade_to_head
    from server.db.sample_writer import SampleWriter
    from server.db.spool import FileSpool, SpoolReplayer, database_fingerprint
    from tests.server.helpers import add_study_tree, sample_row

    shared = tmp_path / "spool"
    engines = {}
    for name in ("study", "pilot"):
        engine = make_engine(f"sqlite:///{tmp_path / name / 'db.sqlite3'}")
        upgrade_to_head(engine)
        with Session(engine) as session:
            assert add_study_tree(session).runs[0].id == 1  # the same run id in both
            session.commit()
        engines[name] = engine
    study_spool = FileSpool(shared, database=database_fingerprint(engines["study"].url))
    study_spool.spill([sample_row(1, tick) for tick in range(200)])
    study_spool.close_file()
    pilot_spool = FileSpool(shared, database=database_fingerprint(engines["pilot"].url))
    assert pilot_spool.pending_files() == [] and len(pilot_spool.foreign_files()) == 1

    def replay(name: str, spool: FileSpool) -> int:
        writer = SampleWriter(engines[name])
        replayer = SpoolReplayer(spool, writer, engines[name], interval_s=3600.0)
        try:
            return replayer.replay_once()
        finally:
            replayer.stop()
            writer.close()

    def stored(name: str) -> int:
        with engines[name].connect() as connection:
            count = connection.execute(
                sa.select(sa.func.count()).where(models.Sample.run_id == 1)
            ).scalar()
        return int(count or 0)

    try:
        assert replay("pilot", pilot_spool) == 0
        assert stored("pilot") == 0
        assert replay("study", study_spool) == 200
        assert stored("study") == 200
        assert list(shared.glob("spool-*.jsonl")) == []
    finally:
        for engine in engines.values():
            engine.dispose()


def test_a_signal_while_the_data_disk_is_full_still_stops_in_seconds(
    small_fs: Path, tmp_path: Path
) -> None:
    """Nothing can be written, so nothing more can be saved by waiting: the stop keeps to its
    drain budget instead of waiting out every writer's own timeout in turn."""
    data_dir = small_fs / "data"
    served = serve(data_dir, {"RISO_SPOOL_DIR": str(small_fs / "spool")}, log_dir=tmp_path)
    filler: Path | None = None
    try:
        run = new_run(served.api, "disk full at the stop")
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        operator.hold([0.0, -0.5, 0.0, 0.0], 0.5)
        filler = _fill(small_fs)
        deadline_s = time.monotonic() + 10.0
        while not any("LOST" in a for a in operator.state.get("alerts") or []):
            operator.send([0.0, -0.5, 0.0, 0.0])
            assert time.monotonic() < deadline_s, operator.state.get("alerts")
            time.sleep(1 / 60)
        operator.hold([0.0, -0.5, 0.0, 0.0], 1.0)
        code, stop_s = stop(served, signal.SIGTERM)
        operator.close()
        _report("SIGTERM with the data disk full: exit %d after %.2f s", code, stop_s)
        assert code == 0, served.log_path.read_text(errors="replace")
        assert stop_s <= 10.0, served.log_path.read_text(errors="replace")
    finally:
        if filler is not None:
            with contextlib.suppress(OSError):
                filler.unlink()
        served.stop()
