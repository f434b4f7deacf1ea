"""The whole REST flow through the app, on SQLite and on the real PostgreSQL.

study → two participants (counterbalanced) → runs → simulated runs → run with metrics and trials →
the experimenter's coding → results JSON → exports, with metrics recomputed from the exported raw
samples; plus auth on every route and bad input that must never be a 500.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from studies.metrics import run_metrics
from studies.protocol import load_protocol
from studies.runner import participant_skill, simulate_run
from tests.server.api_fixtures import AUTH, server_context

pytestmark = pytest.mark.timeout(240)

REPO_ROOT = Path(__file__).resolve().parents[2]
RESULTS_SCHEMA = json.loads((REPO_ROOT / "studies" / "results.schema.json").read_text())

RUN_COLUMNS = [
    "run_id", "participant", "condition", "status", "started_at", "finished_at", "success",
    "grasp_time_s", "grasp_distance_m", "input_time_s",
]  # fmt: skip
TRIAL_COLUMNS = [
    "trial_id", "run_id", "object", "grasp", "success", "failure_reason", "duration_s",
    "distance_m", "input_time_s",
]  # fmt: skip
SAMPLE_COLUMNS = [
    "run_id", "t_s", "ee_x_m", "ee_y_m", "ee_z_m", "force_n", "pressure_psi", "alpha",
    "input_active", "over_table",
]  # fmt: skip


@dataclass
class Flow:
    backend: str
    client: TestClient
    study: dict[str, Any]
    participants: list[dict[str, Any]]
    order_conflict: Any
    #: The simulated runs as the simulate route returned them, in the order they ran.
    runs: list[dict[str, Any]] = field(default_factory=list)
    created: list[dict[str, Any]] = field(default_factory=list)


@pytest.fixture(scope="module")
def flow(backend: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Flow]:
    """A study piloted through the API: on SQLite one participant in both conditions, on
    PostgreSQL one run (simulated runs take tens of seconds each)."""
    with server_context(backend, tmp_path_factory.mktemp("server")) as ctx:
        app = create_app(ctx.settings, context=ctx)
        # Server errors come back as 500 responses instead of exceptions, as a browser sees them.
        with TestClient(app, raise_server_exceptions=False) as client:
            study = client.post("/api/studies", json={"name": "pilot"}, headers=AUTH)
            assert study.status_code == 201, study.text
            participants = []
            for code in ("P01", "P02"):
                resp = client.post(
                    f"/api/studies/{study.json()['id']}/participants",
                    json={"code": code},
                    headers=AUTH,
                )
                assert resp.status_code == 201, resp.text
                participants.append(resp.json())
            p1 = participants[0]
            # P01 starts with shared control: a human run first breaks the order.
            conflict = client.post(
                f"/api/participants/{p1['id']}/runs", json={"condition": "human"}, headers=AUTH
            )
            result = Flow(backend, client, study.json(), participants, conflict)
            conditions = p1["condition_order"] if backend == "sqlite" else p1["condition_order"][:1]
            for seed, condition in enumerate(conditions, start=11):
                created = client.post(
                    f"/api/participants/{p1['id']}/runs",
                    json={"condition": condition, "seed": seed},
                    headers=AUTH,
                )
                assert created.status_code == 201, created.text
                result.created.append(created.json())
                simulated = client.post(f"/api/runs/{created.json()['id']}/simulate", headers=AUTH)
                assert simulated.status_code == 200, simulated.text
                result.runs.append(simulated.json())
            yield result


def _api_operations(flow: Flow) -> list[tuple[str, str]]:
    """Every (method, path template) of the REST API, from the OpenAPI document."""
    paths = flow.client.app.openapi()["paths"]  # type: ignore[attr-defined]
    return [
        (method.upper(), path)
        for path, operations in paths.items()
        if path.startswith("/api")
        for method in operations
    ]


def _url_for(path: str, flow: Flow) -> str:
    run = flow.runs[0]
    values = {
        "study_id": flow.study["id"],
        "participant_id": flow.participants[0]["id"],
        "run_id": run["id"],
        "trial_id": run["trials"][0]["id"],
        "kind": "runs" if "export" in path else "metrics",
        "fmt": "csv",
    }
    return path.format(**values)


def test_health_needs_no_token(flow: Flow) -> None:
    resp = flow.client.get("/api/health")
    assert resp.status_code == 200
    assert resp.json() == {"status": "ok"}


def test_every_other_route_refuses_a_missing_or_wrong_token(flow: Flow) -> None:
    operations = [op for op in _api_operations(flow) if op[1] != "/api/health"]
    assert len(operations) >= 15
    for method, path in operations:
        url = _url_for(path, flow)
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic x"}):
            resp = flow.client.request(method, url, headers=headers, json={})
            assert resp.status_code == 401, (method, url, headers, resp.text)
            assert "detail" in resp.json()


def test_study_carries_its_protocol(flow: Flow) -> None:
    study = flow.study
    assert study["protocol"] == "riso-2023"
    assert study["conditions"] == ["human", "shared"]
    assert len(study["objects"]) == 15
    assert 0.0 <= study["alpha"] <= 1.0 and study["beta"] > 0.0
    listed = flow.client.get("/api/studies", headers=AUTH).json()
    assert [s["id"] for s in listed] == [study["id"]]
    one = flow.client.get(f"/api/studies/{study['id']}", headers=AUTH).json()
    assert one["participants"] == 2


def test_participants_are_counterbalanced(flow: Flow) -> None:
    p1, p2 = flow.participants
    assert p1["condition_order"] == ["shared", "human"]
    assert p2["condition_order"] == ["human", "shared"]


def test_a_run_that_breaks_the_order_is_refused(flow: Flow) -> None:
    assert flow.order_conflict.status_code == 409
    assert "counterbalancing" in flow.order_conflict.json()["detail"]
    p1 = flow.client.get(f"/api/participants/{flow.participants[0]['id']}", headers=AUTH).json()
    # The refused request created nothing: only the runs the flow simulated exist.
    assert p1["runs"] == [r["id"] for r in flow.runs]
    # Repeating a finished condition breaks the order too.
    again = flow.client.post(
        f"/api/participants/{p1['id']}/runs", json={"condition": "shared"}, headers=AUTH
    )
    assert again.status_code == 409


def test_a_participant_code_that_differs_only_in_case_is_refused(flow: Flow) -> None:
    study_id = flow.study["id"]
    url = f"/api/studies/{study_id}/participants"
    before = flow.client.get(url, headers=AUTH).json()
    for code in ("P01", "p01"):
        resp = flow.client.post(url, json={"code": code}, headers=AUTH)
        assert resp.status_code == 409, (code, resp.text)
        assert "already in this study" in resp.json()["detail"]
    assert "as 'P01'" in resp.json()["detail"]  # the typed code named beside the stored one
    # Refused, nothing was added.
    assert flow.client.get(url, headers=AUTH).json() == before


def test_a_new_run_is_ready_with_an_operator_token(flow: Flow) -> None:
    created = flow.created[0]
    assert created["status"] == "ready"
    assert len(created["operator_token"]) >= 20
    assert created["condition"] == "shared"
    assert created["metrics"]["grasp_time_s"] is None


def test_a_simulated_run_is_finished_with_metrics_and_trials(flow: Flow) -> None:
    names = {o["name"] for o in flow.study["objects"]}
    for simulated in flow.runs:
        run = flow.client.get(f"/api/runs/{simulated['id']}", headers=AUTH).json()
        assert run["status"] == "finished"
        assert run["simulated"] is True
        m = run["metrics"]
        assert 0.0 <= m["success"] <= 1.0
        assert m["grasp_time_s"] > 0.0 and m["grasp_distance_m"] > 0.0
        assert 0.0 < m["input_time_s"] <= m["grasp_time_s"] + 1e-9
        assert m == simulated["metrics"]
        trials = run["trials"]
        assert len(trials) >= 1
        assert {t["object"] for t in trials} - {""} <= names
        assert all(t["auto_success"] is not None for t in trials)
        assert [t["id"] for t in trials] == [t["id"] for t in simulated["trials"]]
        # Uncoded, a trial's outcome is the automatic one. The simulate response is checked, as
        # the stored trials may already carry the coding of the experimenter's test (the module's
        # tests share the flow, in any order); the uncoded ones among them are checked too.
        assert all(t["success"] == t["auto_success"] for t in simulated["trials"])
        uncoded = [t for t in trials if t["coded_success"] is None]
        assert all(t["success"] == t["auto_success"] for t in uncoded)
        # The stored success is the share of the run's objects delivered.
        delivered = {t["object"] for t in trials if t["auto_success"]}
        assert m["success"] == pytest.approx(len(delivered) / run["n_objects"])


def test_a_dashboard_run_is_the_run_riso_simulate_study_gives(flow: Flow) -> None:
    """One simulated-run loop: the server's run equals studies.runner.simulate_run for the same
    skill (the study's id and the participant's position) and seed."""
    simulated = flow.runs[0]
    created = flow.created[0]
    run = flow.client.get(f"/api/runs/{simulated['id']}", headers=AUTH).json()
    expected = simulate_run(
        load_protocol(flow.study["protocol"]),
        run["condition"],
        participant_skill(flow.study["id"], flow.participants[0]["position"]),
        created["seed"],
    )
    # A trial in which no object was lifted is kept on record with an empty object (an attempt
    # that reached nothing); the study runner's trial list holds the objects' trials only.
    assert [(t["object"], t["auto_success"]) for t in run["trials"] if t["object"]] == [
        (t.object, t.success) for t in expected.trials
    ]
    m = run["metrics"]
    assert m["success"] == pytest.approx(expected.success)
    # Samples are stored as float32 and the server records one more (input-free) tick that
    # reports a trial given up at the end: the metrics agree closely, not to the last bit.
    for name in ("grasp_time_s", "grasp_distance_m", "input_time_s"):
        assert m[name] == pytest.approx(getattr(expected, name), rel=1e-3), name


def test_results_validate_against_the_schema(flow: Flow) -> None:
    resp = flow.client.get(f"/api/studies/{flow.study['id']}/results", headers=AUTH)
    assert resp.status_code == 200
    results = resp.json()
    jsonschema.Draft202012Validator(RESULTS_SCHEMA).validate(results)
    assert results["conditions"] == ["human", "shared"]
    assert len(results["objects"]) == 15
    if flow.backend == "sqlite":
        # One participant did both conditions: their runs are the means.
        assert results["participants"] == 1
        by_condition = {r["condition"]: r for r in flow.runs}
        for metric in ("grasp_time_s", "grasp_distance_m", "input_time_s"):
            for condition in ("human", "shared"):
                stored = by_condition[condition]["metrics"][metric]
                got = results["metrics"][metric][condition]["mean"]
                assert got == pytest.approx(stored)
    else:
        assert results["participants"] == 0


def _csv(flow: Flow, kind: str) -> list[dict[str, str]]:
    resp = flow.client.get(f"/api/studies/{flow.study['id']}/export/{kind}.csv", headers=AUTH)
    assert resp.status_code == 200
    assert resp.headers["content-type"].startswith("text/csv")
    assert f"{kind}.csv" in resp.headers["content-disposition"]
    return list(csv.DictReader(io.StringIO(resp.text)))


def _json(flow: Flow, kind: str) -> list[dict[str, Any]]:
    resp = flow.client.get(f"/api/studies/{flow.study['id']}/export/{kind}.json", headers=AUTH)
    assert resp.status_code == 200
    assert resp.headers["content-type"].startswith("application/json")
    rows: list[dict[str, Any]] = resp.json()
    return rows


@pytest.mark.parametrize(
    ("kind", "columns"),
    [("runs", RUN_COLUMNS), ("trials", TRIAL_COLUMNS), ("samples", SAMPLE_COLUMNS)],
)
def test_exports_have_the_contract_columns(flow: Flow, kind: str, columns: list[str]) -> None:
    csv_rows = _csv(flow, kind)
    json_rows = _json(flow, kind)
    assert len(csv_rows) == len(json_rows) > 0
    assert set(columns) <= set(csv_rows[0])
    assert set(columns) <= set(json_rows[0])
    run_ids = {r["id"] for r in flow.runs}
    assert {int(r["run_id"]) for r in csv_rows} == run_ids
    assert {r["run_id"] for r in json_rows} == run_ids
    if kind == "runs":
        assert {r["status"] for r in json_rows} == {"finished"}
    if kind == "trials":
        n_trials = sum(len(r["trials"]) for r in flow.runs)
        assert len(csv_rows) == n_trials


def test_metrics_recomputed_from_exported_samples_match_the_stored_ones(flow: Flow) -> None:
    samples = _csv(flow, "samples")
    trials = _json(flow, "trials")
    for run in flow.runs:
        rows = [r for r in samples if int(r["run_id"]) == run["id"]]
        t_s = np.array([float(r["t_s"]) for r in rows])
        # t_s is seconds since the run started, at the loop's period.
        assert 0.0 <= t_s[0] < 0.05
        assert np.all(np.diff(t_s) > 0)
        assert set(r["input_active"] for r in rows) <= {"0", "1"}
        delivered = {t["object"] for t in trials if t["run_id"] == run["id"] and t["auto_success"]}
        recomputed = run_metrics(
            t_s=t_s,
            ee_m=np.array([[float(r[f"ee_{a}_m"]) for a in "xyz"] for r in rows]),
            input_active=np.array([r["input_active"] == "1" for r in rows]),
            over_table=np.array([r["over_table"] == "1" for r in rows]),
            n_objects=run["n_objects"],
            n_success=len(delivered),
        )
        stored = run["metrics"]
        # The export rounds to the sensors' resolution (10 µm, 0.1 ms: server/db/export.py
        # SAMPLE_DIGITS), so the metrics agree to what that rounding allows, not bit for bit.
        assert recomputed.success == pytest.approx(stored["success"])
        assert recomputed.grasp_time_s == pytest.approx(stored["grasp_time_s"], rel=1e-3)
        assert recomputed.grasp_distance_m == pytest.approx(stored["grasp_distance_m"], rel=1e-3)
        assert recomputed.input_time_s == pytest.approx(stored["input_time_s"], rel=1e-3)


def test_the_experimenters_coding_overrides_and_both_outcomes_are_kept(flow: Flow) -> None:
    run = flow.runs[0]
    trial = next(t for t in run["trials"] if t["auto_success"])
    resp = flow.client.patch(
        f"/api/trials/{trial['id']}",
        json={"success": False, "failure_reason": "slipped", "note": "dropped at the bin"},
        headers=AUTH,
    )
    assert resp.status_code == 200, resp.text
    coded = resp.json()
    assert coded["success"] is False and coded["failure_reason"] == "slipped"
    assert coded["auto_success"] is True and coded["auto_failure_reason"] is None
    assert coded["coded_success"] is False and coded["note"] == "dropped at the bin"
    stored = flow.client.get(f"/api/runs/{run['id']}", headers=AUTH).json()
    again = next(t for t in stored["trials"] if t["id"] == trial["id"])
    assert again["success"] is False and again["auto_success"] is True
    exported = next(t for t in _json(flow, "trials") if t["trial_id"] == trial["id"])
    assert exported["success"] == 0 and exported["auto_success"] == 1
    if flow.backend == "sqlite":
        # The coded outcome is what the results count.
        results = flow.client.get(f"/api/studies/{flow.study['id']}/results", headers=AUTH).json()
        others = [t for t in run["trials"] if t["object"] == trial["object"] and t is not trial]
        if not any(t["auto_success"] for t in others):
            assert results["per_object_success"][run["condition"]][trial["object"]] == 0.0
    # Coded back to what it was: the module's tests share the flow, in any order, and the run's
    # own success follows the coding.
    back = flow.client.patch(f"/api/trials/{trial['id']}", json={"success": True}, headers=AUTH)
    assert back.status_code == 200, back.text


def test_a_coded_outcome_moves_the_runs_own_success_and_a_reason_alone_recodes_a_failure(
    flow: Flow,
) -> None:
    run = flow.runs[-1]
    stored = flow.client.get(f"/api/runs/{run['id']}", headers=AUTH).json()
    delivered = next(t for t in stored["trials"] if t["success"] and t["object"])
    resp = flow.client.patch(
        f"/api/trials/{delivered['id']}", json={"success": False, "failure_reason": "x"},
        headers=AUTH,
    )  # fmt: skip
    assert resp.status_code == 200, resp.text
    after = flow.client.get(f"/api/runs/{run['id']}", headers=AUTH).json()
    objects = {t["object"] for t in after["trials"] if t["success"] and t["object"]}
    expected = len(objects) / after["n_objects"]
    # The run's own figure, its export row and the results all count the coding.
    assert after["metrics"]["success"] == pytest.approx(expected)
    assert expected < stored["metrics"]["success"] or delivered["object"] in objects
    exported = next(r for r in _json(flow, "runs") if r["run_id"] == run["id"])
    assert exported["success"] == pytest.approx(expected)
    # A reason alone on a failed trial recodes why it failed, and shows as its reason.
    reason = flow.client.patch(
        f"/api/trials/{delivered['id']}", json={"failure_reason": "slid off the pad"}, headers=AUTH
    )
    assert reason.status_code == 200, reason.text
    assert reason.json()["success"] is False
    assert reason.json()["failure_reason"] == "slid off the pad"
    exported_trial = next(t for t in _json(flow, "trials") if t["trial_id"] == delivered["id"])
    assert exported_trial["failure_reason"] == "slid off the pad"
    # A trial that succeeded has no failure reason to recode: refused, and nothing changes.
    flow.client.patch(f"/api/trials/{delivered['id']}", json={"success": True}, headers=AUTH)
    refused = flow.client.patch(
        f"/api/trials/{delivered['id']}", json={"failure_reason": "?"}, headers=AUTH
    )
    assert refused.status_code == 409, refused.text
    restored = flow.client.get(f"/api/runs/{run['id']}", headers=AUTH).json()
    assert restored["metrics"]["success"] == pytest.approx(stored["metrics"]["success"])


def _bad_requests(flow: Flow) -> list[tuple[str, str, Any]]:
    study, run = flow.study["id"], flow.runs[0]
    participant, trial = flow.participants[1]["id"], run["trials"][0]["id"]
    return [
        ("POST", "/api/studies", {"name": "x", "unknown": 1}),
        ("POST", "/api/studies", {"name": 5}),
        ("POST", "/api/studies", {"name": ""}),
        ("POST", "/api/studies", {"name": "x", "protocol": "other"}),
        ("POST", "/api/studies", "not json"),
        ("POST", "/api/studies", [1, 2]),
        ("GET", "/api/studies/abc", None),
        ("GET", "/api/studies/999999", None),
        ("GET", "/api/studies/-1", None),
        ("GET", "/api/studies/99999999999999999999999", None),
        ("GET", "/api/studies/9223372036854775808", None),
        ("GET", "/api/studies/2147483648", None),
        ("POST", f"/api/studies/{study}/participants", {"code": "P 03"}),
        ("POST", f"/api/studies/{study}/participants", {"code": "P01"}),
        ("POST", f"/api/studies/{study}/participants", {"code": ["P03"]}),
        ("POST", "/api/studies/999999/participants", {"code": "P09"}),
        ("GET", "/api/participants/999999", None),
        ("POST", f"/api/participants/{participant}/runs", {"condition": "robot"}),
        ("POST", f"/api/participants/{participant}/runs", {"condition": "human", "seed": -1}),
        ("POST", f"/api/participants/{participant}/runs", {"condition": "human", "seed": "x"}),
        ("POST", f"/api/participants/{participant}/runs", {"condition": "human", "x": 1}),
        ("POST", "/api/participants/999999/runs", {"condition": "human"}),
        ("GET", "/api/runs/999999", None),
        ("GET", "/api/runs/1.5", None),
        ("POST", f"/api/runs/{run['id']}/simulate", None),
        ("POST", f"/api/runs/{run['id']}/start", None),
        ("POST", f"/api/runs/{run['id']}/finish", None),
        ("POST", "/api/runs/999999/simulate", None),
        ("GET", f"/api/runs/{run['id']}/state", None),
        ("GET", "/api/runs/999999/state", None),
        ("PATCH", f"/api/trials/{trial}", {"success": "maybe"}),
        ("PATCH", f"/api/trials/{trial}", {"bogus": True}),
        ("PATCH", f"/api/trials/{trial}", {"note": "x" * 5000}),
        ("PATCH", "/api/trials/999999", {"success": True}),
        ("GET", "/api/studies/999999/results", None),
        ("GET", f"/api/studies/{study}/export/bogus.csv", None),
        ("GET", f"/api/studies/{study}/export/runs.xml", None),
        ("GET", "/api/studies/999999/export/runs.csv", None),
        ("GET", f"/api/studies/{study}/figures/bogus.svg", None),
        ("POST", "/api/estop", {"source": 5}),
        ("POST", "/api/estop", {"source": "x", "extra": 1}),
    ]


def test_bad_input_gets_a_4xx_with_a_json_detail(flow: Flow) -> None:
    failures = []
    for method, url, body in _bad_requests(flow):
        if isinstance(body, str):
            resp = flow.client.request(
                method, url, content=body, headers={**AUTH, "Content-Type": "application/json"}
            )
        else:
            resp = flow.client.request(method, url, json=body, headers=AUTH)
        ok = 400 <= resp.status_code < 500
        try:
            ok = ok and "detail" in resp.json()
        except ValueError:
            ok = False
        if not ok:
            failures.append((method, url, resp.status_code, resp.text[:200]))
    assert failures == []
    # None of it changed the study.
    participants = flow.client.get(
        f"/api/studies/{flow.study['id']}/participants", headers=AUTH
    ).json()
    assert [p["code"] for p in participants] == ["P01", "P02"]
    assert participants[1]["runs"] == []


def test_results_and_run_exports_carry_the_provenance(flow: Flow) -> None:
    results = flow.client.get(f"/api/studies/{flow.study['id']}/results", headers=AUTH).json()
    prov = results["provenance"]
    protocol_file = REPO_ROOT / "studies" / "riso_2023" / "protocol.toml"
    assert prov["protocol"]["name"] == "riso-2023"
    assert prov["protocol"]["sha256"] == hashlib.sha256(protocol_file.read_bytes()).hexdigest()
    assert prov["dependencies"]["numpy"] == np.__version__
    assert prov["controller"]["shared"]["mode"] == "shared"
    assert prov["controller"]["human"]["alpha"] == 1.0
    assert prov["code"]["git_commit"] or prov["code"]["package_version"]
    # Each finished run records the code it ran with, in the results and in both run exports.
    assert {r["run_id"] for r in prov["runs"]} == {r["id"] for r in flow.runs}
    assert all(r["code"] == prov["code"] for r in prov["runs"])
    for row in _csv(flow, "runs"):
        run_prov = json.loads(row["provenance"])
        assert run_prov["protocol"]["sha256"] == prov["protocol"]["sha256"]
        assert set(run_prov["controller"]) == {row["condition"]}
        assert row["code_version"] == (
            prov["code"]["git_commit"] or prov["code"]["package_version"]
        )
    assert all(json.loads(r["provenance"])["dependencies"] for r in _json(flow, "runs"))


@pytest.mark.parametrize(
    ("method", "path", "body", "what"),
    [
        ("GET", "/api/studies/999999", None, "study 999999"),
        ("GET", "/api/studies/999999/participants", None, "study 999999"),
        ("POST", "/api/studies/999999/participants", {"code": "P99"}, "study 999999"),
        ("GET", "/api/participants/999999", None, "participant 999999"),
        ("POST", "/api/participants/999999/runs", {"condition": "human"}, "participant 999999"),
        ("GET", "/api/runs/999999", None, "run 999999"),
        ("POST", "/api/runs/999999/start", None, "run 999999"),
        ("GET", "/api/runs/999999/state", None, "run 999999"),
        ("POST", "/api/runs/999999/operator-token", None, "run 999999"),
        ("PATCH", "/api/trials/999999", {"note": "x"}, "trial 999999"),
        ("GET", "/api/studies/999999/results", None, "study 999999"),
        ("GET", "/api/studies/999999/export/runs.csv", None, "study 999999"),
    ],
)
def test_a_missing_resource_is_a_404_naming_it(
    flow: Flow, method: str, path: str, body: Any, what: str
) -> None:
    # One handler (server.app) turns the data layer's NotFound into this, for every route.
    resp = flow.client.request(method, path, json=body, headers=AUTH)
    assert resp.status_code == 404, resp.text
    assert resp.json() == {"detail": f"{what} not found"}
