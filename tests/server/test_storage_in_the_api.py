"""Storage faults as the API shows them: a finished run that lost ticks (``data_complete``
false) is left out of the results, with the reason, instead of counting metrics computed from
part of the run; a request the database cannot take now is a 503 that says to try again."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from server.context import ServerContext
from server.db import crud, models
from tests.server.api_fixtures import AUTH, served_client

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_SCHEMA = json.loads((REPO_ROOT / "studies" / "results.schema.json").read_text())

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def server(backend: str, tmp_path: Path) -> Iterator[tuple[TestClient, ServerContext]]:
    with served_client(backend, tmp_path / "server", start_loop=False) as served:
        yield served


def _finished_runs(ctx: ServerContext, codes: list[str]) -> tuple[int, dict[str, list[int]]]:
    """A study whose participants each finished both conditions, straight through the data
    layer; returns the study's id and each participant's run ids in condition order."""
    protocol = ctx.protocol("riso-2023")
    runs: dict[str, list[int]] = {}
    with ctx.sessions() as session:
        study = crud.create_study(session, name="storage fault", protocol=protocol)
        for k, code in enumerate(codes):
            participant = crud.create_participant(
                session, study=study, code=code, protocol=protocol
            )
            for condition in participant.condition_order:
                run, _ = crud.create_run(
                    session, participant=participant, condition=condition, protocol=protocol,
                    seed=k, station=ctx.station,
                )  # fmt: skip
                run.status = "finished"
                run.success, run.grasp_time_s = (0.8, 30.0) if condition == "human" else (0.6, 40.0)
                run.grasp_distance_m, run.input_time_s = 1.0, 10.0 + k
                session.flush()
                runs.setdefault(code, []).append(run.id)
        session.commit()
        return int(study.id), runs


def test_a_run_that_lost_ticks_is_left_out_of_the_results_with_the_reason(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    study_id, runs = _finished_runs(ctx, ["P01", "P02", "P03"])
    complete = client.get(f"/api/studies/{study_id}/results", headers=AUTH).json()
    assert complete["participants"] == 3 and complete["incomplete_runs"] == []
    lossy = runs["P02"][1]
    with ctx.sessions.begin() as session:
        run = session.get(models.Run, lossy)
        assert run is not None
        run.data_complete = False
        session.add(models.RunGap(run_id=lossy, kind="lost", first_tick=1200, last_tick=1349))
        session.add(models.RunGap(run_id=lossy, kind="lost", first_tick=50, last_tick=60))
        session.add(models.RunGap(run_id=lossy, kind="restart", first_tick=900, last_tick=None))
        condition = run.condition
    resp = client.get(f"/api/studies/{study_id}/results", headers=AUTH)
    assert resp.status_code == 200, resp.text
    results = resp.json()
    jsonschema.Draft202012Validator(RESULTS_SCHEMA).validate(results)
    # P02 is no pair any more: the paired tests rest on the other two.
    assert results["participants"] == 2
    assert results["metrics"]["success"]["df"] == 1
    assert results["incomplete_runs"] == [
        {
            "run": lossy,
            "participant": "P02",
            "condition": condition,
            "missing_ticks": [[50, 60], [1200, 1349]],
        }
    ]
    (partial,) = results["partial"]
    assert partial["participant"] == "P02" and partial["missing"] == [condition]
    assert f"run {lossy} ({condition}) lost ticks to a storage fault" in partial["reason"]

    # The exports say so too: whoever analyses them sees which run is incomplete, and where.
    rows = client.get(f"/api/studies/{study_id}/export/runs.json", headers=AUTH).json()
    by_id = {r["run_id"]: r for r in rows}
    assert by_id[lossy]["data_complete"] == 0
    assert by_id[lossy]["missing_ticks"] == "50-60 1200-1349"
    others = [r for r in rows if r["run_id"] != lossy]
    assert len(others) == 5
    assert all(r["data_complete"] == 1 and r["missing_ticks"] is None for r in others)
    csv_text = client.get(f"/api/studies/{study_id}/export/runs.csv", headers=AUTH).text
    header, *lines = csv_text.splitlines()
    columns = header.split(",")
    (lossy_line,) = [ln for ln in lines if ln.split(",")[0] == str(lossy)]
    cells = dict(zip(columns, lossy_line.split(","), strict=False))
    assert cells["data_complete"] == "0" and cells["missing_ticks"] == "50-60 1200-1349"
    parquet = client.get(f"/api/studies/{study_id}/export/runs.parquet", headers=AUTH)
    table = pq.read_table(io.BytesIO(parquet.content))
    complete = dict(
        zip(table["run_id"].to_pylist(), table["data_complete"].to_pylist(), strict=True)
    )
    assert complete[lossy] == 0 and sum(complete.values()) == 5


def test_a_request_the_database_cannot_take_now_is_a_503_that_says_to_try_again(
    server: tuple[TestClient, ServerContext], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk or a lost database fails a request in the data layer: the answer says so
    and that the request may be repeated, not a bare 500."""
    import sqlalchemy as sa

    client, _ = server

    def full_disk(*_: object, **__: object) -> None:
        raise sa.exc.OperationalError("INSERT", {}, Exception("database or disk is full"))

    monkeypatch.setattr(crud, "create_study", full_disk)
    resp = client.post("/api/studies", json={"name": "on a full disk"}, headers=AUTH)
    assert resp.status_code == 503, resp.text
    assert "database or disk is full" in resp.json()["detail"]
    assert "try again" in resp.json()["detail"]
    monkeypatch.undo()
    assert client.post("/api/studies", json={"name": "later"}, headers=AUTH).status_code == 201
