"""Stations (issue 13 §1): one process per station, several stations on one PostgreSQL.

Real ``riso serve`` processes on free loopback ports, driven over REST and the operator socket;
PostgreSQL is the shared test server, each test in its own schema. What was stored is read with
plain SQLAlchemy Core, not through the server.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.config import SQLITE_FILE_NAME
from server.context import build_context
from server.db import crud, models
from server.db.engine import make_engine
from server.loop import run_control
from server.station_lock import StationBusy, hold_if_unserved, hold_station
from tests.server.api_fixtures import server_context
from tests.server.conftest import POSTGRES_URL, PostgresSchemas, _postgres_unreachable_reason
from tests.server.processes import _operator, new_run, pg_url, serve, stop, try_serve
from tests.server.test_crash_safety import _new_run, _report

pytestmark = pytest.mark.timeout(300)

#: Largest end-effector step between two consecutive stored ticks [m]: the arm's top speed is
#: 0.25 m/s, 2.5 mm per 10 ms tick; samples of two runs mixed into one gave 20-25 cm jumps.
MAX_STEP_M = 0.01


@pytest.fixture
def pg_schema() -> Iterator[str]:
    reason = _postgres_unreachable_reason()
    if reason is not None:
        pytest.skip(reason)
    admin = sa.create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    schemas = PostgresSchemas(admin)
    name = schemas.create()
    try:
        yield name
    finally:
        schemas.drop(name)
        admin.dispose()


def _samples(engine: sa.Engine, run_id: int) -> np.ndarray:
    with engine.connect() as connection:
        rows = connection.execute(
            sa.text(
                "SELECT tick, t_s, ee_x_m, ee_y_m, ee_z_m FROM samples WHERE run_id = :r "
                "ORDER BY tick"
            ),
            {"r": run_id},
        ).all()
    return np.array([tuple(r) for r in rows], dtype=np.float64)


def _assert_one_run(samples: np.ndarray) -> None:
    """Every tick once, time forward, and no jump no single arm could make in one tick."""
    assert len(samples) > 50
    assert np.array_equal(samples[:, 0], np.arange(len(samples))), "gaps or doubles in ticks"
    assert np.all(np.diff(samples[:, 1]) > 0), "t_s does not increase"
    steps = np.linalg.norm(np.diff(samples[:, 2:5], axis=0), axis=1)
    assert steps.max() < MAX_STEP_M, f"a {steps.max():.3f} m jump: samples of another run"


def _drive(operator: Any, axes: list[float], seconds: float) -> None:
    operator.hold(axes, seconds)


@pytest.mark.parametrize("database", ["sqlite", "postgresql"])
def test_a_second_server_for_the_same_station_refuses_and_the_first_run_goes_on(
    database: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    data_a = tmp_path / "a"
    env: dict[str, str] = {"RISO_STATION": "rig-1"}
    if database == "postgresql":
        schema = request.getfixturevalue("pg_schema")
        env["RISO_DATABASE_URL"] = pg_url(POSTGRES_URL, schema)
        engine = make_engine(POSTGRES_URL, schema=schema)
        # Same database and station, its own data directory: only the advisory lock stops it.
        data_b = tmp_path / "b"
    else:
        engine = make_engine(f"sqlite:///{data_a / SQLITE_FILE_NAME}")
        data_b = data_a
    served = serve(data_a, env, log_dir=tmp_path)
    try:
        run = new_run(served.api, "station")
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        _drive(operator, [0.0, -0.6, 0.0, 0.0], 0.5)

        refused = try_serve(data_b, env)
        assert refused.returncode == 3, refused.output
        assert f"pid={served.process.pid}" in refused.output or (
            f"pid {served.process.pid}" in refused.output
        ), refused.output
        _report("second server for station rig-1 (%s) refused in %.2f s: %s", database,
                refused.seconds, refused.output.strip().splitlines()[-1])  # fmt: skip

        # The first server's run is untouched: still running, still driven, still recorded.
        assert served.api.get(f"/api/runs/{run['id']}").json()["status"] == "running"
        seen_s = operator.state_arrived_s
        _drive(operator, [0.0, 0.6, 0.0, 0.0], 0.5)
        assert operator.state_arrived_s > seen_s
        operator.close()
        finished = served.api.post(f"/api/runs/{run['id']}/finish")
        assert finished.status_code == 200 and finished.json()["status"] == "finished"
        assert finished.json()["station"] == "rig-1"
        _assert_one_run(_samples(engine, run["id"]))
    finally:
        served.stop()
        engine.dispose()


def _loop_p99_ms(served: Any, seconds: float) -> float:
    """The loop's p99 period deviation [ms] as its /api/loop reports it after ``seconds``."""
    time.sleep(seconds)
    value = served.api.get("/api/loop").json()["p99_deviation_ms"]
    return float(value)


def test_two_stations_share_one_postgresql(tmp_path: Path, pg_schema: str) -> None:
    url = pg_url(POSTGRES_URL, pg_schema)
    engine = make_engine(POSTGRES_URL, schema=pg_schema)
    a = serve(tmp_path / "a", {"RISO_STATION": "station-a", "RISO_DATABASE_URL": url})
    b = serve(tmp_path / "b", {"RISO_STATION": "station-b", "RISO_DATABASE_URL": url})
    try:
        run_a = new_run(a.api, "lab A", seed=3)
        run_b = new_run(b.api, "lab B", seed=5)
        op_a = _operator(a, run_a["operator_token"])
        op_b = _operator(b, run_b["operator_token"])
        op_a.wait_for_state()
        op_b.wait_for_state()
        # Both operators drive at once, in opposite directions.
        drivers = [
            threading.Thread(target=_drive, args=(op_a, [0.0, -0.5, 0.0, 0.0], 3.0)),
            threading.Thread(target=_drive, args=(op_b, [0.0, 0.5, 0.0, 0.0], 3.0)),
        ]
        for t in drivers:
            t.start()
        p99 = [_loop_p99_ms(a, 2.5), _loop_p99_ms(b, 0.0)]
        for t in drivers:
            t.join()
        _report("loop p99 with a run on each of two stations on one PostgreSQL: "
                "%.2f ms (station-a), %.2f ms (station-b)", *p99)  # fmt: skip

        # Each station drives only its own runs; the other's are refused, named.
        wrong = b.api.post(f"/api/runs/{run_a['id']}/finish")
        assert wrong.status_code == 409 and "station-a" in wrong.json()["detail"], wrong.text
        # The dashboard of either station lists both stations' runs.
        assert b.api.get(f"/api/runs/{run_a['id']}").json()["station"] == "station-a"
        assert a.api.get(f"/api/runs/{run_b['id']}").json()["station"] == "station-b"

        # Station B restarts: its start-up leaves station A's running run alone.
        op_b.close()
        code, _ = stop(b)
        assert code == 0
        assert a.api.get(f"/api/runs/{run_a['id']}").json()["status"] == "running"
        b = serve(tmp_path / "b", {"RISO_STATION": "station-b", "RISO_DATABASE_URL": url})
        assert a.api.get(f"/api/runs/{run_a['id']}").json()["status"] == "running"
        assert b.api.get(f"/api/runs/{run_b['id']}").json()["status"] == "interrupted"
        seen_s = op_a.state_arrived_s
        _drive(op_a, [0.0, 0.5, 0.0, 0.0], 0.5)
        assert op_a.state_arrived_s > seen_s, "station A's console lost its state feed"
        op_a.close()
        assert a.api.post(f"/api/runs/{run_a['id']}/finish").json()["status"] == "finished"

        samples_a, samples_b = _samples(engine, run_a["id"]), _samples(engine, run_b["id"])
        _assert_one_run(samples_a)
        _assert_one_run(samples_b)
        # The two runs moved apart: A to +x, B to −x (no sample of one in the other).
        assert samples_a[-1, 2] - samples_a[0, 2] > 0.1
        assert samples_b[:, 2].max() - samples_b[0, 2] < 0.01
        # The p99 is a figure for the closing note (riso bench owns timing targets).
        assert all(v > 0.0 for v in p99)
    finally:
        a.stop()
        b.stop()
        engine.dispose()


def test_start_up_refuses_a_bad_station_name(tmp_path: Path) -> None:
    refused = try_serve(tmp_path / "d", {"RISO_STATION": "rig 1; drop"})
    assert refused.returncode != 0
    assert "RISO_STATION" in refused.output
    assert not (tmp_path / "d" / SQLITE_FILE_NAME).exists(), "a refused server touched data"


def test_a_closed_server_frees_its_station_at_once_for_the_same_process(
    backend: str, tmp_path: Path
) -> None:
    """close() releases the station for real: on PostgreSQL the advisory lock's connection is
    closed, not handed back to the engine's pool, where it held the station for as long as the
    process lived (a second context in the same process was refused)."""
    with server_context(backend, tmp_path / "server", start_loop=False) as ctx:
        ctx.close()
        again = build_context(ctx.settings, start_loop=False)
        again.close()


def _other_station(ctx: Any, station: str, data_dir: Path) -> Any:
    """A second server context on ``ctx``'s database: another station, its own data dir."""
    settings = ctx.settings.model_copy(
        update={
            "station": station,
            "data_dir": data_dir,
            "database_url": ctx.settings.resolved_database_url(),
        }
    )
    return build_context(settings, start_loop=False)


def test_a_crashed_station_that_came_back_under_another_name_strands_no_run(
    backend: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Station rig-old crashed mid-run (its run left 'running'); the rig came back as rig-new
    (RISO_STATION changed, or the default name's backend). rig-new's start marks the orphan
    interrupted, because no server serves rig-old, and restarts it as a run of its own; the
    running run of a station that is served (the first context's) is left alone, and is not
    rig-new's to restart."""
    with server_context(backend, tmp_path / "live", start_loop=False) as live:
        orphan_id = _new_run(live, "renamed")
        served_id = _new_run(live, "served")
        with live.sessions.begin() as session:
            orphan = session.get_one(models.Run, orphan_id)
            orphan.station, orphan.status = "rig-old", "running"
            session.add(
                models.Trial(
                    run_id=orphan_id, index=0, object="dice", grasp="pad_1", started_t_s=1.0
                )
            )
            served = session.get_one(models.Run, served_id)
            served.station, served.status = live.station, "running"
        with caplog.at_level(logging.WARNING, logger="server.context"):
            new = _other_station(live, "rig-new", tmp_path / "new")
        try:
            with new.sessions() as session:
                orphan = session.get_one(models.Run, orphan_id)
                assert orphan.status == "interrupted" and orphan.station == "rig-old"
                assert [t.auto_failure_reason for t in orphan.trials] == ["interrupted"]
                events = [
                    (e.kind, e.data)
                    for e in session.scalars(
                        sa.select(models.Event).where(models.Event.run_id == orphan_id)
                    )
                ]
                assert events == [
                    ("interrupted", {"reason": "station_not_served", "noticed_by": "rig-new"})
                ]
                assert session.get_one(models.Run, served_id).status == "running"
            assert any("no server serves that station" in r.getMessage() for r in caplog.records)

            with new.sessions() as session:
                fresh, _token = run_control.restart_run(
                    new, session, session.get_one(models.Run, orphan_id)
                )
                assert fresh.station == "rig-new" and fresh.status == "ready"
            # The served station's run, once interrupted, is its own station's to restart.
            with live.sessions.begin() as session:
                session.get_one(models.Run, served_id).status = "interrupted"
            with new.sessions() as session, pytest.raises(crud.Conflict, match=live.station):
                run_control.restart_run(new, session, session.get_one(models.Run, served_id))
        finally:
            new.close()


def test_a_station_being_checked_cannot_start_meanwhile(backend: str, tmp_path: Path) -> None:
    """While a start-up holds another station as unserved (its transaction), a server of that
    station is refused; once it is done, the station starts."""
    with server_context(backend, tmp_path / "live", start_loop=False) as live:
        with contextlib.ExitStack() as held, live.sessions.begin() as session:
            assert hold_if_unserved(session, "rig-2", held)
            assert not hold_if_unserved(session, live.station, held)
            # Another process's view: a new connection, as a starting server would make.
            with pytest.raises(StationBusy):
                _other_station(live, "rig-2", tmp_path / "rig-2")
        _other_station(live, "rig-2", tmp_path / "rig-2").close()


def test_one_spool_directory_is_one_servers(tmp_path: Path) -> None:
    """A's spool inside B's data directory, where B spools by default: whichever starts second
    is refused, naming the first (two replayers on one spool would replay each other's
    samples)."""
    shared = tmp_path / "b" / "spool"
    a = hold_station("rig-a", data_dir=tmp_path / "a", spool_dir=shared, engine=None)
    try:
        with pytest.raises(StationBusy, match="spool directory") as refused:
            hold_station("rig-b", data_dir=tmp_path / "b", spool_dir=shared, engine=None)
        assert f"pid {os.getpid()}" in str(refused.value) and "RISO_SPOOL_DIR" in str(refused.value)
        # The refusal released what it had taken: B's data directory is free.
        hold_station(
            "rig-b", data_dir=tmp_path / "b", spool_dir=tmp_path / "b2", engine=None
        ).release()
    finally:
        a.release()


def test_one_sqlite_file_serves_a_station_once(tmp_path: Path) -> None:
    """Two servers given one SQLite file and one station name, each with its own data
    directory: the second is refused (the data directories' locks alone let both start)."""
    engine = make_engine(f"sqlite:///{tmp_path / 'shared' / SQLITE_FILE_NAME}")
    first = hold_station(
        "rig-1", data_dir=tmp_path / "a", spool_dir=tmp_path / "a" / "s", engine=engine
    )
    try:
        with pytest.raises(StationBusy, match="already served"):
            hold_station(
                "rig-1", data_dir=tmp_path / "b", spool_dir=tmp_path / "b" / "s", engine=engine
            )
        hold_station(
            "rig-2", data_dir=tmp_path / "b", spool_dir=tmp_path / "b" / "s", engine=engine
        ).release()
    finally:
        first.release()
        engine.dispose()


def test_a_station_name_no_server_can_have_is_never_probed_as_a_file(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'db' / SQLITE_FILE_NAME}")
    try:
        with contextlib.ExitStack() as held, Session(engine) as session:
            assert not hold_if_unserved(session, "../../escape", held)
            assert hold_if_unserved(session, "rig-9", held)
        assert not (tmp_path / "escape.lock").exists()
        assert [p.name for p in (tmp_path / "db" / f"{SQLITE_FILE_NAME}.stations").iterdir()] == [
            "rig-9.lock"
        ]
    finally:
        engine.dispose()


def test_a_spool_directory_that_cannot_be_made_is_refused_plainly(tmp_path: Path) -> None:
    """RISO_SPOOL_DIR under a file (as a mistyped mount point can be): the server says so and
    exits 2 before it touches any data, not with a traceback, and not running without a spool."""
    (tmp_path / "not-a-dir").write_text("")
    refused = try_serve(tmp_path / "d", {"RISO_SPOOL_DIR": str(tmp_path / "not-a-dir" / "spool")})
    assert refused.returncode == 2, refused.output
    assert "Not a directory" in refused.output and "not-a-dir" in refused.output, refused.output
    assert "Traceback" not in refused.output
    assert not (tmp_path / "d" / SQLITE_FILE_NAME).exists(), "a refused server touched data"
