"""Crash safety (issue 8 §2): the server killed with SIGKILL mid-run, PostgreSQL stopped mid-run.

Both are the real thing. ``riso serve`` runs as its own process on a SQLite data directory, is
driven over REST and the operator WebSocket like the console drives it, and is killed with
``SIGKILL``; what it had stored is then read straight from the SQLite file. For the outage, a
private PostgreSQL instance (``initdb`` in a temporary folder, its own port) backs a server
context whose control loop records a run while ``pg_ctl stop -m immediate`` takes the database
away and ``pg_ctl start`` brings it back. The shared PostgreSQL of the other tests is not touched.

The figures (seconds and samples lost on kill, spool size, replay time) are logged at INFO and
printed with ``-s``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import os
import pwd
import shutil
import signal
import socket
import sqlite3
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa
from websockets.sync.client import ClientConnection, connect

from riso_control.controller import TickRecord
from riso_control.input_mapping import BUTTON_A, BUTTON_B, N_BUTTONS, GamepadSnapshot
from server.config import SQLITE_FILE_NAME, Settings
from server.context import ServerContext, build_context
from server.db import crud, models
from server.db.sample_writer import SampleRow
from server.db.spool import FileSpool
from server.loop import run_control

log = logging.getLogger(__name__)

ADMIN_TOKEN = "crash-admin-token-" + "y" * 16
AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
#: The issue's bound on what a kill may cost: the last half second of samples.
MAX_LOSS_S = 0.5
#: The loop's period at the default 100 Hz (sample t_s advances by this per tick).
PERIOD_S = 0.01
#: A layout (run seed) in which the Glue Bottle stands free, reachable from above.
SEED = 3
PG_BIN = Path("/usr/lib/postgresql/15/bin")

_seq = itertools.count(1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _report(message: str, *args: object) -> None:
    log.info(message, *args)
    print(message % args)


# --- riso serve as a process -----------------------------------------------------------------


@dataclass
class Served:
    """One ``riso serve`` process on a data directory."""

    process: subprocess.Popen[bytes]
    base_url: str
    api: httpx.Client
    log_path: Path

    @property
    def ws_base(self) -> str:
        return self.base_url.replace("http", "ws", 1)

    def kill(self) -> float:
        """SIGKILL, nothing else: no shutdown hook runs. Returns the monotonic time of the kill."""
        killed_s = time.monotonic()
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait(10)
        self.api.close()
        return killed_s

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
        self.api.close()


def _serve(data_dir: Path) -> Served:
    """``riso serve`` on free ports, its log beside its data (``tests.server.processes.serve``,
    imported here because that module imports this one's ``Served`` and ``Operator``)."""
    from tests.server.processes import serve

    return serve(data_dir, log_dir=data_dir)


@dataclass
class Operator:
    """A console on the operator WebSocket: keeps the newest state and when it arrived."""

    ws: ClientConnection
    state: dict[str, Any] = field(default_factory=dict)
    state_arrived_s: float = 0.0
    trials_seen: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        with contextlib.suppress(Exception):
            for message in self.ws:
                data = json.loads(message)
                if data["type"] == "state" and data["run_status"] == "running":
                    self.state, self.state_arrived_s = data, time.monotonic()
                    if data["trial"] is not None:
                        self.trials_seen.add(int(data["trial"]["index"]))

    def send(self, axes: list[float], buttons: list[float] | None = None) -> None:
        frame = {
            "type": "gamepad",
            "seq": next(_seq),
            "t_ms": time.monotonic() * 1e3,
            "axes": axes,
            "buttons": buttons if buttons is not None else [0.0] * N_BUTTONS,
        }
        self.ws.send(json.dumps(frame))

    def wait_for_state(self, timeout_s: float = 5.0) -> dict[str, Any]:
        _wait_until(lambda: bool(self.state), "a state message of the running run", timeout_s)
        return self.state

    def obj(self, name: str) -> dict[str, Any]:
        return next(o for o in self.state["objects"] if o["name"] == name)

    def move_to(self, target_m: list[float], *, tolerance_m: float = 0.004) -> None:
        """Steers the end effector to a point (base frame) with the sticks, at 60 Hz."""
        deadline_s = time.monotonic() + 15.0
        while True:
            error = [t - e for t, e in zip(target_m, self.state["ee"], strict=True)]
            if all(abs(e) < tolerance_m for e in error):
                return
            if time.monotonic() > deadline_s:
                raise AssertionError(f"could not reach {target_m}: at {self.state['ee']}")
            # Proportional, but never inside the mapping's deadband (0.12) while still off.
            stick = [
                0.0
                if abs(e) < 0.5 * tolerance_m
                else math.copysign(min(1.0, max(0.2, 20 * abs(e))), e)
                for e in error
            ]
            # Base-frame stick → gamepad axes: left stick forward = +x, right = −y; right up = +z.
            self.send([-stick[1], -stick[0], 0.0, -stick[2]])
            time.sleep(1 / 60)

    def hold(self, axes: list[float], seconds: float, buttons: list[float] | None = None) -> None:
        end_s = time.monotonic() + seconds
        while time.monotonic() < end_s:
            self.send(axes, buttons)
            time.sleep(1 / 60)

    def press(self, button: int, seconds: float = 0.7) -> None:
        buttons = [0.0] * N_BUTTONS
        buttons[button] = 1.0
        self.hold([0.0] * 4, seconds, buttons)

    def grasp_and_drop(self, name: str) -> None:
        """Picks a rigid object up and lets it fall back on the table: a trial ended "dropped"."""
        centre = self.obj(name)["centre_m"]
        high_z = float(self.state["ee"][2])
        self.move_to([centre[0], centre[1], high_z])
        # Fingertips a little below the top of the object (centre z is half its height).
        self.move_to([centre[0], centre[1], 2 * centre[2] - 0.03])
        self.press(BUTTON_A)
        self.move_to([centre[0], centre[1], 2 * centre[2] + 0.06])
        assert self.obj(name)["status"] == "held", self.obj(name)
        self.press(BUTTON_B)
        _wait_until(lambda: self.state["trial"] is None, "the dropped trial to end")

    def close(self) -> None:
        self.ws.close()
        self._thread.join(2.0)


def _operator(served: Served, token: str) -> Operator:
    return Operator(connect(f"{served.ws_base}/ws/operator?token={token}", open_timeout=10))


def _wait_until(predicate: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
    deadline_s = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline_s:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _rows(db_path: Path, sql: str, *params: object) -> list[tuple[Any, ...]]:
    # A reader of the WAL database beside the server (or after it died): sqlite3 alone, so
    # that nothing of the server's own code decides what counts as stored.
    connection = sqlite3.connect(db_path, timeout=5.0)
    try:
        return connection.execute(sql, params).fetchall()
    finally:
        connection.close()


def _samples(db_path: Path, run_id: int) -> list[tuple[int, float]]:
    return [
        (int(tick), float(t_s))
        for tick, t_s in _rows(
            db_path, "SELECT tick, t_s FROM samples WHERE run_id = ? ORDER BY tick", run_id
        )
    ]


def _trials(db_path: Path, run_id: int) -> dict[int, tuple[str, float | None, str | None]]:
    return {
        int(index): (obj, ended, reason)
        for index, obj, ended, reason in _rows(
            db_path,
            'SELECT "index", object, ended_t_s, auto_failure_reason FROM trials WHERE run_id = ?',
            run_id,
        )
    }


def _assert_ticks_whole(samples: list[tuple[int, float]]) -> None:
    """Ticks 0..N−1, each once, and time never running backwards."""
    ticks = [tick for tick, _ in samples]
    assert ticks == list(range(len(ticks))), "gaps or doubles in the tick numbering"
    times = [t_s for _, t_s in samples]
    back = [i for i in range(1, len(times)) if times[i] <= times[i - 1]]
    assert not back, f"t_s does not increase at ticks {back[:5]}: {[times[i] for i in back[:5]]}"


@dataclass
class KillFigures:
    lost_s: float
    lost_samples: int


def _kill_mid_run(served: Served, operator: Operator, db_path: Path, run_id: int) -> KillFigures:
    """Kills the server while the operator drives; returns what the kill cost in samples."""
    # The newest state says which tick the loop is on (t_s advances one period per tick and this
    # run's clock starts at 0); time since it arrived adds the ticks since.
    operator.hold([0.0, -0.6, 0.0, 0.0], 0.3)
    state_t_s, arrived_s = float(operator.state["t_s"]), operator.state_arrived_s
    operator.send([0.0, -0.6, 0.0, 0.0])
    killed_s = served.kill()
    operator.close()
    server_t_s = state_t_s + (killed_s - arrived_s)
    samples = _samples(db_path, run_id)
    _assert_ticks_whole(samples)
    assert samples[0][1] == 0.0, "the check below assumes the run's clock started at 0"
    lost_s = server_t_s - samples[-1][1]
    # t_s is the real clock (late ticks leave no tick numbers behind), so the samples lost are
    # the lost time over the period.
    lost = max(0, round(lost_s / PERIOD_S))
    _report(
        "kill -9 of run %d: %d samples stored, loop at t=%.3f s, last stored t=%.3f s: "
        "%.3f s (%d samples) lost",
        run_id,
        len(samples),
        server_t_s,
        samples[-1][1],
        lost_s,
        lost,
    )
    assert lost_s <= MAX_LOSS_S, f"{lost_s:.3f} s of samples lost on kill -9"
    return KillFigures(lost_s, lost)


@pytest.mark.timeout(300)
def _new_run(ctx: Any, study_name: str) -> int:
    """A study with one participant and their first run, straight through the data layer."""
    protocol = ctx.protocol("riso-2023")
    with ctx.sessions() as session:
        study = crud.create_study(session, name=study_name, protocol=protocol)
        participant = crud.create_participant(session, study=study, code="P01", protocol=protocol)
        run, _token = crud.create_run(
            session,
            participant=participant,
            condition=participant.condition_order[0],
            protocol=protocol,
            seed=SEED,
        )
        session.commit()
        return int(run.id)


def test_kill_9_mid_run_loses_under_half_a_second_and_no_trial(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    db_path = data_dir / SQLITE_FILE_NAME
    served = _serve(data_dir)
    try:
        # --- first life: a run with one finished trial and one under way, killed ---------------
        api = served.api
        study = api.post("/api/studies", json={"name": "crash"}).json()
        api.post(f"/api/studies/{study['id']}/participants", json={"code": "P01"})
        participant = api.post(
            f"/api/studies/{study['id']}/participants", json={"code": "P02"}
        ).json()
        assert participant["condition_order"] == ["human", "shared"]
        created = api.post(
            f"/api/participants/{participant['id']}/runs", json={"condition": "human", "seed": SEED}
        )
        assert created.status_code == 201, created.text
        run = created.json()
        started = api.post(f"/api/runs/{run['id']}/start")
        assert started.status_code == 200 and started.json()["status"] == "running", started.text
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        operator.grasp_and_drop("Glue Bottle")
        # The next attempt starts with the next motion and is under way when the server dies.
        operator.hold([0.0, -0.6, 0.0, 0.0], 0.5)
        assert operator.state["trial"] is not None and operator.state["trial"]["index"] == 1
        kill1 = _kill_mid_run(served, operator, db_path, run["id"])

        trials = _trials(db_path, run["id"])
        # Every trial the server announced is on disk; the finished one finished, as it ended.
        assert set(trials) == operator.trials_seen == {0, 1}
        assert trials[0][0] == "Glue Bottle" and trials[0][1] is not None
        assert trials[0][2] == "dropped"
        assert trials[1][1] is None, "the trial cut off by the kill was still open"
        stored_before = _samples(db_path, run["id"])

        # --- second life: the run is interrupted; resume it at the next object -----------------
        served = _serve(data_dir)
        api = served.api
        interrupted = api.get(f"/api/runs/{run['id']}").json()
        assert interrupted["status"] == "interrupted"
        trials = _trials(db_path, run["id"])
        assert trials[0] == ("Glue Bottle", trials[0][1], "dropped")
        assert trials[1][1] is not None and trials[1][2] == "interrupted"

        resumed = api.post(f"/api/runs/{run['id']}/start")
        assert resumed.status_code == 200 and resumed.json()["status"] == "running", resumed.text
        # The kill is on record as a gap, and the cut-off trial lasted until its last sample.
        assert [g["kind"] for g in resumed.json()["gaps"]] == ["restart"]
        assert resumed.json()["gaps"][0]["first_tick"] == len(stored_before)
        cut = next(t for t in resumed.json()["trials"] if t["index"] == 1)
        assert cut["duration_s"] > 0.3, cut
        operator = _operator(served, run["operator_token"])
        operator.wait_for_state()
        # The object already attempted is off the table; the others are where they were.
        assert operator.obj("Glue Bottle")["status"] == "cleared"
        assert sum(o["status"] == "table" for o in operator.state["objects"]) == 14
        operator.hold([0.0, -0.6, 0.0, 0.0], 1.0)
        assert operator.state["trial"]["index"] == 2, "trial numbering continues"
        operator.close()
        finished = api.post(f"/api/runs/{run['id']}/finish")
        assert finished.status_code == 200 and finished.json()["status"] == "finished", (
            finished.text
        )

        samples = _samples(db_path, run["id"])
        # One tick numbering across both lives: the first life's samples as they were, the
        # second's after them, none twice (the primary key would refuse a double anyway).
        _assert_ticks_whole(samples)
        assert samples[: len(stored_before)] == stored_before
        assert len(samples) - len(stored_before) >= 90
        assert set(_trials(db_path, run["id"])) == {0, 1, 2}

        # --- killed again in the next run, which is then restarted instead --------------------
        created = api.post(
            f"/api/participants/{participant['id']}/runs", json={"condition": "shared"}
        )
        assert created.status_code == 201, created.text
        shared = created.json()
        assert api.post(f"/api/runs/{shared['id']}/start").json()["status"] == "running"
        operator = _operator(served, shared["operator_token"])
        operator.wait_for_state()
        operator.hold([0.0, -0.6, 0.0, 0.0], 1.5)
        kill2 = _kill_mid_run(served, operator, db_path, shared["id"])

        served = _serve(data_dir)
        api = served.api
        assert api.get(f"/api/runs/{shared['id']}").json()["status"] == "interrupted"
        restarted = api.post(f"/api/runs/{shared['id']}/restart")
        assert restarted.status_code == 201, restarted.text
        fresh = restarted.json()
        assert fresh["id"] != shared["id"]
        assert (fresh["status"], fresh["condition"]) == ("ready", "shared")
        assert fresh["operator_token"] and fresh["operator_token"] != shared["operator_token"]
        # The interrupted run stays on record, but it cannot be resumed or restarted a second
        # time: the participant would get two runs of one condition.
        assert api.get(f"/api/runs/{shared['id']}").json()["status"] == "interrupted"
        assert api.post(f"/api/runs/{shared['id']}/start").status_code == 409
        assert api.post(f"/api/runs/{shared['id']}/restart").status_code == 409
        assert api.post(f"/api/runs/{fresh['id']}/start").json()["status"] == "running"
        _report(
            "kill -9 figures: %.3f s / %d samples and %.3f s / %d samples lost; 0 trials lost",
            kill1.lost_s,
            kill1.lost_samples,
            kill2.lost_s,
            kill2.lost_samples,
        )
    finally:
        served.stop()


# --- PostgreSQL stopped mid-run ----------------------------------------------------------------


@dataclass
class PrivatePostgres:
    """A PostgreSQL instance of this test's own, run as the ``postgres`` OS user."""

    root: Path
    port: int

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/riso"

    def _as_postgres(self, *args: str) -> None:
        # initdb and postgres refuse to run as root.
        subprocess.run(
            ["runuser", "-u", "postgres", "--", *args],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            timeout=60,
        )

    def initdb(self) -> None:
        self._as_postgres(
            str(PG_BIN / "initdb"), "-D", str(self.data), "-U", "postgres", "-A", "trust",
            "--no-sync", "--no-instructions",
        )  # fmt: skip

    def start(self) -> None:
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1"
        self._as_postgres(
            str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-l", str(self.root / "log"),
            "-o", options, "-w", "start",
        )  # fmt: skip

    def stop(self) -> None:
        """Immediate shutdown: the server processes quit at once, like a crash of PostgreSQL."""
        self._as_postgres(str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop")

    def running(self) -> bool:
        return (self.data / "postmaster.pid").exists()


@pytest.fixture
def private_postgres() -> Iterator[PrivatePostgres]:
    missing = [name for name in ("initdb", "pg_ctl", "postgres") if not (PG_BIN / name).exists()]
    if missing:
        pytest.skip(f"PostgreSQL 15 binaries not found in {PG_BIN} ({', '.join(missing)})")
    try:
        postgres_user = pwd.getpwnam("postgres")
    except KeyError:
        pytest.skip("no 'postgres' OS user to run a private PostgreSQL instance as")
    if shutil.which("runuser") is None:
        pytest.skip("runuser is needed to run PostgreSQL as the 'postgres' user")
    # Not under pytest's tmp_path: its parents are private to root, and postgres must reach it.
    root = Path(tempfile.mkdtemp(prefix="riso-pg-"))
    os.chown(root, postgres_user.pw_uid, postgres_user.pw_gid)
    instance = PrivatePostgres(root, _free_port())
    try:
        instance.initdb()
        instance.start()
        admin = sa.create_engine(
            f"postgresql+psycopg://postgres@127.0.0.1:{instance.port}/postgres",
            isolation_level="AUTOCOMMIT",
        )
        with admin.connect() as connection:
            connection.exec_driver_sql("CREATE DATABASE riso")
        admin.dispose()
        yield instance
    finally:
        if instance.running():
            with contextlib.suppress(subprocess.CalledProcessError):
                instance.stop()
        shutil.rmtree(root, ignore_errors=True)


def _spool_size(ctx: ServerContext) -> tuple[int, int, int]:
    """Files, rows and bytes in the spool folder."""
    paths = sorted((ctx.settings.data_dir / "spool").glob("spool-*.jsonl"))
    rows = size = 0
    for path in paths:
        with contextlib.suppress(FileNotFoundError):
            data = path.read_bytes()
            rows += data.count(b"\n")
            size += len(data)
    return len(paths), rows, size


@pytest.mark.postgres
@pytest.mark.timeout(300)
def test_samples_spool_through_a_postgres_outage_none_lost_none_doubled(
    private_postgres: PrivatePostgres, tmp_path: Path
) -> None:
    settings = Settings(
        database_url=private_postgres.url, data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN
    )
    ctx = build_context(settings)
    try:
        run_id = _new_run(ctx, "outage")

        # Count the ticks the loop records for this run: the samples that must all arrive.
        recorded = [0]

        def count(view: Any) -> None:
            if view.run_id == run_id and view.run_status == "running" and view.tick is not None:
                recorded[0] += 1

        ctx.loop.listeners.append(count)
        ctx.loop.set_console(connected=True, visible=True, gamepad=True)
        stop_input = threading.Event()

        def operator() -> None:
            # The stick swept to and fro at the console's 60 Hz: motion, input time, trials.
            for seq in itertools.count(1):
                if stop_input.is_set():
                    return
                x = 0.6 * math.sin(seq / 60.0 * 2.0)
                ctx.loop.submit_input(
                    run_id, GamepadSnapshot.parse((0.0, x, 0.0, 0.0), (0.0,) * N_BUTTONS), seq
                )
                time.sleep(1 / 60)

        with ctx.sessions() as session:
            run_control.start_run(ctx, session, crud.get_run(session, run_id=run_id))
        feeder = threading.Thread(target=operator, daemon=True)
        feeder.start()
        time.sleep(1.5)

        private_postgres.stop()
        down_s = time.monotonic()
        ticks_at_stop = recorded[0]
        spool_files = (0, 0, 0)
        while time.monotonic() - down_s < 5.0:
            spool_files = max(spool_files, _spool_size(ctx))
            time.sleep(0.1)
        ticks_in_outage = recorded[0] - ticks_at_stop
        assert spool_files[0] >= 1 and spool_files[1] > 0, "nothing was spooled while down"
        assert ctx.writer.stats().spilled > 0

        private_postgres.start()
        up_s = time.monotonic()
        _wait_until(lambda: _spool_size(ctx)[0] == 0, "the replayer to empty the spool", 30.0)
        replay_s = time.monotonic() - up_s
        time.sleep(0.5)
        stop_input.set()
        feeder.join(2.0)

        with ctx.sessions() as session:
            run_control.finish_run(ctx, session, crud.get_run(session, run_id=run_id))
        ctx.loop.listeners.remove(count)
        stats = ctx.writer.stats()
        with ctx.sessions() as session:
            ticks = session.scalars(
                sa.select(models.Sample.tick)
                .where(models.Sample.run_id == run_id)
                .order_by(models.Sample.tick)
            ).all()
            finished = crud.get_run(session, run_id=run_id)
            trial_count = len(finished.trials)
        n = recorded[0]
        lost = n - len(set(ticks))
        doubled = len(ticks) - len(set(ticks))
        _report(
            "postgres outage: %d ticks recorded (%d while down for 5 s), %d stored, %d lost, "
            "%d doubled; spool peak %d file(s), %d rows, %d bytes; replay took %.2f s after the "
            "database came back; writer: %d spilled, %d dropped, %d rejected",
            n,
            ticks_in_outage,
            len(ticks),
            lost,
            doubled,
            *spool_files,
            replay_s,
            stats.spilled,
            stats.dropped,
            stats.rejected,
        )
        assert list(ticks) == list(range(n)), "every tick 0..N−1 exactly once"
        assert ticks_in_outage >= 400
        assert stats.dropped == 0 and stats.rejected == 0
        # The outage was bridged on disk, not in memory: once the first batch had waited out
        # spill_after_s, every later one went straight to the spool.
        assert stats.spilled >= 0.6 * ticks_in_outage, (stats.spilled, ticks_in_outage)
        assert _spool_size(ctx)[0] == 0
        assert finished.status == "finished" and finished.input_time_s is not None
        assert trial_count >= 1
    finally:
        ctx.close()


def test_a_run_finished_just_after_an_outage_gets_its_spooled_samples(tmp_path: Path) -> None:
    """Finishing replays the spool first, or the metrics would miss the outage's samples."""
    settings = Settings(database_url=None, data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN)
    ctx = build_context(settings, start_loop=False)
    try:
        assert ctx.replayer is not None
        # Only the finish may replay here: the replayer's own thread would do it in 2 s anyway.
        ctx.replayer.stop()
        run_id = _new_run(ctx, "spooled")
        with ctx.sessions() as session:
            run_control.start_run(ctx, session, crud.get_run(session, run_id=run_id))
        # 3 s of an operator pushing the arm along x at 0.1 m/s, all of it spooled.
        n = 300
        spool = FileSpool(settings.data_dir / "spool")
        spool.spill([_row(run_id, tick) for tick in range(n)])
        with ctx.sessions() as session:
            run_control.finish_run(ctx, session, crud.get_run(session, run_id=run_id))
        with ctx.sessions() as session:
            finished = crud.get_run(session, run_id=run_id)
            stored = session.scalar(
                sa.select(sa.func.count()).where(models.Sample.run_id == run_id)
            )
        assert stored == n
        # The paper's input time is per object of the run.
        assert finished.input_time_s == pytest.approx((n - 1) * PERIOD_S / finished.n_objects)
        assert not spool.pending_files()
    finally:
        ctx.close()


def test_a_trial_cut_off_during_an_outage_ends_at_its_last_spooled_sample(tmp_path: Path) -> None:
    """A crash during a database outage leaves samples in the spool only; the start-up that
    marks the run interrupted replays them first, so the cut-off trial ends where its samples
    end, not where the database's last ones did."""
    settings = Settings(database_url=None, data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN)
    ctx = build_context(settings, start_loop=False)
    try:
        assert ctx.replayer is not None
        ctx.replayer.stop()  # the outage: nothing replays before the crash
        run_id = _new_run(ctx, "outage crash")
        with ctx.sessions.begin() as session:
            run = crud.get_run(session, run_id=run_id)
            run.status = "running"
            run.station = ctx.station
            session.add(models.Trial(run_id=run_id, index=0, object="", grasp="", started_t_s=0.5))
        n = 300
        FileSpool(settings.data_dir / "spool").spill(
            [_row(run_id, tick, trial_index=0) for tick in range(n)]
        )
    finally:
        ctx.close()  # the crash, as far as the database can tell: the run is still running
    ctx = build_context(settings, start_loop=False)
    try:
        with ctx.sessions() as session:
            run = crud.get_run(session, run_id=run_id)
            stored = session.scalar(
                sa.select(sa.func.count()).where(models.Sample.run_id == run_id)
            )
            assert run.status == "interrupted"
            assert stored == n
            (trial,) = run.trials
            assert trial.ended_t_s == pytest.approx((n - 1) * PERIOD_S)
            assert trial.duration_s == pytest.approx((n - 1) * PERIOD_S - 0.5)
            assert trial.auto_failure_reason == "interrupted"
    finally:
        ctx.close()


def test_a_simulated_run_cut_off_by_a_crash_is_aborted_not_resumable(tmp_path: Path) -> None:
    """Resuming a cut-off simulation would carry on a simulated run with the live loop (and its
    clock from the last stored sample, behind trials already stored): start-up aborts it."""
    settings = Settings(database_url=None, data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN)
    ctx = build_context(settings, start_loop=False)
    try:
        run_id = _new_run(ctx, "simulation crash")
        with ctx.sessions.begin() as session:
            run = crud.get_run(session, run_id=run_id)
            run.status, run.simulated, run.station = "running", True, ctx.station
    finally:
        ctx.close()
    ctx = build_context(settings, start_loop=False)
    try:
        with ctx.sessions() as session:
            assert crud.get_run(session, run_id=run_id).status == "aborted"
            with pytest.raises(crud.Conflict, match="only a ready run can start"):
                run_control.start_run(ctx, session, crud.get_run(session, run_id=run_id))
            new_run, _token = run_control.restart_run(
                ctx, session, crud.get_run(session, run_id=run_id)
            )
            assert new_run.status == "ready" and new_run.id != run_id
    finally:
        ctx.close()


def test_ticks_lost_before_a_stop_stay_on_record_and_the_resumed_run_numbers_past_them(
    tmp_path: Path,
) -> None:
    """The writer alone knows the ticks it could keep nowhere; a stop before Finish must put
    them on record, or the resumed run would number on from the last stored tick and the
    loss would leave no trace (the run would look complete)."""
    settings = Settings(database_url=None, data_dir=tmp_path / "data", admin_token=ADMIN_TOKEN)
    ctx = build_context(settings, start_loop=False)
    try:
        assert ctx.replayer is not None
        ctx.replayer.stop()
        run_id = _new_run(ctx, "lost then stopped")
        with ctx.sessions() as session:
            run_control.start_run(ctx, session, crud.get_run(session, run_id=run_id))
        for tick in range(100):
            assert ctx.writer.submit(_row(run_id, tick))
        assert ctx.writer.flush(10.0)
        # The storage gives way: ticks 100-149 can be kept nowhere (a closed writer drops them,
        # and says which).
        ctx.writer.close()
        for tick in range(100, 150):
            assert not ctx.writer.submit(_row(run_id, tick))
        assert ctx.writer.lost_ranges(run_id) == [(100, 149)]
    finally:
        ctx.shutdown("SIGTERM")
    ctx = build_context(settings, start_loop=False)
    try:
        with ctx.sessions() as session:
            run = crud.get_run(session, run_id=run_id)
            assert run.status == "interrupted" and run.data_complete is False
            assert [(g.kind, g.first_tick, g.last_tick) for g in run.gaps] == [("lost", 100, 149)]
            run_control.start_run(ctx, session, run)
        with ctx.sessions() as session:
            gaps = crud.get_run(session, run_id=run_id).gaps
            assert sorted((g.kind, g.first_tick) for g in gaps) == [("lost", 100), ("restart", 150)]
        assert ctx.loop.call(lambda: ctx.loop._active.recorder.tick_index) == 150  # type: ignore[union-attr]
    finally:
        ctx.close()


def _row(run_id: int, tick: int, *, trial_index: int | None = None) -> SampleRow:
    record = replace(
        TickRecord.empty(),
        ee_m=np.array([0.3 + 0.001 * tick, 0.0, 0.3]),
        input_active=True,
        over_table=True,
        a_h=np.array([0.1, 0.0, 0.0]),
        a=np.array([0.1, 0.0, 0.0]),
        belief=np.full((1, 2), 0.5),
        grasps=("rigid", "soft"),
        objects=("Egg",),
    )
    return SampleRow.from_tick(
        record,
        run_id=run_id,
        tick=tick,
        t_s=tick * PERIOD_S,
        loop_dt_s=PERIOD_S,
        trial_index=trial_index,
        snapshot=GamepadSnapshot((0.0, -1.0, 0.0, 0.0), (0.0,) * N_BUTTONS),
    )
