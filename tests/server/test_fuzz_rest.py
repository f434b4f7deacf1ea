"""Every REST route fuzzed from the app's own OpenAPI document with schemathesis (issue 8, item 3).

The server is the whole thing (``build_context`` on SQLite, the control loop running, a run in
progress) and schemathesis calls it in-process through its ASGI transport with the admin token.
Path ids are drawn half from the ids that exist, so that the fuzzing reaches past the 404s.

Checked on every response: no server error (5xx, or an exception out of the app), the response
matches its documented schema and content type, and a rejected request (any 4xx) left the
database and the control loop exactly as they were. In negative mode schemathesis sends only
requests that break the schema (bodies, types, parameters): each must get a 4xx.
"""

from __future__ import annotations

import collections
import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import schemathesis
import sqlalchemy as sa
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
)

from server import models
from server.app import create_app
from server.context import ServerContext
from tests.server.api_fixtures import AUTH, server_context
from tests.server.fuzz_counts import record_counts

pytestmark = pytest.mark.timeout(300)

#: Examples per operation: enough to walk every parameter's edge cases, bounded for `make test`.
MAX_EXAMPLES = 40
#: The simulate route runs a whole simulated run when it hits a ready run: only a few examples,
#: on a server that has no ready run (the happy path is in test_api_flow.py).
SIMULATE_EXAMPLES = 8
SIMULATE = "POST /api/runs/{run_id}/simulate"
#: Routes that take a body or change state: fuzzed again with only invalid requests.
MUTATING = ("POST", "PATCH", "PUT", "DELETE")
#: Tables whose rows a rejected request must leave alone. Samples are left out: the running run's
#: loop appends them 100 times a second whatever the API does.
STATE_TABLES = (models.Study, models.Participant, models.Run, models.Trial, models.Event)

_ROUTES = create_app().openapi()["paths"]
OPERATIONS = sorted(
    f"{method.upper()} {path}"
    for path, item in _ROUTES.items()
    for method in item
    if path.startswith("/api")
)
BODY_OPERATIONS = [op for op in OPERATIONS if op.split()[0] in MUTATING and op != SIMULATE]

_counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
_negative_counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)


@dataclass
class Fuzzed:
    """A served app with a small study in it, and the schemathesis view of its API."""

    ctx: ServerContext
    schema: Any
    #: Existing ids per path parameter name, for steering the fuzzer past the 404s.
    ids: dict[str, list[int]] = field(default_factory=dict)


def _seed(ctx: ServerContext, client: TestClient, *, with_finished: bool) -> dict[str, list[int]]:
    """A study, two participants, one run running on the loop and (optionally) a finished run
    with coded trials and an aborted one; returns the ids that exist."""

    def ok(resp: Any, code: int = 200) -> dict[str, Any]:
        assert resp.status_code == code, resp.text
        body: dict[str, Any] = resp.json()
        return body

    study = ok(client.post("/api/studies", json={"name": "fuzz"}, headers=AUTH), 201)
    p1, p2 = (
        ok(client.post(f"/api/studies/{study['id']}/participants", json={"code": c}, headers=AUTH), 201)
        for c in ("P01", "P02")
    )
    running = ok(
        client.post(f"/api/participants/{p2['id']}/runs", json={"condition": "human"}, headers=AUTH),
        201,
    )
    ok(client.post(f"/api/runs/{running['id']}/start", headers=AUTH))
    run_ids, trial_ids = [running["id"]], []
    if with_finished:
        finished = ok(
            client.post(f"/api/participants/{p1['id']}/runs", json={"condition": "shared"}, headers=AUTH),
            201,
        )
        # A finished run with trials is written directly: simulating one takes tens of seconds.
        with ctx.sessions.begin() as session:
            run = session.get_one(models.Run, finished["id"])
            run.status = "finished"
            run.success, run.grasp_time_s, run.grasp_distance_m, run.input_time_s = 0.5, 12.0, 0.8, 6.0
            for index, (obj, grasp, success) in enumerate(
                (("Egg", "soft", True), ("Chocolate Syrup", "rigid", False))
            ):
                trial = models.Trial(
                    run=run, index=index, object=obj, grasp=grasp, started_t_s=10.0 * index,
                    ended_t_s=10.0 * index + 6.0, auto_success=success,
                    auto_failure_reason=None if success else "dropped", duration_s=6.0,
                    distance_m=0.4, input_time_s=3.0, items_delivered=int(success),
                )  # fmt: skip
                session.add(trial)
            session.flush()
            trial_ids = [t.id for t in run.trials]
        aborted = ok(
            client.post(f"/api/participants/{p1['id']}/runs", json={"condition": "human"}, headers=AUTH),
            201,
        )
        with ctx.sessions.begin() as session:
            session.get_one(models.Run, aborted["id"]).status = "aborted"
        run_ids += [finished["id"], aborted["id"]]
    return {
        "study_id": [study["id"]],
        "participant_id": [p1["id"], p2["id"]],
        "run_id": run_ids,
        "trial_id": trial_ids or [1],
    }


@contextlib_fixture := None  # placeholder removed below
