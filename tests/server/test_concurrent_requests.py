"""Two requests on one thing at once, as people make them: a double click, two dashboards, two
stations on one database. Each must be done once, or refused, never done twice or mixed.

Every test fires its requests from threads that wait on one barrier, so that they reach the
server together; the server is the whole thing (``build_context``), on SQLite and PostgreSQL.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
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


def _at_once(requests: list[Callable[[], httpx.Response]]) -> list[httpx.Response]:
    """Each request on its own thread, all released together; the responses in order."""
    barrier = threading.Barrier(len(requests))
    responses: list[httpx.Response | None] = [None] * len(requests)

    def fire(i: int) -> None:
        barrier.wait()
        responses[i] = requests[i]()

    threads = [threading.Thread(target=fire, args=(i,)) for i in range(len(requests))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120.0)
    assert all(r is not None for r in responses), "a request never returned"
    return [r for r in responses if r is not None]


def _study(client: TestClient, name: str = "concurrent") -> dict[str, Any]:
    study = client.post("/api/studies", json={"name": name}, headers=AUTH)
    assert study.status_code == 201, study.text
    return dict(study.json())


def _participant(client: TestClient, study: dict[str, Any], code: str) -> dict[str, Any]:
    p = client.post(f"/api/studies/{study['id']}/participants", json={"code": code}, headers=AUTH)
    assert p.status_code == 201, p.text
    return dict(p.json())


def _ready_run(client: TestClient, participant: dict[str, Any]) -> dict[str, Any]:
    run = client.post(
        f"/api/participants/{participant['id']}/runs",
        json={"condition": participant["next_condition"], "seed": 5},
        headers=AUTH,
    )
    assert run.status_code == 201, run.text
    return dict(run.json())


def _statuses(responses: list[httpx.Response]) -> list[int]:
    return sorted(r.status_code for r in responses)


def test_participants_added_at_once_take_distinct_places_in_the_counterbalancing(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, _ = server
    study = _study(client)
    codes = [f"P{i:02d}" for i in range(8)]
    responses = _at_once(
        [
            lambda code=code: client.post(
                f"/api/studies/{study['id']}/participants", json={"code": code}, headers=AUTH
            )
            for code in codes
        ]
    )
    assert _statuses(responses) == [201] * 8, [r.text for r in responses]
    roster = client.get(f"/api/studies/{study['id']}/participants", headers=AUTH).json()
    assert sorted(p["position"] for p in roster) == list(range(8))
    # Half start with each condition, alternating by place.
    firsts = [p["condition_order"][0] for p in sorted(roster, key=lambda p: p["position"])]
    assert firsts[0::2] == [firsts[0]] * 4 and firsts[1::2] == [firsts[1]] * 4
    assert firsts[0] != firsts[1]


def test_one_code_typed_twice_at_once_in_two_cases_is_one_participant(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, _ = server
    study = _study(client)
    responses = _at_once(
        [
            lambda code=code: client.post(
                f"/api/studies/{study['id']}/participants", json={"code": code}, headers=AUTH
            )
            for code in ("R3a", "r3A", "R3A", "r3a")
        ]
    )
    assert _statuses(responses) == [201, 409, 409, 409], [r.text for r in responses]
    roster = client.get(f"/api/studies/{study['id']}/participants", headers=AUTH).json()
    assert len(roster) == 1 and roster[0]["position"] == 0


def test_runs_created_at_once_for_one_participant_are_one_run(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, _ = server
    participant = _participant(client, _study(client), "P01")
    responses = _at_once(
        [
            lambda: client.post(
                f"/api/participants/{participant['id']}/runs",
                json={"condition": participant["next_condition"]},
                headers=AUTH,
            )
            for _ in range(4)
        ]
    )
    assert _statuses(responses) == [201, 409, 409, 409], [r.text for r in responses]
    refused = [r.json()["detail"] for r in responses if r.status_code == 409]
    assert all("is ready" in d for d in refused), refused
    assert (
        len(client.get(f"/api/participants/{participant['id']}", headers=AUTH).json()["runs"]) == 1
    )


def test_starts_of_one_run_at_once_start_it_once(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    run = _ready_run(client, _participant(client, _study(client), "P01"))
    run_id = run["id"]
    try:
        responses = _at_once(
            [lambda: client.post(f"/api/runs/{run_id}/start", headers=AUTH) for _ in range(4)]
        )
        assert _statuses(responses) == [200, 409, 409, 409], [r.text for r in responses]
        with ctx.sessions() as session:
            starts = session.scalar(
                sa.select(sa.func.count()).where(
                    models.Event.run_id == run_id, models.Event.kind == "run_start"
                )
            )
        assert starts == 1
    finally:
        client.post(f"/api/runs/{run_id}/finish", headers=AUTH)


def test_a_start_during_a_simulation_of_the_run_is_refused(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    run = _ready_run(client, _participant(client, _study(client), "P01"))
    run_id = run["id"]
    outcome: dict[str, httpx.Response] = {}
    worker = threading.Thread(
        target=lambda: outcome.update(r=client.post(f"/api/runs/{run_id}/simulate", headers=AUTH))
    )
    worker.start()
    try:
        deadline = time.monotonic() + 60.0
        while ctx.claims.action(run_id) != "simulate":
            assert worker.is_alive() and time.monotonic() < deadline, outcome
            time.sleep(0.01)
        start = client.post(f"/api/runs/{run_id}/start", headers=AUTH)
        assert worker.is_alive(), "the simulation ended before the start was tried"
        assert start.status_code == 409, start.text
        assert f"run {run_id} is being simulated" in start.json()["detail"]
        # The robot's loop never had the run: nothing live was recorded into it.
        assert ctx.loop.active_run_id != run_id
    finally:
        worker.join(timeout=180.0)
    assert outcome["r"].status_code == 200, outcome["r"].text
    with ctx.sessions() as session:
        live = session.scalar(
            sa.select(sa.func.count()).where(
                models.Sample.run_id == run_id, models.Sample.started_unix_s.is_not(None)
            )
        )
    assert live == 0


def _interrupt(ctx: ServerContext, run_id: int) -> None:
    """The run as a crash leaves it (what start-up marks a run cut off while running)."""
    with ctx.sessions.begin() as session:
        run = session.get(models.Run, run_id)
        assert run is not None
        run.status = "interrupted"


def test_an_interrupted_run_is_resumed_or_restarted_never_run_again_beside(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    participant = _participant(client, _study(client), "P01")
    run = _ready_run(client, participant)
    _interrupt(ctx, run["id"])
    again = client.post(
        f"/api/participants/{participant['id']}/runs",
        json={"condition": run["condition"]},
        headers=AUTH,
    )
    assert again.status_code == 409, again.text
    assert f"run {run['id']} of this participant is interrupted" in again.json()["detail"]
    # Restarting it is the way to a fresh run of the condition, and then the old one is done.
    restarted = client.post(f"/api/runs/{run['id']}/restart", headers=AUTH)
    assert restarted.status_code == 201, restarted.text
    resumed = client.post(f"/api/runs/{run['id']}/start", headers=AUTH)
    assert resumed.status_code == 409 and "was restarted as run" in resumed.json()["detail"]
    runs = client.get(f"/api/participants/{participant['id']}", headers=AUTH).json()["runs"]
    assert runs == [run["id"], restarted.json()["id"]]


def test_restarts_of_one_run_at_once_make_one_new_run(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    participant = _participant(client, _study(client), "P01")
    run = _ready_run(client, participant)
    _interrupt(ctx, run["id"])
    responses = _at_once(
        [lambda: client.post(f"/api/runs/{run['id']}/restart", headers=AUTH) for _ in range(3)]
    )
    assert _statuses(responses) == [201, 409, 409], [r.text for r in responses]
    runs = client.get(f"/api/participants/{participant['id']}", headers=AUTH).json()["runs"]
    assert len(runs) == 2


def test_a_console_link_is_reissued_only_by_the_runs_station(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, ctx = server
    run = _ready_run(client, _participant(client, _study(client), "P01"))
    with ctx.sessions.begin() as session:
        stored = session.get(models.Run, run["id"])
        assert stored is not None
        stored.station = "rig-2"
        old_hash = stored.operator_token_hash
    reissued = client.post(f"/api/runs/{run['id']}/operator-token", headers=AUTH)
    assert reissued.status_code == 409, reissued.text
    assert "belongs to station 'rig-2'" in reissued.json()["detail"]
    with ctx.sessions() as session:
        stored = session.get(models.Run, run["id"])
        assert stored is not None and stored.operator_token_hash == old_hash


def test_no_simulation_runs_beside_a_participant_on_the_robot(
    server: tuple[TestClient, ServerContext],
) -> None:
    client, _ = server
    study = _study(client)
    live = _ready_run(client, _participant(client, study, "P01"))
    pilot = _ready_run(client, _participant(client, study, "P02"))
    assert client.post(f"/api/runs/{live['id']}/start", headers=AUTH).status_code == 200
    try:
        refused = client.post(f"/api/runs/{pilot['id']}/simulate", headers=AUTH)
        assert refused.status_code == 409, refused.text
        assert f"run {live['id']} is running on the robot" in refused.json()["detail"]
        assert client.get(f"/api/runs/{pilot['id']}", headers=AUTH).json()["status"] == "ready"
    finally:
        client.post(f"/api/runs/{live['id']}/finish", headers=AUTH)
