"""A run being simulated (``POST /runs/{id}/simulate``) cannot be ended or simulated twice.

While its simulated participant works, the run is ``running`` in the database, as a live run
is. Finishing or aborting it then used to be accepted (the run showed ``aborted`` with the
metrics of its first trials) while the simulation went on recording into it and ended it again
as ``finished``, with more trials than objects. Each refusal must leave the run as the
simulation alone makes it: ``finished``, its trials those of the simulated run alone.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.context import ServerContext
from server.db import models
from tests.server.api_fixtures import AUTH, served_client

pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def server(backend: str, tmp_path: Path) -> Iterator[tuple[TestClient, ServerContext]]:
    with served_client(backend, tmp_path / "server") as served:
        yield served


def _ready_run(client: TestClient) -> dict[str, Any]:
    study = client.post("/api/studies", json={"name": "pilot"}, headers=AUTH)
    assert study.status_code == 201, study.text
    participant = client.post(
        f"/api/studies/{study.json()['id']}/participants", json={"code": "P01"}, headers=AUTH
    )
    assert participant.status_code == 201, participant.text
    first = participant.json()["condition_order"][0]
    run = client.post(
        f"/api/participants/{participant.json()['id']}/runs",
        json={"condition": first, "seed": 5},
        headers=AUTH,
    )
    assert run.status_code == 201, run.text
    body: dict[str, Any] = run.json()
    return body


def test_a_run_being_simulated_refuses_finish_abort_and_a_second_simulation(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    run = _ready_run(client)
    run_id = run["id"]
    outcome: dict[str, httpx.Response] = {}

    def simulate() -> None:
        outcome["simulate"] = client.post(f"/api/runs/{run_id}/simulate", headers=AUTH)

    worker = threading.Thread(target=simulate)
    worker.start()
    deadline = time.monotonic() + 60.0
    while client.get(f"/api/runs/{run_id}", headers=AUTH).json()["status"] != "running":
        assert worker.is_alive(), outcome["simulate"].text
        assert time.monotonic() < deadline, "the simulation never started"
        time.sleep(0.05)

    refused = {
        action: client.post(f"/api/runs/{run_id}/{action}", headers=AUTH)
        for action in ("abort", "finish", "simulate")
    }
    # The simulation was still going when each was refused (a full run takes many seconds).
    assert worker.is_alive()
    for action, resp in refused.items():
        assert resp.status_code == 409, (action, resp.text)
        assert f"run {run_id} is being simulated" in resp.json()["detail"], action
    during = client.get(f"/api/runs/{run_id}", headers=AUTH).json()
    assert during["status"] == "running"
    assert during["finished_at"] is None

    worker.join(timeout=180.0)
    assert not worker.is_alive()
    assert outcome["simulate"].status_code == 200, outcome["simulate"].text
    done = client.get(f"/api/runs/{run_id}", headers=AUTH).json()
    assert done["status"] == "finished"
    assert done["metrics"] == outcome["simulate"].json()["metrics"]
    indices = [t["index"] for t in done["trials"]]
    assert indices == list(range(len(indices)))  # one simulation's trials, none twice
    with ctx.sessions() as session:
        ends = session.scalars(
            sa.select(models.Event.data).where(
                models.Event.run_id == run_id, models.Event.kind == "run_end"
            )
        ).all()
    assert ends == [{"status": "finished"}]  # ended once, by the simulation
    # Once over, the run is an ordinary finished run: ending it again is refused as such.
    again = client.post(f"/api/runs/{run_id}/abort", headers=AUTH)
    assert again.status_code == 409
    assert "is finished, not running" in again.json()["detail"]
