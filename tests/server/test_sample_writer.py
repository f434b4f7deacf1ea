"""SampleWriter: every row arrives once, in order; a full queue drops instead of blocking."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa

from riso_control.catalog import load_catalog
from riso_control.controller import Controller, ControllerConfig, TickRecord
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot, OperatorCommand
from riso_control.scene import random_layout
from riso_control.sim import Simulator
from server.db.models import Sample
from server.db.packing import unpack_f32
from server.db.sample_writer import SAMPLE_COLUMNS, SampleRow, SampleWriter
from tests.server.helpers import sample_row

pytestmark = pytest.mark.timeout(60)


def _ticks(engine: sa.Engine, run_id: int) -> list[int]:
    with engine.connect() as connection:
        return list(
            connection.scalars(
                sa.select(Sample.tick).where(Sample.run_id == run_id).order_by(Sample.tick)
            )
        )


@contextmanager
def _writer_statements_held(
    engine: sa.Engine,
) -> Iterator[tuple[threading.Event, threading.Event]]:
    """Holds the writer thread inside its next statement until `release` is set.

    The listener is removed only after the block, which must close the writer first: removing
    it while the writer thread runs the listeners would break that thread's iteration.
    """
    entered, release = threading.Event(), threading.Event()

    def hold(*_args: Any) -> None:
        if threading.current_thread().name == "sample-writer" and not release.is_set():
            entered.set()
            release.wait(30)

    sa.event.listen(engine, "before_cursor_execute", hold)
    try:
        yield entered, release
    finally:
        release.set()
        sa.event.remove(engine, "before_cursor_execute", hold)


def test_rows_are_all_written_in_order_with_their_values(
    engine: sa.Engine, committed_run: int
) -> None:
    with SampleWriter(engine, batch_rows=700) as writer:
        for tick in range(5000):
            assert writer.submit(sample_row(committed_run, tick))
        assert writer.flush(timeout_s=30)
    stats = writer.stats()
    assert stats.written == 5000 and stats.dropped == 0 and stats.last_error is None
    assert stats.batches >= 5000 // 700

    assert _ticks(engine, committed_run) == list(range(5000))
    with engine.connect() as connection:
        last = connection.execute(
            sa.select(Sample).where(Sample.run_id == committed_run, Sample.tick == 4999)
        ).one()
    expected = sample_row(committed_run, 4999)
    assert last.t_s == expected.t_s and last.ee_z_m == expected.ee_z_m
    assert last.input_active is False and last.over_table is True
    np.testing.assert_array_equal(unpack_f32(last.q_rad), unpack_f32(expected.q_rad))


def test_a_row_written_twice_is_stored_once_and_the_batch_still_succeeds(
    engine: sa.Engine, committed_run: int
) -> None:
    with SampleWriter(engine) as writer:
        for tick in range(100):
            writer.submit(sample_row(committed_run, tick))
        assert writer.flush(timeout_s=30)
        # A retry after a lost acknowledgement resends rows 50..99 along with new ones.
        for tick in range(50, 150):
            writer.submit(sample_row(committed_run, tick, force_n=-1.0))
        assert writer.flush(timeout_s=30)
    assert writer.last_error is None
    assert _ticks(engine, committed_run) == list(range(150))
    with engine.connect() as connection:
        result = connection.execute(
            sa.select(Sample.tick, Sample.force_n).where(Sample.run_id == committed_run)
        )
        forces = {tick: force_n for tick, force_n in result}
    assert forces[60] == sample_row(committed_run, 60).force_n  # the first write is kept
    assert forces[120] == -1.0


def test_a_full_queue_drops_rows_without_blocking_and_counts_them(
    engine: sa.Engine, committed_run: int
) -> None:
    with (
        _writer_statements_held(engine) as (entered, release),
        SampleWriter(engine, max_queue_rows=10, batch_interval_s=0.01) as writer,
    ):
        writer.submit(sample_row(committed_run, 0))
        assert entered.wait(10), "writer never started its batch"
        accepted = [writer.submit(sample_row(committed_run, tick)) for tick in range(1, 11)]
        start_s = time.perf_counter()
        refused = [writer.submit(sample_row(committed_run, tick)) for tick in range(11, 111)]
        elapsed_s = time.perf_counter() - start_s
        assert all(accepted) and not any(refused)
        assert writer.dropped == 100 and writer.stats().queued == 10
        # Blocking would take until the database came back (30 s here); 100 refused submits
        # take microseconds each, so 0.1 s leaves room for a loaded machine.
        assert elapsed_s < 0.1
        release.set()
        assert writer.flush(timeout_s=30)
    assert _ticks(engine, committed_run) == list(range(11))


def test_flush_makes_rows_visible_to_other_connections_without_waiting_for_the_batch(
    engine: sa.Engine, committed_run: int
) -> None:
    # A batch interval far longer than the test: only flush can get these rows written.
    with SampleWriter(engine, batch_interval_s=60.0, batch_rows=100_000) as writer:
        for tick in range(250):
            writer.submit(sample_row(committed_run, tick))
        start_s = time.perf_counter()
        assert writer.flush(timeout_s=10)
        assert time.perf_counter() - start_s < 5.0
        assert len(_ticks(engine, committed_run)) == 250


def test_rows_survive_a_database_outage_and_are_written_once_it_is_back(
    engine: sa.Engine, committed_run: int
) -> None:
    failures = {"left": 3}

    def fail(*_args: Any) -> None:
        if threading.current_thread().name == "sample-writer" and failures["left"] > 0:
            failures["left"] -= 1
            raise sa.exc.OperationalError("INSERT", None, ConnectionError("server closed"))

    sa.event.listen(engine, "before_cursor_execute", fail)
    try:
        with SampleWriter(engine, retry_initial_s=0.01) as writer:
            for tick in range(300):
                writer.submit(sample_row(committed_run, tick))
            assert writer.flush(timeout_s=30)
    finally:
        sa.event.remove(engine, "before_cursor_execute", fail)
    stats = writer.stats()
    assert (
        stats.retries == 3 and stats.last_error is not None and "server closed" in stats.last_error
    )
    assert _ticks(engine, committed_run) == list(range(300))


def test_a_row_the_database_refuses_costs_only_itself(
    engine: sa.Engine, committed_run: int
) -> None:
    with SampleWriter(engine) as writer:
        for tick in range(20):
            writer.submit(sample_row(committed_run, tick))
        writer.submit(sample_row(committed_run + 10_000, 0))  # no such run: foreign key fails
        assert writer.flush(timeout_s=30)
    assert writer.stats().rejected == 1
    assert _ticks(engine, committed_run) == list(range(20))


def test_submit_after_close_is_refused(engine: sa.Engine, committed_run: int) -> None:
    writer = SampleWriter(engine)
    writer.submit(sample_row(committed_run, 0))
    assert writer.close(timeout_s=10)
    assert not writer.submit(sample_row(committed_run, 1))
    assert _ticks(engine, committed_run) == [0]


def _live_records(n_ticks: int) -> list[TickRecord]:
    """Ticks of the real controller on the simulator: the operator drives forward and lowers the
    pad pressure a little every tick, so the commanded and the measured pressure differ."""
    specs = load_catalog()
    sim = Simulator(specs, random_layout(specs, 4))
    controller = Controller(ControllerConfig(mode="shared"))
    controller.set_objects(sim.object_views())
    command = OperatorCommand(np.array([0.05, 0.0, 0.0]), True, d_pressure_psi=-0.37)
    records = []
    for _ in range(n_ticks):
        robot_command, record = controller.tick(sim.state(), command)
        sim.apply(robot_command)
        sim.step()
        records.append(record)
    return records


def test_a_sample_written_from_a_tick_carries_its_pressure_setpoint(
    engine: sa.Engine, committed_run: int
) -> None:
    records = _live_records(20)
    snapshot = GamepadSnapshot((0.0, -0.4, 0.0, 0.0), (0.0,) * N_BUTTONS)
    with SampleWriter(engine) as writer:
        for tick, record in enumerate(records):
            row = SampleRow.from_tick(
                record, run_id=committed_run, tick=tick, t_s=0.01 * tick, loop_dt_s=0.01,
                trial_index=None, snapshot=snapshot,
            )  # fmt: skip
            assert writer.submit(row)
        assert writer.flush(timeout_s=30)
    with engine.connect() as connection:
        stored = connection.execute(
            sa.select(Sample.pressure_setpoint_psi, Sample.pressure_psi)
            .where(Sample.run_id == committed_run)
            .order_by(Sample.tick)
        ).all()
    assert [s for s, _ in stored] == [r.pressure_setpoint_psi for r in records]
    assert [p for _, p in stored] == [r.pressure_psi for r in records]
    # The operator's command, not the regulator's reading: 20 steps of -0.37 psi.
    assert stored[-1][0] == pytest.approx(-7.4)
    assert stored[-1][0] != stored[-1][1]


def test_a_row_reads_back_as_the_tick_it_was_written_from() -> None:
    record = _live_records(30)[-1]
    row = SampleRow.from_tick(
        record, run_id=1, tick=29, t_s=0.29, loop_dt_s=0.01, trial_index=0,
        snapshot=GamepadSnapshot.neutral(),
    )  # fmt: skip
    back = row.to_record(objects=record.objects, grasps=record.grasps, mode=record.mode)
    stored = {f.name for f in dataclasses.fields(SampleRow)} | {"ee_m"}
    for f in dataclasses.fields(TickRecord):
        mine, theirs = getattr(back, f.name), getattr(record, f.name)
        if f.name == "t_s":
            assert mine == 0.29  # the run's clock, as stored
        elif f.name in stored or f.name == "grasp_pos_m":
            # Stored (vectors as float32), or recomputed from what is stored.
            np.testing.assert_allclose(mine, theirs, atol=1e-6, err_msg=f.name)
        elif f.name in ("objects", "grasps", "mode"):
            assert mine == theirs
        else:
            # Not stored: the "no run yet" value, never a made-up one.
            empty = getattr(TickRecord.empty(), f.name)
            np.testing.assert_array_equal(mine, empty, err_msg=f.name)
    with pytest.raises(ValueError, match="labels"):
        row.to_record(objects=record.objects[:-1])


def test_every_sample_row_field_is_a_samples_column_of_the_same_nullability() -> None:
    table = Sample.__table__
    assert set(SAMPLE_COLUMNS) == set(table.c.keys())
    for f in dataclasses.fields(SampleRow):
        assert table.c[f.name].nullable == ("None" in str(f.type)), f.name
