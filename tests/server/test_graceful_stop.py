"""Graceful stop (issue 13 §3): SIGTERM or SIGINT mid-run, as ``docker stop`` and systemd send it.

A real ``riso serve`` process on a SQLite data directory records a run driven over the operator
socket; the signal is sent while the operator is still driving. What the server stored is read
from the SQLite file with ``sqlite3`` alone. The stop-to-exit time and the samples lost are
printed with ``-s`` (the closing note's figures).
"""

from __future__ import annotations

import signal
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.config import SQLITE_FILE_NAME
from tests.server.processes import _operator, new_run, serve, stop
from tests.server.test_crash_safety import _report

pytestmark = pytest.mark.timeout(300)

#: The issue's bound on what a graceful stop may cost in samples [s].
MAX_LOSS_S = 0.05
#: The bound on stop-to-exit: the compose file's stop_grace_period is 20 s; ours is far below.
MAX_STOP_S = 10.0


def _rows(db_path: Path, sql: str, *params: object) -> list[tuple[Any, ...]]:
    connection = sqlite3.connect(db_path, timeout=5.0)
    try:
        return connection.execute(sql, params).fetchall()
    finally:
        connection.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_mid_run_stops_gracefully_and_the_run_resumes(
    sig: signal.Signals, tmp_path: Path
) -> None:
    data_dir = tmp_path / "data"
    db_path = data_dir / SQLITE_FILE_NAME
    served = serve(data_dir, log_dir=tmp_path)
    try:
        run = new_run(served.api, "stop")
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        operator.hold([0.0, -0.6, 0.0, 0.0], 1.0)
        assert operator.state["trial"] is not None, "a trial is under way when the signal comes"
        operator.send([0.0, -0.6, 0.0, 0.0])
        sent_unix_s = time.time()
        code, stop_s = stop(served, sig)
        operator.close()
        assert code == 0, served.log_path.read_text(errors="replace")

        (last_unix_s,) = _rows(
            db_path, "SELECT max(started_unix_s) FROM samples WHERE run_id = ?", run["id"]
        )[0]
        lost_s = max(0.0, sent_unix_s - float(last_unix_s))
        sql = "SELECT tick FROM samples WHERE run_id = ? ORDER BY tick"
        ticks = [t for (t,) in _rows(db_path, sql, run["id"])]
        _report("%s mid-run: exit %d after %.2f s; %d samples stored, last tick started %.3f s "
                "after the signal; %.3f s of samples lost", sig.name, code, stop_s, len(ticks),
                float(last_unix_s) - sent_unix_s, lost_s)  # fmt: skip
        assert stop_s <= MAX_STOP_S
        assert lost_s <= MAX_LOSS_S
        assert ticks == list(range(len(ticks)))

        (status,) = _rows(db_path, "SELECT status FROM runs WHERE id = ?", run["id"])[0]
        assert status == "interrupted", "the run is on record as interrupted, not running"
        trials = _rows(
            db_path,
            'SELECT "index", started_t_s, ended_t_s, duration_s, auto_failure_reason FROM trials '
            'WHERE run_id = ? ORDER BY "index"',
            run["id"],
        )
        cut = trials[-1]
        assert cut[2] is not None and cut[4] == "interrupted", trials
        # Closed at the real time of the stop: it lasted the second it was driven, not zero.
        assert cut[3] > 0.5, trials
        reasons = _rows(
            db_path, "SELECT data FROM events WHERE run_id = ? AND kind = 'interrupted'", run["id"]
        )
        assert reasons and sig.name in reasons[-1][0]

        # --- the run resumes on the next start -----------------------------------------------
        served = serve(data_dir, log_dir=tmp_path)
        resumed = served.api.post(f"/api/runs/{run['id']}/start")
        assert resumed.status_code == 200 and resumed.json()["status"] == "running", resumed.text
        gaps = resumed.json()["gaps"]
        assert [g["kind"] for g in gaps] == ["restart"]
        assert gaps[0]["first_tick"] == len(ticks)
        assert gaps[0]["ended_unix_s"] - gaps[0]["started_unix_s"] > stop_s
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        operator.hold([0.0, 0.6, 0.0, 0.0], 0.5)
        operator.close()
        finished = served.api.post(f"/api/runs/{run['id']}/finish")
        assert finished.status_code == 200 and finished.json()["status"] == "finished"
        assert finished.json()["data_complete"] is True
    finally:
        served.stop()


def test_a_signal_during_a_simulated_run_aborts_it_and_stops_in_seconds(tmp_path: Path) -> None:
    """A simulation runs in a request as fast as the machine allows: the stop must not wait for
    it to end (a run takes tens of seconds) nor let it record into closed writers."""
    data_dir = tmp_path / "data"
    db_path = data_dir / SQLITE_FILE_NAME
    served = serve(data_dir, log_dir=tmp_path)
    try:
        api = served.api
        study = api.post("/api/studies", json={"name": "stop during simulation"}).json()
        participant = api.post(
            f"/api/studies/{study['id']}/participants", json={"code": "P01"}
        ).json()
        run = api.post(
            f"/api/participants/{participant['id']}/runs",
            json={"condition": participant["next_condition"], "seed": 3},
        ).json()
        outcome: dict[str, Any] = {}

        def simulate() -> None:
            try:
                outcome["r"] = api.post(f"/api/runs/{run['id']}/simulate", timeout=120.0)
            except httpx.TransportError as exc:  # the server closed the request at its stop
                outcome["r"] = exc

        worker = threading.Thread(target=simulate)
        worker.start()
        deadline_s = time.monotonic() + 60.0
        while not _rows(db_path, "SELECT 1 FROM samples WHERE run_id = ? LIMIT 1", run["id"]):
            assert worker.is_alive() and time.monotonic() < deadline_s, outcome
            time.sleep(0.05)
        code, stop_s = stop(served, signal.SIGTERM)
        worker.join(timeout=30.0)
        log_text = served.log_path.read_text(errors="replace")
        assert code == 0, log_text
        _report("SIGTERM during a simulated run: exit after %.2f s", stop_s)
        assert stop_s <= MAX_STOP_S, log_text
        response = outcome["r"]
        if isinstance(response, httpx.Response):
            assert response.status_code == 409 and "stopping" in response.text, response.text
        (status,) = _rows(db_path, "SELECT status FROM runs WHERE id = ?", run["id"])[0]
        assert status == "aborted", log_text
        # Nothing was recorded after the run ended: its samples are one unbroken run of ticks.
        ticks = [t for (t,) in _rows(db_path, "SELECT tick FROM samples WHERE run_id = ? "
                                              "ORDER BY tick", run["id"])]  # fmt: skip
        assert ticks == list(range(len(ticks)))
        ends = _rows(db_path, "SELECT data FROM events WHERE run_id = ? AND kind = 'run_end'",
                     run["id"])  # fmt: skip
        assert len(ends) == 1 and "aborted" in ends[0][0]
        # The trial under way at the stop is closed, with the reason.
        trials = _rows(db_path, "SELECT ended_t_s, auto_failure_reason FROM trials WHERE "
                                "run_id = ? ORDER BY \"index\"", run["id"])  # fmt: skip
        assert trials and all(t[0] is not None for t in trials), trials

        # --- the next start offers a fresh run of the condition, never a resume --------------
        served = serve(data_dir, log_dir=tmp_path)
        resumed = served.api.post(f"/api/runs/{run['id']}/start")
        assert resumed.status_code == 409, resumed.text
        fresh = served.api.post(f"/api/runs/{run['id']}/restart")
        assert fresh.status_code == 201, fresh.text
    finally:
        served.stop()
