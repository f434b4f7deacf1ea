"""Tokens, binding and pseudonymity (issue 8, item 4; CONTRACTS.md §3-4).

The admin token guards the REST API; each run has its own operator token that opens only that
run's socket, only while the run is ready or running, and never reaches an admin route. The server
listens on loopback unless told otherwise, the 3D view (no authentication of its own) stays on
loopback, and participants are known only by a pseudonymous code.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import stat
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server import main
from server.api.routes.operator_ws import CLOSE_UNAUTHORISED
from server.app import create_app
from server.config import Settings
from server.context import ServerContext
from server.db import models
from server.security import hash_token, resolve_admin_token, tokens_equal
from tests.server.api_fixtures import ADMIN_TOKEN, AUTH, server_context

pytestmark = pytest.mark.timeout(120)

FORWARD = [0.0, -1.0, 0.0, 0.0]


def gamepad(seq: int, axes: list[float]) -> str:
    return json.dumps(
        {"type": "gamepad", "seq": seq, "t_ms": 0.0, "axes": axes, "buttons": [0.0] * 17}
    )


@dataclass
class Served:
    ctx: ServerContext
    client: TestClient
    study_id: int
    #: The run on the robot (running) and a second participant's run (ready), as created.
    running: dict[str, Any]
    ready: dict[str, Any]

    def new_participant(self, code: str) -> dict[str, Any]:
        resp = self.client.post(
            f"/api/studies/{self.study_id}/participants", json={"code": code}, headers=AUTH
        )
        assert resp.status_code == 201, resp.text
        body: dict[str, Any] = resp.json()
        return body

    def new_run(self, code: str) -> dict[str, Any]:
        p = self.new_participant(code)
        resp = self.client.post(
            f"/api/participants/{p['id']}/runs",
            json={"condition": p["condition_order"][0]},
            headers=AUTH,
        )
        assert resp.status_code == 201, resp.text
        body: dict[str, Any] = resp.json()
        return body


@contextlib.contextmanager
def serve(data_dir: Path) -> Iterator[Served]:
    """A server on SQLite in ``data_dir`` with one running run and one ready run."""
    with server_context("sqlite", data_dir) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with TestClient(app) as client:
            study = client.post("/api/studies", json={"name": "sec"}, headers=AUTH).json()
            s = Served(ctx, client, study["id"], {}, {})
            s.running = s.new_run("P01")
            started = client.post(f"/api/runs/{s.running['id']}/start", headers=AUTH)
            assert started.json()["status"] == "running", started.text
            s.ready = s.new_run("P02")
            yield s


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """Shared by the module's tests, which leave its running run running."""
    with serve(Path(tmp_path_factory.mktemp("security"))) as s:
        yield s


@pytest.fixture
def served_alone(tmp_path: Path) -> Iterator[Served]:
    """A server of the test's own, for a test that ends the running run."""
    with serve(tmp_path) as s:
        yield s


def refused(client: TestClient, token: str) -> bool:
    """Whether the operator socket refuses ``token`` (closed with 4401 before accepting)."""
    try:
        with client.websocket_connect(f"/ws/operator?token={token}") as ws:
            ws.send_text(json.dumps({"type": "ping", "t_ms": 0.0}))
            ws.receive_text()
    except WebSocketDisconnect as exc:
        assert exc.code == CLOSE_UNAUTHORISED
        return True
    return False


def wait_applied(ctx: ServerContext, seq: int, timeout_s: float = 0.3) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ctx.loop.view.seq == seq:
            return True
        time.sleep(0.005)
    return False


# --- the admin token -------------------------------------------------------------------------
def test_an_operator_token_is_no_admin_token(served: Served) -> None:
    paths = served.client.app.openapi()["paths"]  # type: ignore[attr-defined]
    values = {
        "study_id": served.study_id,
        "participant_id": served.running["participant_id"],
        "run_id": served.running["id"],
        "trial_id": 1,
        "kind": "runs",
        "fmt": "csv",
    }
    tried = 0
    for path, operations in paths.items():
        if not path.startswith("/api") or path == "/api/health":
            continue
        for method in operations:
            url = path.replace("{kind}", "runs" if "export" in path else "metrics")
            url = url.format(**values)
            for token in (served.running["operator_token"], served.ready["operator_token"]):
                resp = served.client.request(
                    method, url, headers={"Authorization": f"Bearer {token}"}, json={}
                )
                assert resp.status_code == 401, (method, url, resp.text)
                tried += 1
    assert tried >= 2 * 20
    # Nothing happened on the robot: the run is still running, the e-stop is released.
    run = served.client.get(f"/api/runs/{served.running['id']}", headers=AUTH).json()
    assert run["status"] == "running"
    assert served.ctx.loop.station.controller.estop is False


def test_the_admin_token_opens_no_socket(served: Served) -> None:
    assert refused(served.client, ADMIN_TOKEN)


def test_tokens_equal_compares_whole_tokens() -> None:
    token = secrets.token_urlsafe(32)
    assert tokens_equal(token, token)
    assert tokens_equal(str(token), "".join(token))  # equal text, different objects
    assert not tokens_equal(None, token)
    assert not tokens_equal("", token)
    assert not tokens_equal(token[:-1], token)
    assert not tokens_equal(token + "x", token)
    assert not tokens_equal(token[:-1] + ("A" if token[-1] != "A" else "B"), token)
    assert not tokens_equal(token.upper() if token != token.upper() else token.lower(), token)
    # Non-ASCII input is compared, not an error (hmac.compare_digest refuses non-ASCII str).
    assert not tokens_equal("é" * len(token), token)
    assert tokens_equal("é", "é")


def test_a_wrong_admin_token_of_the_right_length_is_refused(served: Served) -> None:
    wrong = ADMIN_TOKEN[:-1] + ("y" if ADMIN_TOKEN[-1] != "y" else "z")
    assert len(wrong) == len(ADMIN_TOKEN)
    for token in (wrong, "x" * len(ADMIN_TOKEN)):
        resp = served.client.get("/api/studies", headers={"Authorization": f"Bearer {token}"})
        assert resp.status_code == 401


def test_a_generated_admin_token_file_is_private(tmp_path: Path) -> None:
    admin = resolve_admin_token(env_token=None, data_dir=tmp_path)
    assert admin.source == "generated" and admin.path is not None
    assert stat.S_IMODE(admin.path.stat().st_mode) == 0o600
    assert admin.token not in admin.describe_source()
    # The same token on the next start.
    assert resolve_admin_token(env_token=None, data_dir=tmp_path).token == admin.token


# --- operator tokens -------------------------------------------------------------------------
def test_operator_tokens_are_stored_hashed_only(served: Served) -> None:
    with served.ctx.sessions() as session:
        stored = set(session.scalars(sa.select(models.Run.operator_token_hash)))
    for run in (served.running, served.ready):
        assert run["operator_token"] not in stored
        assert hash_token(run["operator_token"]) in stored
    # The token is shown once, when the run is created, never again.
    again = served.client.get(f"/api/runs/{served.running['id']}", headers=AUTH).json()
    assert "operator_token" not in again


def test_a_wrong_operator_token_of_the_right_length_is_refused(served: Served) -> None:
    token = served.running["operator_token"]
    flipped = token[:-1] + ("A" if token[-1] != "A" else "B")
    for wrong in (flipped, secrets.token_urlsafe(24), "A" * len(token)):
        assert len(wrong) == len(token)
        assert refused(served.client, wrong)
    assert not refused(served.client, token)


def test_another_runs_token_cannot_drive_the_running_run(served: Served) -> None:
    """The ready run's socket opens, but its input never reaches the run on the robot, and it
    is shown nothing of that run."""
    loop = served.ctx.loop
    assert loop.active_run_id == served.running["id"]
    before_ee = list(loop.view.tick.record.ee_m) if loop.view.tick else None
    seq_before = loop.view.seq
    with served.client.websocket_connect(
        f"/ws/operator?token={served.ready['operator_token']}"
    ) as ws:
        ws.send_text(json.dumps({"type": "ping", "t_ms": 1.0}))
        # It controls its own (ready) run, which gives it nothing over the running one.
        # The scene it draws comes first (the station's table, nothing of any run).
        assert json.loads(ws.receive_text())["type"] == "scene"
        first = json.loads(ws.receive_text())
        assert first["type"] == "control" and first["reason"] == "connected", first
        # No state of the running run comes before the pong: this socket is not its console.
        assert json.loads(ws.receive_text()) == {"type": "pong", "t_ms": 1.0}
        for i in range(30):
            ws.send_text(gamepad(seq_before + 1 + i, FORWARD))
            time.sleep(0.01)
        assert not wait_applied(served.ctx, seq_before + 30)
        assert loop.view.seq == seq_before
    assert loop.view.run_id == served.running["id"]
    if before_ee is not None:
        assert list(loop.view.tick.record.ee_m) == pytest.approx(before_ee, abs=1e-6)  # type: ignore[union-attr]
    # Its own token does drive the running run.
    with served.client.websocket_connect(
        f"/ws/operator?token={served.running['operator_token']}"
    ) as ws:
        ws.send_text(gamepad(seq_before + 100, [0.0] * 4))
        assert wait_applied(served.ctx, seq_before + 100, timeout_s=2.0)


@pytest.mark.parametrize("end", ["finish", "abort"])
def test_an_operator_token_expires_with_its_run(served_alone: Served, end: str) -> None:
    # It finishes the running run to start its own: on the shared server, the tests after it
    # would find no run running.
    served = served_alone
    run = served.new_run(f"X-{end}")
    token = run["operator_token"]
    # Ready: the console may connect before the experimenter starts the run.
    assert not refused(served.client, token)
    served.client.post(f"/api/runs/{served.running['id']}/finish", headers=AUTH)
    assert served.client.post(f"/api/runs/{run['id']}/start", headers=AUTH).status_code == 200
    with served.client.websocket_connect(f"/ws/operator?token={token}") as ws:
        resp = served.client.post(f"/api/runs/{run['id']}/{end}", headers=AUTH)
        assert resp.status_code == 200, resp.text
        assert resp.json()["status"] == ("finished" if end == "finish" else "aborted")
        # A socket left open from the run sends input that is never applied.
        seq = served.ctx.loop.view.seq + 1
        ws.send_text(gamepad(seq, FORWARD))
        assert not wait_applied(served.ctx, seq)
    assert refused(served.client, token)


# --- binding and pseudonymity ----------------------------------------------------------------
@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "lab-pc.local"])
def test_the_server_refuses_a_lan_address_without_allow_lan(
    host: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def must_not_start(*_: object, **__: object) -> None:
        raise AssertionError("the server started")

    monkeypatch.setattr(main, "build_context", must_not_start)
    monkeypatch.setattr(main.uvicorn, "run", must_not_start)
    assert main.serve(host=host) == 2
    assert "--allow-lan" in capsys.readouterr().err
    # The same from the environment.
    monkeypatch.setenv("RISO_HOST", host)
    assert main.serve() == 2


def test_allow_lan_lets_the_server_start_on_the_lab_network(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    class Started(Exception):
        pass

    def started(settings: Settings) -> None:
        assert settings.host == "0.0.0.0"
        raise Started

    monkeypatch.setenv("RISO_DATA_DIR", str(tmp_path))
    monkeypatch.setattr(main, "build_context", started)
    # serve() tunes the interpreter for the control loop; not for the rest of the test session.
    monkeypatch.setattr(sys, "setswitchinterval", lambda _: None)
    with pytest.raises(Started):
        main.serve(host="0.0.0.0", allow_lan=True)


def test_loopback_is_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("RISO_HOST", "RISO_VISER_HOST"):
        monkeypatch.delenv(name, raising=False)
    settings = Settings()
    assert settings.host == "127.0.0.1"
    # viser's 3D view has no authentication of its own.
    assert settings.viser_host == "127.0.0.1"
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert main._is_loopback(host), host


@pytest.mark.parametrize(
    "code",
    ["John Smith", "jane@example.org", "Jöhn", "P01;DROP", "P/01", "x" * 33, "", " P01", "P01\n"],
)
def test_a_participant_code_must_be_pseudonymous(served: Served, code: str) -> None:
    with served.ctx.sessions() as session:
        before = session.scalar(sa.select(sa.func.count()).select_from(models.Participant))
    resp = served.client.post(
        f"/api/studies/{served.study_id}/participants", json={"code": code}, headers=AUTH
    )
    assert resp.status_code == 422, resp.text
    assert resp.json()["detail"][0]["loc"] == ["body", "code"]
    # The refused code is not echoed back (it may be a name).
    assert code not in resp.text or not code.strip()
    with served.ctx.sessions() as session:
        after = session.scalar(sa.select(sa.func.count()).select_from(models.Participant))
    assert after == before


def test_pseudonymous_codes_are_accepted(served: Served) -> None:
    for code in ("P03", "s-04_b"):
        served.new_participant(code)


@pytest.mark.parametrize("suffix", ["%0A", "%20", "%09", "%00"])
def test_a_path_parameter_with_whitespace_is_refused_and_changes_nothing(
    served: Served, suffix: str
) -> None:
    # "1\n" would parse as the int 1 and add a participant to study 1 (found by schemathesis).
    with served.ctx.sessions() as session:
        before = session.scalar(sa.select(sa.func.count()).select_from(models.Participant))
    resp = served.client.post(
        f"/api/studies/{served.study_id}{suffix}/participants", json={"code": "P77"}, headers=AUTH
    )
    assert resp.status_code == 404, resp.text
    with served.ctx.sessions() as session:
        after = session.scalar(sa.select(sa.func.count()).select_from(models.Participant))
    assert after == before
