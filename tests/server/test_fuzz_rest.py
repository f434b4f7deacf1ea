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
import contextlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import schemathesis
import sqlalchemy as sa
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
)

from server.api import schemas
from server.app import create_app
from server.context import ServerContext
from server.db import models
from tests.server.api_fixtures import AUTH, server_context
from tests.server.fuzz_counts import record_counts

pytestmark = pytest.mark.timeout(300)

#: Examples per operation: enough to walk every parameter's edge cases, bounded for `make test`.
MAX_EXAMPLES = 30
#: The simulate route runs a whole simulated run when it hits a ready run: only a few examples,
#: on a server that has no ready run (the happy path is in test_api_flow.py).
SIMULATE_EXAMPLES = 8
SIMULATE = "POST /api/runs/{run_id}/simulate"
#: Routes that change state: fuzzed again with only invalid requests.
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
#: Those with something a client can get wrong besides the token (a body or a path id).
REFUSABLE = [
    op
    for op in OPERATIONS
    if op.split()[0] in MUTATING
    and op != SIMULATE
    and ("requestBody" in _ROUTES[op.split()[1]][op.split()[0].lower()] or "{" in op)
]
#: The routes that read a JSON body, and the schema of the body.
BODY_MODELS: dict[str, type[BaseModel]] = {
    "POST /api/studies": schemas.StudyCreate,
    "POST /api/studies/{study_id}/participants": schemas.ParticipantCreate,
    "POST /api/participants/{participant_id}/runs": schemas.RunCreate,
    "PATCH /api/trials/{trial_id}": schemas.TrialUpdate,
    "POST /api/estop": schemas.EstopRequest,
    "POST /console/link-status": schemas.LinkStatusQuery,
}

_counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
_negative_counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)


@dataclass
class Fuzzed:
    """A served app with a small study in it, and the schemathesis view of its API."""

    backend: str
    ctx: ServerContext
    schema: Any

    def ids(self) -> dict[str, list[int]]:
        """The ids that exist now, per path parameter name (to steer the fuzzer past 404s)."""
        tables = {
            "study_id": models.Study,
            "participant_id": models.Participant,
            "run_id": models.Run,
            "trial_id": models.Trial,
        }
        with self.ctx.sessions() as session:
            found = {
                name: list(session.scalars(sa.select(model.id).order_by(model.id)))
                for name, model in tables.items()
            }
        return {name: ids for name, ids in found.items() if ids}


def _seed(ctx: ServerContext, client: TestClient, *, with_finished: bool) -> None:
    """A study, two participants, one run running on the loop and (optionally) a finished run
    with trials and an aborted one."""

    def ok(resp: Any, code: int = 200) -> dict[str, Any]:
        assert resp.status_code == code, resp.text
        body: dict[str, Any] = resp.json()
        return body

    study = ok(client.post("/api/studies", json={"name": "fuzz"}, headers=AUTH), 201)
    p1, p2 = (
        ok(
            client.post(f"/api/studies/{study['id']}/participants", json={"code": c}, headers=AUTH),
            201,
        )
        for c in ("P01", "P02")
    )
    running = ok(
        client.post(
            f"/api/participants/{p2['id']}/runs", json={"condition": "human"}, headers=AUTH
        ),
        201,
    )
    ok(client.post(f"/api/runs/{running['id']}/start", headers=AUTH))
    if with_finished:
        finished = ok(
            client.post(
                f"/api/participants/{p1['id']}/runs", json={"condition": "shared"}, headers=AUTH
            ),
            201,
        )
        # A finished run with trials is written directly: simulating one takes tens of seconds.
        with ctx.sessions.begin() as session:
            run = session.get_one(models.Run, finished["id"])
            run.status = "finished"
            run.success, run.grasp_time_s, run.grasp_distance_m, run.input_time_s = (
                0.5,
                12.0,
                0.8,
                6.0,
            )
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
        aborted = ok(
            client.post(
                f"/api/participants/{p1['id']}/runs", json={"condition": "human"}, headers=AUTH
            ),
            201,
        )
        with ctx.sessions.begin() as session:
            session.get_one(models.Run, aborted["id"]).status = "aborted"


@contextlib.contextmanager
def _fuzz_server(kind: str, data_dir: Path, *, with_finished: bool) -> Iterator[Fuzzed]:
    with server_context(kind, data_dir) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with TestClient(app) as client:
            _seed(ctx, client, with_finished=with_finished)
        yield Fuzzed(kind, ctx, schemathesis.openapi.from_asgi("/openapi.json", app))


@pytest.fixture(scope="module")
def fuzzed(
    backend: str, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> Iterator[Fuzzed]:
    """The fuzzed server, on SQLite and on the real PostgreSQL (which refuses more strings)."""
    with _fuzz_server(backend, tmp_path_factory.mktemp("fuzz"), with_finished=True) as served:
        yield served
    record_counts(request.config, "rest", _counts)
    record_counts(request.config, "rest_negative", _negative_counts)


@pytest.fixture(scope="module")
def no_ready_run(backend: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fuzzed]:
    """A server whose only run is running, so that simulate never starts a whole run."""
    with _fuzz_server(backend, tmp_path_factory.mktemp("sim"), with_finished=False) as served:
        yield served


def _state(ctx: ServerContext) -> tuple[Any, ...]:
    """Everything a request could change: the rows of every table but samples, and the loop."""
    # Events the loop records go through the database worker: let them land first.
    ctx.db.flush(10.0)
    with ctx.sessions() as session:
        rows = tuple(
            tuple(tuple(r) for r in session.execute(sa.select(model.__table__)).all())
            for model in STATE_TABLES
        )
    loop = ctx.loop
    return rows, loop.station.controller.estop, loop.active_run_id, loop.active_status


def _operation(served: Fuzzed, label: str) -> Any:
    method, path = label.split(" ", 1)
    return served.schema[path][method]


def _cases(served: Fuzzed, label: str, mode: schemathesis.GenerationMode) -> st.SearchStrategy[Any]:
    """Cases for one operation: half with generated path ids, half with ids that exist."""
    operation = _operation(served, label)
    names = [p.name for p in operation.path_parameters]
    ids = served.ids()
    known = {n: ids[n] for n in names if n in ids}
    generated = operation.as_strategy(generation_mode=mode)
    if not known:
        return generated
    existing = st.fixed_dictionaries({n: st.sampled_from(v) for n, v in known.items()}).flatmap(
        lambda fixed: operation.as_strategy(generation_mode=mode, path_parameters=fixed)
    )
    return st.one_of(generated, existing)


def _fuzz(
    served: Fuzzed,
    label: str,
    *,
    mode: schemathesis.GenerationMode,
    checks: list[Callable[..., Any]],
    counts: collections.Counter[str],
    max_examples: int,
    rejected_only: bool = False,
) -> None:
    failures: list[str] = []

    @hypothesis.settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @hypothesis.given(case=_cases(served, label, mode))
    def run(case: Any) -> None:
        if rejected_only and served.schema.is_security_param_negated(case):
            # A wrong token is a 401 whatever else is wrong (test_security.py covers tokens):
            # spend the examples on what the route itself must refuse.
            hypothesis.reject()
        counts["tried"] += 1
        before = _state(served.ctx)
        # The admin token on every request, unless the case is about a broken token.
        auth = {} if served.schema.is_security_param_negated(case) else AUTH
        try:
            response = case.call(headers=auth)
        except Exception as exc:  # an exception out of the app is a 500 the client never saw
            counts["exception"] += 1
            failures.append(f"{type(exc).__name__}: {exc}\n{case.as_curl_command(headers=auth)}")
            return
        status = response.status_code
        counts[f"{status // 100}xx"] += 1
        try:
            case.validate_response(response, checks=checks, headers=auth)
        except Exception as exc:
            failures.append(str(exc)[:2000])
        if rejected_only and not 400 <= status < 500:
            failures.append(
                f"invalid request answered {status}: {case.as_curl_command(headers=auth)}"
            )
        if 400 <= status < 500 and _state(served.ctx) != before:
            failures.append(
                f"a rejected request ({status}) changed the state: "
                f"{case.as_curl_command(headers=auth)}\n{response.text[:500]}"
            )

    run()
    assert not failures, f"{len(failures)} failures, first:\n" + "\n---\n".join(failures[:3])


@pytest.mark.parametrize("label", [op for op in OPERATIONS if op != SIMULATE])
def test_every_route_answers_valid_requests_without_a_server_error(
    fuzzed: Fuzzed, label: str
) -> None:
    _fuzz(
        fuzzed,
        label,
        mode=schemathesis.GenerationMode.POSITIVE,
        checks=[not_a_server_error, response_schema_conformance, content_type_conformance],
        counts=_counts[f"{label} [{fuzzed.backend}]"],
        max_examples=MAX_EXAMPLES,
    )


def test_simulate_is_fuzzed_a_little_without_a_server_error(no_ready_run: Fuzzed) -> None:
    _fuzz(
        no_ready_run,
        SIMULATE,
        mode=schemathesis.GenerationMode.POSITIVE,
        checks=[not_a_server_error, response_schema_conformance, content_type_conformance],
        counts=_counts[f"{SIMULATE} [{no_ready_run.backend}]"],
        max_examples=SIMULATE_EXAMPLES,
    )
    # Every run on this server is running: nothing was simulated.
    with no_ready_run.ctx.sessions() as session:
        statuses = set(session.scalars(sa.select(models.Run.status)))
    assert statuses == {"running"}


@pytest.mark.parametrize("label", REFUSABLE)
def test_an_invalid_request_is_a_4xx_and_changes_nothing(fuzzed: Fuzzed, label: str) -> None:
    _fuzz(
        fuzzed,
        label,
        mode=schemathesis.GenerationMode.NEGATIVE,
        checks=[not_a_server_error, negative_data_rejection, response_schema_conformance],
        counts=_negative_counts[f"{label} [{fuzzed.backend}]"],
        max_examples=MAX_EXAMPLES,
        rejected_only=True,
    )


#: Body fields stored in a text column (and so refused with a NUL in them).
TEXT_COLUMNS = {
    "POST /api/studies": ("name",),
    "POST /api/studies/{study_id}/participants": ("code",),
    "PATCH /api/trials/{trial_id}": ("failure_reason", "note"),
}
#: Leading whitespace (still JSON) that marks the NUL probes.
NUL_PROBE = b" \t "


def _is_valid_body(label: str, body: bytes) -> bool:
    try:
        BODY_MODELS[label].model_validate(json.loads(body))
    except (ValueError, ValidationError, RecursionError):
        return False
    return True


def test_every_route_with_a_body_is_fuzzed_with_junk() -> None:
    with_body = {
        f"{method.upper()} {path}"
        for path, item in _ROUTES.items()
        for method, operation in item.items()
        if "requestBody" in operation
    }
    assert with_body == set(BODY_MODELS)


@pytest.mark.parametrize("label", sorted(BODY_MODELS))
def test_junk_bodies_are_a_4xx_and_change_nothing(fuzzed: Fuzzed, label: str) -> None:
    """Bodies that are not what the schema says at all: any JSON, broken JSON, wrong encoding."""
    method, path = label.split(" ", 1)
    ids = {name: values[0] for name, values in fuzzed.ids().items()}
    url = path.format(**ids)
    counts = _negative_counts[f"{label} (junk body) [{fuzzed.backend}]"]
    junk_json = st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=50),
        lambda inner: (
            st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5)
        ),
        max_leaves=20,
    )
    raw = st.binary(max_size=200) | st.sampled_from(
        [b"", b"{", b"null", b'{"code": NaN}', b'{"name": Infinity}', b"[" * 5000, b"\xff\xfe"]
    )
    failures: list[str] = []
    with TestClient(fuzzed.schema.app, raise_server_exceptions=False) as client:

        @hypothesis.settings(
            max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
            suppress_health_check=list(HealthCheck),
        )  # fmt: skip
        @hypothesis.given(body=junk_json.map(lambda v: json.dumps(v).encode()) | raw)
        def run(body: bytes) -> None:
            # A valid body may change the state; stored text with a NUL is never valid (below).
            if not body.startswith(NUL_PROBE) and _is_valid_body(label, body):
                return
            counts["tried"] += 1
            before = _state(fuzzed.ctx)
            resp = client.request(
                method, url, content=body, headers={**AUTH, "Content-Type": "application/json"}
            )
            counts[f"{resp.status_code // 100}xx"] += 1
            if not 400 <= resp.status_code < 500:
                failures.append(f"{body[:200]!r} -> {resp.status_code} {resp.text[:200]}")
            elif _state(fuzzed.ctx) != before:
                failures.append(f"{body[:200]!r} -> {resp.status_code} changed the state")
            elif "detail" not in resp.json():
                failures.append(f"{body[:200]!r} -> {resp.status_code} without a detail")

        # Each stored text field with a NUL in it: PostgreSQL cannot store one (it was a 500).
        for field_name in TEXT_COLUMNS.get(label, ()):
            nul = NUL_PROBE + json.dumps({field_name: "P\u0000"}).encode()
            run = hypothesis.example(body=nul)(run)
        run()
    assert not failures, "\n".join(failures[:5])
