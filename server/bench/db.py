"""Database benchmarks behind `riso bench` (``sqlite_samples_per_s``, ``postgres_samples_per_s``,
``export_1m_samples_s``, ``export_1m_samples_peak_mb``).

Each benchmark works on a fresh, throwaway database: a SQLite file in a temporary directory, or
on PostgreSQL a new schema in the given database, dropped afterwards. Nothing is printed; the
functions return their figures.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import make_url

from riso_control.controller import TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from server.db.engine import make_engine, make_session_factory, upgrade_to_head
from server.db.models import Participant, Run, Sample, Study
from server.db.packing import pack_f32
from server.db.sample_writer import SAMPLE_COLUMNS, SampleRow, SampleWriter

N_OBJECTS = 15
REPO_ROOT = Path(__file__).resolve().parents[2]
N_GRASPS = 3


@contextlib.contextmanager
def fresh_database(url: str) -> Iterator[tuple[sa.Engine, str | None]]:
    """Makes an empty database at head, and removes it afterwards.

    Args:
        url: For SQLite any SQLite URL (only the dialect is used: the file goes in a new
            temporary directory); for PostgreSQL the database in which a schema
            ``riso_bench_<random>`` is created.

    Yields:
        The engine and, on PostgreSQL, the schema name (``None`` on SQLite).
    """
    sa_url = make_url(url)
    if sa_url.get_backend_name() == "sqlite":
        with tempfile.TemporaryDirectory(prefix="riso-bench-") as directory:
            engine = make_engine(f"sqlite:///{os.path.join(directory, 'bench.sqlite3')}")
            try:
                upgrade_to_head(engine)
                yield engine, None
            finally:
                engine.dispose()
        return
    schema = f"riso_bench_{secrets.token_hex(4)}"
    admin = sa.create_engine(sa_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
        engine = make_engine(sa_url, schema=schema)
        try:
            upgrade_to_head(engine)
            yield engine, schema
        finally:
            engine.dispose()
            with admin.connect() as connection:
                connection.exec_driver_sql(f'DROP SCHEMA "{schema}" CASCADE')
    finally:
        admin.dispose()


def _make_run(engine: sa.Engine) -> tuple[int, int]:
    """Creates a study, a participant and a run; returns (study id, run id)."""
    with make_session_factory(engine)() as session, session.begin():
        study = Study(name="bench", protocol="riso-2023", protocol_spec={})
        participant = Participant(study=study, code="B01", condition_order=["human"], position=0)
        run = Run(
            participant=participant,
            condition="human",
            seed=0,
            layout=[],
            operator_token_hash=secrets.token_hex(32),
            n_objects=N_OBJECTS,
        )
        session.add(run)
        session.flush()
        return study.id, run.id


def _rows(run_id: int, n_rows: int, start_tick: int = 0) -> list[SampleRow]:
    """Realistic rows: distinct values, full-size vectors (15×3 belief)."""
    rng = np.random.default_rng(start_tick)
    base = TickRecord.empty()
    belief = np.full((N_OBJECTS, N_GRASPS), 1.0 / (N_OBJECTS * N_GRASPS))
    out = []
    for tick in range(start_tick, start_tick + n_rows):
        values = rng.random(8)
        record = replace(
            base,
            ee_m=values[:3],
            force_n=float(values[3]) * 10.0,
            pressure_psi=float(values[4]) * 5.0,
            pressure_setpoint_psi=float(values[4]) * 5.0,
            gripper_width_m=0.04,
            alpha=float(values[5]),
            input_active=bool(values[6] > 0.5),
            over_table=bool(values[7] > 0.2),
            q_rad=rng.random(7),
            a_h=values[:3],
            a_r=values[3:6],
            a=values[2:5],
            belief=belief,
        )
        snapshot = GamepadSnapshot(tuple(values[:4].tolist()), (0.0,) * N_BUTTONS)
        out.append(
            SampleRow.from_tick(
                record,
                run_id=run_id,
                tick=tick,
                t_s=tick * 0.01,
                loop_dt_s=0.01,
                trial_index=tick // 3000,
                snapshot=snapshot,
            )
        )
    return out


def bench_sample_writes(url: str, n_rows: int = 100_000) -> float:
    """Sustained sample writes through :class:`SampleWriter`, in samples per second.

    The rows are built first (not timed), then submitted as fast as possible with a queue large
    enough to hold them all; the time runs from the first submit until ``flush`` reports every
    row durable. This is the writer's drain rate, far above the 100 Hz the loop needs.

    Args:
        url: The database (see :func:`fresh_database`).
        n_rows: Rows to write.

    Returns:
        Samples per second.

    Raises:
        RuntimeError: If rows were dropped or not all written.
    """
    with fresh_database(url) as (engine, _schema):
        _study_id, run_id = _make_run(engine)
        rows = _rows(run_id, n_rows)
        writer = SampleWriter(engine, max_queue_rows=n_rows + 1)
        try:
            start_s = time.perf_counter()
            for row in rows:
                writer.submit(row)
            if not writer.flush(timeout_s=600.0):
                raise RuntimeError(f"flush timed out; last error: {writer.last_error}")
            elapsed_s = time.perf_counter() - start_s
        finally:
            writer.close()
        stats = writer.stats()
        with engine.connect() as connection:
            count = connection.scalar(sa.select(sa.func.count()).select_from(Sample))
        if stats.dropped or count != n_rows:
            raise RuntimeError(f"expected {n_rows} rows, found {count}; {stats}")
        return n_rows / elapsed_s


def fill_samples(engine: sa.Engine, run_ids: list[int], n_rows: int) -> None:
    """Bulk-inserts ``n_rows`` samples spread over ``run_ids`` (setup, not timed)."""
    vector3 = pack_f32(np.zeros(3))
    fixed: dict[str, Any] = {
        "gripper_width_m": 0.04,
        "loop_dt_s": 0.01,
        "q_rad": pack_f32(np.zeros(7)),
        "a_h": vector3,
        "a_r": vector3,
        "a": vector3,
        "belief": pack_f32(np.zeros((N_OBJECTS, N_GRASPS))),
        "belief_n": N_OBJECTS,
        "belief_g": N_GRASPS,
        "axes": pack_f32(np.zeros(4)),
        "buttons": pack_f32(np.zeros(17)),
        "started_unix_s": None,
    }
    per_run = -(-n_rows // len(run_ids))
    rng = np.random.default_rng(1)
    chunk_rows = 20_000
    done = 0
    for run_id in run_ids:
        tick = 0
        while tick < per_run and done < n_rows:
            count = min(chunk_rows, per_run - tick, n_rows - done)
            values = rng.random((count, 6)).tolist()
            params = [
                {
                    "run_id": run_id,
                    "tick": tick + i,
                    "t_s": (tick + i) * 0.01,
                    "ee_x_m": v[0],
                    "ee_y_m": v[1],
                    "ee_z_m": v[2],
                    "force_n": v[3] * 10.0,
                    "pressure_psi": v[4] * 5.0,
                    "pressure_setpoint_psi": v[4] * 5.0,
                    "alpha": v[5],
                    "input_active": v[0] > 0.5,
                    "over_table": v[1] > 0.2,
                    "trial_index": (tick + i) // 3000,
                    **fixed,
                }
                for i, v in enumerate(values)
            ]
            assert set(params[0]) == set(SAMPLE_COLUMNS)
            with engine.begin() as connection:
                connection.execute(sa.insert(Sample), params)
            tick += count
            done += count


def bench_export(url: str, n_rows: int = 1_000_000) -> tuple[float, float]:
    """CSV export of ``n_rows`` samples (10 runs of one study): wall time and peak memory.

    The export runs in a fresh child interpreter (so it shares no memory with this one) that
    streams :func:`server.db.export.export_csv` (what the export route serves) to
    ``/dev/null``. The time is measured around the export only. The peak is the child's
    peak resident set (``VmHWM``) over its whole life, including the Python interpreter and its
    imports (numpy, SQLAlchemy: about 70 MB), so it overstates the export's own share. The
    child imports only what the export runs on (``server/bench/export_child.py``), not the
    control core, whose compiled kernels load numba's compiler (about 125 MB) into any process
    that imports them: the server holds that once, whatever it exports.
    The database server's memory (PostgreSQL backends) is not included.

    Args:
        url: The database (see :func:`fresh_database`).
        n_rows: Samples to export.

    Returns:
        (seconds, peak resident MB, where MB = 10**6 bytes).

    Raises:
        RuntimeError: If the child fails.
    """
    with fresh_database(url) as (engine, schema):
        study_id, first_run_id = _make_run(engine)
        run_ids = [first_run_id]
        with make_session_factory(engine)() as session, session.begin():
            participant_id = session.get_one(Run, first_run_id).participant_id
            for _ in range(9):
                run = Run(
                    participant_id=participant_id,
                    condition="human",
                    seed=0,
                    layout=[],
                    operator_token_hash=secrets.token_hex(32),
                    n_objects=N_OBJECTS,
                )
                session.add(run)
                session.flush()
                run_ids.append(run.id)
        fill_samples(engine, run_ids, n_rows)
        if engine.dialect.name == "postgresql":
            with engine.begin() as connection:
                connection.exec_driver_sql("ANALYZE")
        child_url = engine.url.render_as_string(hide_password=False)
        with tempfile.TemporaryDirectory(prefix="riso-bench-") as directory:
            result_path = Path(directory) / "export.json"
            # A fresh interpreter (not fork, not multiprocessing's spawn, which would re-run the
            # caller's __main__) so that the peak reflects the export alone.
            code = "import sys; from server.bench.export_child import main; main(*sys.argv[1:])"
            environment = dict(os.environ)
            environment["PYTHONPATH"] = os.pathsep.join(
                filter(None, [str(REPO_ROOT), environment.get("PYTHONPATH")])
            )
            completed = subprocess.run(
                [
                    sys.executable,
                    "-c",
                    code,
                    child_url,
                    schema or "",
                    str(study_id),
                    str(result_path),
                ],
                env=environment,
                capture_output=True,
                text=True,
                check=False,
            )
            if completed.returncode != 0:
                raise RuntimeError(f"export child process failed: {completed.stderr[-2000:]}")
            result = json.loads(result_path.read_text(encoding="utf-8"))
        elapsed_s = float(result["elapsed_s"])
        peak_kib = int(result["peak_kib"])
        return float(elapsed_s), peak_kib * 1024 / 1e6
