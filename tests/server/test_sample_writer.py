"""SampleWriter: every row arrives once, in order; a full queue drops instead of blocking."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa

from server.models import Sample
from server.packing import unpack_f32
from server.sample_writer import SampleWriter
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
