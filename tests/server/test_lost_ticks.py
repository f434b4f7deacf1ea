"""The lost-tick account survives a crash: the writer keeps it in a file while its own thread is
stuck, and the next start puts it on record before it marks the crashed run interrupted."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from server.context import build_context
from server.db import models
from server.db.lost_ticks import LostTicksFile
from server.db.sample_writer import SampleWriter
from server.db.spool import database_fingerprint
from tests.server.api_fixtures import server_context
from tests.server.helpers import sample_row
from tests.server.test_crash_safety import _new_run
from tests.server.test_sample_writer import _writer_statements_held

pytestmark = pytest.mark.timeout(120)


def test_the_file_round_trips_and_an_empty_account_leaves_no_file(tmp_path: Path) -> None:
    lost_file = LostTicksFile(tmp_path / "lost-ticks-x.json")
    assert lost_file.load() == {}
    lost_file.save({7: [(10, 20), (30, 30)], 9: []})
    assert lost_file.load() == {7: [(10, 20), (30, 30)]}
    assert lost_file.path.stat().st_mode & 0o777 == 0o600
    lost_file.save({9: []})
    assert not lost_file.path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left either


def test_a_file_that_cannot_be_written_keeps_the_old_one(tmp_path: Path) -> None:
    lost_file = LostTicksFile(tmp_path / "lost-ticks-x.json")
    lost_file.save({7: [(10, 20)]})
    gone = LostTicksFile(tmp_path / "missing-dir" / "lost-ticks-x.json")
    with pytest.raises(OSError):
        gone.save({7: [(10, 20)]})
    assert lost_file.load() == {7: [(10, 20)]}


@pytest.mark.parametrize(
    "content", [b"{not json", b'{"runs": {"7": [[20, 10]]}}', b'{"runs": [1]}', b"[]"]
)
def test_a_damaged_file_is_moved_aside_logged_and_counts_as_empty(
    tmp_path: Path, content: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "lost-ticks-x.json"
    path.write_bytes(content)
    with caplog.at_level(logging.ERROR, logger="server.db.lost_ticks"):
        assert LostTicksFile(path).load() == {}
    assert not path.exists()
    (aside,) = tmp_path.glob("lost-ticks-x.json.damaged-*")
    assert aside.read_bytes() == content
    assert any("cannot be read" in r.getMessage() for r in caplog.records)


def test_ticks_dropped_while_the_writer_is_stuck_reach_the_file(
    engine: sa.Engine, committed_run: int, tmp_path: Path
) -> None:
    """The writer's own thread is held inside a statement (a database that does not answer);
    the rows it cannot queue are dropped, and the file has them before anything is closed."""
    lost_file = LostTicksFile(tmp_path / "lost-ticks-x.json")
    with (
        _writer_statements_held(engine) as (entered, release),
        SampleWriter(engine, max_queue_rows=10, lost_file=lost_file) as writer,
    ):
        writer.submit(sample_row(committed_run, 0))
        assert entered.wait(10), "writer never started its batch"
        for tick in range(1, 111):
            writer.submit(sample_row(committed_run, tick))
        deadline_s = time.monotonic() + 10.0
        while lost_file.load() != {committed_run: [(11, 110)]}:
            assert time.monotonic() < deadline_s, f"file holds {lost_file.load()}"
            time.sleep(0.02)
        release.set()
        assert writer.flush(timeout_s=30)
    assert lost_file.load() == {committed_run: [(11, 110)]}


def test_a_start_after_a_crash_puts_the_files_ranges_on_record(
    backend: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """What a server killed mid-run leaves: its run still 'running' and its lost ranges only in
    the file. The next start records them as lost gaps (the run incomplete) and marks the run
    interrupted; a resumed run would number its ticks on after them."""
    data_dir = tmp_path / "server"
    with server_context(backend, data_dir, start_loop=False) as ctx:
        run_id = _new_run(ctx, "crash")
        path = data_dir / f"lost-ticks-{database_fingerprint(ctx.engine.url)}.json"
        # The crash: the server ends without its stop (its run still 'running'), and its file
        # holds the ranges its writer lost, as the writer wrote them.
        ctx.close()
        with ctx.sessions.begin() as session:
            session.get_one(models.Run, run_id).status = "running"
        path.write_text(json.dumps({"runs": {str(run_id): [[120, 249], [400, 400]]}}))
        with caplog.at_level(logging.WARNING, logger="server.context"):
            restarted = build_context(ctx.settings, start_loop=False)
        try:
            with restarted.sessions() as session:
                after = session.get_one(models.Run, run_id)
                gaps = sorted((g.first_tick, g.last_tick) for g in after.gaps if g.kind == "lost")
                assert after.status == "interrupted"
                assert after.data_complete is False
                assert gaps == [(120, 249), (400, 400)]
            deadline_s = time.monotonic() + 10.0
            while path.exists():  # the writer's own thread rewrites the file without them
                assert time.monotonic() < deadline_s, "the recorded ranges stay in the file"
                time.sleep(0.02)
        finally:
            restarted.close()
    assert any("a previous server lost" in r.getMessage() for r in caplog.records)
