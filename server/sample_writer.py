"""Background writer for per-tick samples: the control loop never waits for the database.

The control loop calls :meth:`SampleWriter.submit` once per tick. It puts the row in a bounded
queue and returns at once; when the queue is full the row is dropped and counted, because a late
tick would hurt the participant more than a missing log line. A writer thread takes rows off the
queue in batches and inserts each batch in one transaction with ON CONFLICT DO NOTHING on the
``(run_id, tick)`` key, so that a batch retried after a lost acknowledgement is not doubled.

When the database cannot be reached the writer keeps its batch and retries with exponential
backoff; no row it has taken is lost. While it waits, the queue fills and further rows are
dropped, unless a :class:`SampleSpool` is configured: the writer then hands failing batches to
the spool (e.g. a file on local disk) and keeps draining the queue.
"""

from __future__ import annotations

import contextlib
import logging
import operator
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa

from server.models import Sample
from server.packing import pack_f32

logger = logging.getLogger(__name__)

# How often a run of drops is reported, so that a stalled database does not flood the log at the
# loop rate.
DROP_LOG_INTERVAL_S = 5.0


@dataclass(frozen=True)
class SampleRow:
    """One control tick, as stored in the ``samples`` table.

    Vectors are ``bytes`` of little-endian float32 (:func:`server.packing.pack_f32`), not numpy
    arrays: bytes are immutable, so the control loop can keep reusing its arrays after
    :meth:`SampleWriter.submit` without the writer thread seeing them change, and the writer does
    no conversion work. Build rows from arrays with :meth:`from_arrays`.

    Attributes:
        run_id: The run.
        tick: Tick number since the run started, from 0; unique per run.
        t_s: Seconds since the run started.
        ee_x_m, ee_y_m, ee_z_m: End-effector (flange) position, base frame, metres.
        force_n: Grip force, newtons.
        pressure_psi: Soft pad pressure, psi.
        gripper_width_m: Gripper opening, metres.
        alpha: Blending weight of the operator's action, in [0, 1].
        input_active: Whether the operator's input was non-zero this tick.
        over_table: Whether the end effector was above the table.
        loop_dt_s: Measured duration since the previous tick, seconds.
        trial_index: Index of the current trial (object), if any.
        q_rad: Joint angles, shape (7,), radians, packed.
        a_h: Operator action, shape (3,), base frame, packed.
        a_r: Assistance action, shape (3,), base frame, packed.
        a: Blended action, shape (3,), base frame, packed.
        belief: Belief over (object, grasp), shape (belief_n, belief_g), row-major, packed.
        belief_n: Number of objects in the belief.
        belief_g: Number of grasp types in the belief.
        axes: Gamepad axes, shape (4,), packed.
        buttons: Gamepad buttons, shape (17,), packed.
    """

    run_id: int
    tick: int
    t_s: float
    ee_x_m: float
    ee_y_m: float
    ee_z_m: float
    force_n: float
    pressure_psi: float
    gripper_width_m: float
    alpha: float
    input_active: bool
    over_table: bool
    loop_dt_s: float
    trial_index: int | None
    q_rad: bytes
    a_h: bytes
    a_r: bytes
    a: bytes
    belief: bytes
    belief_n: int
    belief_g: int
    axes: bytes
    buttons: bytes

    @classmethod
    def from_arrays(
        cls,
        *,
        run_id: int,
        tick: int,
        t_s: float,
        ee_m: npt.ArrayLike,
        force_n: float,
        pressure_psi: float,
        gripper_width_m: float,
        alpha: float,
        input_active: bool,
        over_table: bool,
        loop_dt_s: float,
        trial_index: int | None,
        q_rad: npt.ArrayLike,
        a_h: npt.ArrayLike,
        a_r: npt.ArrayLike,
        a: npt.ArrayLike,
        belief: npt.ArrayLike,
        axes: npt.ArrayLike,
        buttons: npt.ArrayLike,
    ) -> SampleRow:
        """Builds a row from arrays, packing the vectors (about 5 µs in all).

        Args:
            run_id: The run.
            tick: Tick number since the run started.
            t_s: Seconds since the run started.
            ee_m: End-effector position, shape (3,), base frame, metres.
            force_n: Grip force, newtons.
            pressure_psi: Pad pressure, psi.
            gripper_width_m: Gripper opening, metres.
            alpha: Blending weight.
            input_active: Whether operator input was non-zero.
            over_table: Whether the end effector was above the table.
            loop_dt_s: Measured tick period, seconds.
            trial_index: Current trial, if any.
            q_rad: Joint angles, shape (7,).
            a_h: Operator action, shape (3,).
            a_r: Assistance action, shape (3,).
            a: Blended action, shape (3,).
            belief: Belief, shape (N, G).
            axes: Gamepad axes, shape (4,).
            buttons: Gamepad buttons, shape (17,).

        Returns:
            The row.

        Raises:
            ValueError: If ``ee_m`` does not have 3 elements or ``belief`` is not 2-D.
        """
        ee = np.asarray(ee_m, dtype=np.float64).reshape(-1)
        if ee.shape != (3,):
            raise ValueError(f"ee_m must have 3 elements, got shape {np.shape(ee_m)}")
        belief_arr = np.asarray(belief, dtype=np.float32)
        if belief_arr.ndim != 2:
            raise ValueError(f"belief must be (N, G), got shape {belief_arr.shape}")
        return cls(
            run_id=run_id,
            tick=tick,
            t_s=float(t_s),
            ee_x_m=float(ee[0]),
            ee_y_m=float(ee[1]),
            ee_z_m=float(ee[2]),
            force_n=float(force_n),
            pressure_psi=float(pressure_psi),
            gripper_width_m=float(gripper_width_m),
            alpha=float(alpha),
            input_active=bool(input_active),
            over_table=bool(over_table),
            loop_dt_s=float(loop_dt_s),
            trial_index=trial_index,
            q_rad=pack_f32(q_rad),
            a_h=pack_f32(a_h),
            a_r=pack_f32(a_r),
            a=pack_f32(a),
            belief=pack_f32(belief_arr),
            belief_n=int(belief_arr.shape[0]),
            belief_g=int(belief_arr.shape[1]),
            axes=pack_f32(axes),
            buttons=pack_f32(buttons),
        )


SAMPLE_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(SampleRow))


class SampleSpool(Protocol):
    """Where batches go when the database is unavailable (the hook for a disk spool).

    ``spill`` runs on the writer thread and must make the rows durable before it returns (the
    writer then counts them as spilled and lets ``flush`` succeed). Replaying spilled rows is the
    spool owner's job, e.g. by submitting them again once the database is back: the ON CONFLICT
    DO NOTHING insert makes a replay of rows that did reach the database harmless.
    """

    def spill(self, rows: Sequence[SampleRow]) -> None:
        """Stores rows durably somewhere other than the database."""
        ...


@dataclass(frozen=True)
class SampleWriterStats:
    """A snapshot of the writer's counters.

    Attributes:
        submitted: Rows accepted by :meth:`SampleWriter.submit`.
        written: Rows committed to the database (a duplicate ignored by ON CONFLICT counts).
        dropped: Rows refused by ``submit`` because the queue was full.
        rejected: Rows the database refused on their own (e.g. a run that does not exist).
        spilled: Rows handed to the spool.
        batches: Batches committed.
        retries: Failed batch attempts that were retried.
        queued: Rows waiting in the queue.
        last_error: The last database error, if any.
    """

    submitted: int
    written: int
    dropped: int
    rejected: int
    spilled: int
    batches: int
    retries: int
    queued: int
    last_error: str | None


class _Flush:
    """Queue marker: write what you have now (from :meth:`SampleWriter.flush`)."""


_FLUSH = _Flush()


class _Stop:
    """Queue marker: the writer thread should finish."""


_STOP = _Stop()

# Errors caused by the rows themselves: retrying the same batch can never succeed, so the batch
# is split to keep the good rows. Everything else (connection lost, server restarting, disk
# full, schema not yet migrated) is retried with backoff.
_ROW_ERRORS = (sa.exc.IntegrityError, sa.exc.DataError)


class SampleWriter:
    """Writes :class:`SampleRow` s to the database from a background thread.

    The thread starts in the constructor; use :meth:`close` (or ``with``) to stop it.

    Args:
        engine: Engine for SQLite or PostgreSQL.
        max_queue_rows: Capacity of the queue; at 100 Hz the default holds 10 minutes.
        batch_rows: Most rows per insert transaction.
        batch_interval_s: Longest time a row waits in a partial batch.
        retry_initial_s: First backoff after a failed batch.
        retry_max_s: Longest backoff.
        spool: Optional place for batches while the database is down.
        spill_after_s: With a spool, how long a batch keeps failing before it is spilled. Once
            one batch has been spilled the database is known to be away, and every later batch
            that fails is spilled at once, until a batch is written again.

    Raises:
        ValueError: For a database other than SQLite or PostgreSQL, or bad sizes.
    """

    def __init__(
        self,
        engine: sa.Engine,
        *,
        max_queue_rows: int = 60_000,
        batch_rows: int = 2000,
        batch_interval_s: float = 0.1,
        retry_initial_s: float = 0.05,
        retry_max_s: float = 2.0,
        spool: SampleSpool | None = None,
        spill_after_s: float = 0.5,
    ) -> None:
        if max_queue_rows < 1 or batch_rows < 1:
            raise ValueError("max_queue_rows and batch_rows must be at least 1")
        self._engine = engine
        self._batch_rows = batch_rows
        self._batch_interval_s = batch_interval_s
        self._retry_initial_s = retry_initial_s
        self._retry_max_s = retry_max_s
        self._spool = spool
        self._spill_after_s = spill_after_s
        self._insert_sql = _insert_sql(engine.dialect)
        self._queue: queue.Queue[SampleRow | _Flush | _Stop] = queue.Queue(max_queue_rows)

        self._lock = threading.Lock()
        self._done = threading.Condition(self._lock)
        self._submitted = 0
        self._durable = 0  # written + rejected + spilled: rows the writer is finished with
        self._written = 0
        self._dropped = 0
        self._rejected = 0
        self._spilled = 0
        self._batches = 0
        self._retries = 0
        self._last_error: str | None = None
        self._dropped_since_log = 0
        self._last_drop_log_s = -float("inf")

        # Set when a batch was spilled and cleared by the next batch written: the outage is
        # known, so later batches go to the spool after one failed attempt. Without it each batch
        # would wait out spill_after_s (and its backoff) in memory, so a crash during an outage
        # would lose seconds of samples. Only the writer thread touches it.
        self._in_outage = False
        self._closing = False
        self._abandon = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sample-writer", daemon=True)
        self._thread.start()

    # -- control loop side -------------------------------------------------------------------

    def submit(self, row: SampleRow) -> bool:
        """Queues a row for writing; never blocks.

        Args:
            row: The sample.

        Returns:
            ``True`` if queued, ``False`` if dropped because the queue was full or the writer is
            closed.
        """
        with self._lock:
            if not self._closing:
                try:
                    self._queue.put_nowait(row)
                except queue.Full:
                    pass
                else:
                    self._submitted += 1
                    return True
            self._dropped += 1
            self._dropped_since_log += 1
            now_s = time.monotonic()
            if now_s - self._last_drop_log_s >= DROP_LOG_INTERVAL_S:
                logger.warning(
                    "sample queue full or closed: dropped %d sample(s) (%d in all); last error: %s",
                    self._dropped_since_log,
                    self._dropped,
                    self._last_error,
                )
                self._dropped_since_log = 0
                self._last_drop_log_s = now_s
            return False

    # -- caller side -------------------------------------------------------------------------

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Waits until every row submitted before this call is durable.

        Args:
            timeout_s: Longest wait, seconds.

        Returns:
            ``True`` when all those rows were committed (or rejected by the database, or
            spilled), ``False`` on timeout, e.g. while the database is unreachable.
        """
        deadline_s = time.monotonic() + timeout_s
        with self._lock:
            target = self._submitted
            if self._durable >= target:
                return True
        # Wake the writer so that it does not wait out its batch interval. The queue may be full
        # (then the writer is busy anyway), so this waits for room but gives up quietly.
        with contextlib.suppress(queue.Full):
            self._queue.put(_FLUSH, timeout=max(0.0, deadline_s - time.monotonic()))
        with self._done:
            return self._done.wait_for(
                lambda: self._durable >= target, timeout=max(0.0, deadline_s - time.monotonic())
            )

    def close(self, timeout_s: float = 10.0) -> bool:
        """Writes what is queued, then stops the thread; later submits are dropped.

        Args:
            timeout_s: Longest wait for the queue to drain. After it, a batch still failing is
                given up (handed to the spool if any, else logged as lost).

        Returns:
            ``True`` if everything submitted was made durable.
        """
        deadline_s = time.monotonic() + timeout_s
        with self._lock:
            already_closing = self._closing
            self._closing = True
        if not already_closing:
            try:
                self._queue.put(_STOP, timeout=max(0.0, timeout_s))
            except queue.Full:
                self._abandon.set()
        self._thread.join(max(0.0, deadline_s - time.monotonic()))
        if self._thread.is_alive():
            self._abandon.set()
            self._thread.join(self._retry_max_s + 1.0)
        with self._lock:
            return self._durable >= self._submitted

    def __enter__(self) -> SampleWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def stats(self) -> SampleWriterStats:
        """Returns a consistent snapshot of the counters."""
        with self._lock:
            return SampleWriterStats(
                submitted=self._submitted,
                written=self._written,
                dropped=self._dropped,
                rejected=self._rejected,
                spilled=self._spilled,
                batches=self._batches,
                retries=self._retries,
                queued=self._queue.qsize(),
                last_error=self._last_error,
            )

    @property
    def written(self) -> int:
        """Rows committed to the database."""
        return self._written

    @property
    def dropped(self) -> int:
        """Rows dropped by :meth:`submit`."""
        return self._dropped

    @property
    def batches(self) -> int:
        """Batches committed."""
        return self._batches

    @property
    def last_error(self) -> str | None:
        """The last database error, if any."""
        return self._last_error

    # -- writer thread -----------------------------------------------------------------------

    def _run(self) -> None:
        batch: list[SampleRow] = []
        batch_deadline_s = 0.0
        stopping = False
        while not stopping:
            write_now = False
            timeout_s = (
                max(0.0, batch_deadline_s - time.monotonic()) if batch else self._batch_interval_s
            )
            try:
                item = self._queue.get(timeout=timeout_s)
            except queue.Empty:
                write_now = bool(batch)
            else:
                # Take what is already there without waiting, up to a full batch.
                while True:
                    if isinstance(item, SampleRow):
                        if not batch:
                            batch_deadline_s = time.monotonic() + self._batch_interval_s
                        batch.append(item)
                        if len(batch) >= self._batch_rows:
                            write_now = True
                            break
                    elif isinstance(item, _Stop):
                        stopping = write_now = True
                        break
                    else:
                        write_now = True
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                if batch and time.monotonic() >= batch_deadline_s:
                    write_now = True
            if write_now and batch:
                self._write_with_retry(batch)
                batch = []
            if write_now:
                self._notify()
        # Rows submitted between close() and _STOP cannot exist (submit refuses them), but
        # flush markers may remain; nothing else to do.
        self._notify()

    def _notify(self) -> None:
        with self._done:
            self._done.notify_all()

    def _write_with_retry(self, batch: list[SampleRow]) -> None:
        backoff_s = self._retry_initial_s
        first_failure_s: float | None = None
        while True:
            try:
                written, rejected = self._write(batch)
            except Exception as exc:
                # Anything, not only database errors: if this thread died, every later row
                # would be silently lost and flush would wait forever.
                now_s = time.monotonic()
                first_failure_s = now_s if first_failure_s is None else first_failure_s
                with self._lock:
                    self._retries += 1
                    self._last_error = f"{type(exc).__name__}: {exc}".splitlines()[0]
                if not isinstance(exc, sa.exc.SQLAlchemyError):
                    logger.exception("unexpected error writing samples")
                spill = self._spool is not None and (
                    self._in_outage or now_s - first_failure_s >= self._spill_after_s
                )
                if spill or self._abandon.is_set():
                    self._give_up(batch)
                    return
                logger.warning(
                    "sample batch of %d row(s) failed (%s); retrying in %.2f s",
                    len(batch),
                    self._last_error,
                    backoff_s,
                )
                if self._abandon.wait(backoff_s):
                    self._give_up(batch)
                    return
                backoff_s = min(backoff_s * 2.0, self._retry_max_s)
                continue
            self._in_outage = False
            with self._lock:
                self._written += written
                self._rejected += rejected
                self._durable += written + rejected
                self._batches += 1
            return

    def _give_up(self, batch: list[SampleRow]) -> None:
        if self._spool is not None:
            try:
                self._spool.spill(batch)
            except Exception:
                logger.exception("sample spool failed; %d sample(s) lost", len(batch))
            else:
                self._in_outage = True
                with self._lock:
                    self._spilled += len(batch)
                    self._durable += len(batch)
                return
        logger.error("giving up on %d sample(s) that could not be written", len(batch))

    def _write(self, batch: Sequence[SampleRow]) -> tuple[int, int]:
        """Inserts a batch in one transaction; returns (rows written, rows rejected)."""
        params = [_params(row) for row in batch]
        try:
            with self._engine.begin() as connection:
                connection.exec_driver_sql(self._insert_sql, params)
            return len(batch), 0
        except _ROW_ERRORS:
            if len(batch) == 1:
                raise
        # Some row is bad: write one by one so that one bad row costs only itself.
        written = rejected = 0
        for row, param in zip(batch, params, strict=True):
            try:
                with self._engine.begin() as connection:
                    connection.exec_driver_sql(self._insert_sql, [param])
            except _ROW_ERRORS as exc:
                rejected += 1
                logger.error(
                    "sample run_id=%d tick=%d rejected: %s",
                    row.run_id,
                    row.tick,
                    str(exc).splitlines()[0],
                )
            else:
                written += 1
        return written, rejected


_row_values = operator.attrgetter(*SAMPLE_COLUMNS)


def _params(row: SampleRow) -> tuple[Any, ...]:
    # attrgetter builds the tuple in C; dataclasses.astuple would deep-copy every field.
    values: tuple[Any, ...] = _row_values(row)
    return values


def _insert_sql(dialect: sa.Dialect) -> str:
    """The driver-level INSERT ... ON CONFLICT DO NOTHING for SQLite or PostgreSQL.

    Driver-level SQL with positional tuples skips SQLAlchemy's per-row parameter processing,
    which is most of the cost of a Core executemany here: about 110,000 rows/s on SQLite and
    43,000 rows/s on PostgreSQL against 33,000 and 26,000 through Core on a 2-core machine. A COPY
    into a staging table measured no faster on PostgreSQL, so it is not used. The values need no
    processing: bools, ints, floats and bytes are adapted by both drivers as they are.

    Raises:
        ValueError: For a dialect other than SQLite or PostgreSQL.
    """
    if dialect.name not in ("sqlite", "postgresql"):
        raise ValueError(f"no ON CONFLICT DO NOTHING insert for {dialect.name}")
    quote = dialect.identifier_preparer.quote
    placeholder = "?" if dialect.paramstyle == "qmark" else "%s"
    table = quote(Sample.__tablename__)
    columns = ", ".join(quote(name) for name in SAMPLE_COLUMNS)
    values = ", ".join([placeholder] * len(SAMPLE_COLUMNS))
    return (
        f"INSERT INTO {table} ({columns}) VALUES ({values}) "
        f"ON CONFLICT ({quote('run_id')}, {quote('tick')}) DO NOTHING"
    )
