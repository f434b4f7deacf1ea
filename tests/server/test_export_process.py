"""Exports made in a child process: the same files as the in-process writers, a child that runs
at a lower CPU priority and never outlives its download, and a failure that shows as one."""

from __future__ import annotations

import io
import logging
import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.context import ServerContext
from server.db.export import export_csv, export_json, export_parquet
from server.db.export_process import EXPORT_NICENESS, ExportFailed, export_in_child
from tests.server.api_fixtures import AUTH, served_client
from tests.server.helpers import add_study_tree, add_trial
from tests.server.test_export import _insert_samples

pytestmark = pytest.mark.timeout(120)

# Enough samples that the CSV (about 3 MB) cannot fit in the pipe: the child is still writing
# when the first chunk arrives.
N_SAMPLES = 20_000


@pytest.fixture
def server(backend: str, tmp_path: Path) -> Iterator[tuple[TestClient, ServerContext]]:
    with served_client(backend, tmp_path / "server", start_loop=False) as served:
        yield served


def _study(ctx: ServerContext, n_samples: int = 40) -> int:
    """A committed study (the child reads on its own connection): two participants, trials,
    samples, and another study's samples that must not show."""
    with ctx.sessions() as session:
        tree = add_study_tree(session, codes=("P01", "P02"))
        first, second = tree.runs
        first.status = "finished"
        first.success, first.grasp_time_s = 0.5, 21.25
        add_trial(session, first, 0, object="Egg", auto_success=True, duration_s=20.5)
        _insert_samples(session, first.id, n_samples)
        _insert_samples(session, second.id, 5)
        other = add_study_tree(session, name="other", codes=("X01",))
        _insert_samples(session, other.runs[0].id, 1)
        session.commit()
        return int(tree.study.id)


def _export_children() -> list[int]:
    """This process's children running an export."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue  # gone meanwhile
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == os.getpid() and b"server.db.export_process" in cmdline:
            pids.append(int(entry.name))
    return pids


@pytest.mark.parametrize("kind", ["runs", "trials", "samples"])
def test_the_api_serves_the_in_process_writers_file_made_by_a_child(
    server: tuple[TestClient, ServerContext], kind: str
) -> None:
    client, ctx = server
    study_id = _study(ctx)
    for fmt, writer in (("csv", export_csv), ("json", export_json)):
        resp = client.get(f"/api/studies/{study_id}/export/{kind}.{fmt}", headers=AUTH)
        assert resp.status_code == 200, resp.text
        assert resp.content == b"".join(writer(ctx.engine, study_id=study_id, kind=kind))
        assert resp.content.count(b"X01") == 0
    resp = client.get(f"/api/studies/{study_id}/export/{kind}.parquet", headers=AUTH)
    assert resp.status_code == 200
    expected = b"".join(export_parquet(ctx.engine, study_id=study_id, kind=kind))
    assert pq.read_table(io.BytesIO(resp.content)).equals(pq.read_table(io.BytesIO(expected)))
    assert pq.read_table(io.BytesIO(resp.content)).num_rows == {"runs": 2, "trials": 1,
                                                                "samples": 45}[kind]  # fmt: skip
    assert _export_children() == []


def test_the_child_runs_at_a_lower_priority_and_dies_with_an_abandoned_download(
    server: tuple[TestClient, ServerContext],
) -> None:
    _, ctx = server
    study_id = _study(ctx, N_SAMPLES)
    body = export_in_child(ctx.engine, study_id=study_id, kind="samples", fmt="csv")
    first = next(body)
    assert first.startswith(b"run_id,")
    (child,) = _export_children()
    ours = os.getpriority(os.PRIO_PROCESS, os.getpid())
    assert os.getpriority(os.PRIO_PROCESS, child) == min(ours + EXPORT_NICENESS, 19)
    body.close()  # the client went away
    assert _export_children() == []
    assert not Path(f"/proc/{child}").exists()


def test_a_child_that_dies_mid_way_fails_the_download_instead_of_ending_it_short(
    server: tuple[TestClient, ServerContext], caplog: pytest.LogCaptureFixture
) -> None:
    _, ctx = server
    study_id = _study(ctx, N_SAMPLES)
    complete = b"".join(export_csv(ctx.engine, study_id=study_id, kind="samples"))
    body = export_in_child(ctx.engine, study_id=study_id, kind="samples", fmt="csv")
    received = [next(body)]
    (child,) = _export_children()
    os.kill(child, signal.SIGKILL)
    with (
        caplog.at_level(logging.ERROR, logger="server.db.export_process"),
        pytest.raises(ExportFailed, match="before the file was complete"),
    ):
        received.extend(body)
    assert len(b"".join(received)) < len(complete)
    assert any("failed (child exit -9)" in r.getMessage() for r in caplog.records)
    assert _export_children() == []


def test_a_database_error_in_the_child_is_logged_with_its_cause(
    server: tuple[TestClient, ServerContext], caplog: pytest.LogCaptureFixture
) -> None:
    _, ctx = server
    study_id = _study(ctx)
    with ctx.engine.begin() as connection:
        connection.execute(sa.text("DROP TABLE samples"))
    with (
        caplog.at_level(logging.ERROR, logger="server.db.export_process"),
        pytest.raises(ExportFailed),
    ):
        b"".join(export_in_child(ctx.engine, study_id=study_id, kind="samples", fmt="csv"))
    (record,) = [r for r in caplog.records if "export of study" in r.getMessage()]
    # The database's own words (SQLite's, PostgreSQL's), from the child's traceback.
    message = record.getMessage()
    assert "no such table: samples" in message or 'relation "samples" does not exist' in message
