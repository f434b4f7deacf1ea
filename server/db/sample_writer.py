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
import math
import operator
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import sqlalchemy as sa

from riso_control import kinematics
from riso_control.controller import GRASP_NAMES, Mode, TickRecord
from riso_control.input_mapping import GamepadSnapshot
from server.db.lost_ticks import LostRanges, LostTicksFile
from server.db.models import Sample
from server.db.packing import pack_f32, unpack_f32

logger = logging.getLogger(__name__)

# How often a run of drops is reported, so that a stalled database does not flood the log at the
# loop rate.
DROP_LOG_INTERVAL_S = 5.0


@dataclass(frozen=True, slots=True)
class SampleRow:
    """One control tick as stored in the ``samples`` table (one field per column).

    A row is a :class:`~riso_control.controller.TickRecord` (built with :meth:`from_tick`, read
    back with :meth:`to_record`) plus what the run adds around the tick: the run, the tick
    number, the run's clock, the loop's timing, the trial and the raw gamepad snapshot. A field
    named as a ``TickRecord`` field holds that field, copied by name: scalars as they are,
    vectors as ``bytes`` of little-endian float32 (:func:`server.db.packing.pack_f32`). Bytes are
    immutable, so the control loop can keep reusing its arrays after :meth:`SampleWriter.submit`
    without the writer thread seeing them change, and the writer does no conversion work.

    Storing a new ``TickRecord`` field takes a same-named field here, its column in
    ``server.db.models.Sample`` and a migration; :meth:`from_tick` and :meth:`to_record` copy it
    by name. Base frame, SI units, psi, as in the record.
    """

    #: The run.
    run_id: int
    #: Tick number since the run started, from 0; unique per run.
    tick: int
    #: Seconds since the run started (the run's clock, not the station's ``TickRecord.t_s``).
    t_s: float
    #: The record's ``ee_m``: the end effector (TCP) position, base frame [m].
    ee_x_m: float
    ee_y_m: float
    ee_z_m: float
    #: Commanded grip force [N].
    force_n: float
    #: Measured pad pressure [psi].
    pressure_psi: float
    #: Finger opening [m].
    gripper_width_m: float
    #: Blending weight of the operator's action, in [0, 1].
    alpha: float
    #: Whether the operator's input was non-zero this tick.
    input_active: bool
    #: Whether the end effector was above the table.
    over_table: bool
    #: Measured duration since the previous tick [s].
    loop_dt_s: float
    #: Index of the current trial (object), if any.
    trial_index: int | None
    #: Joint angles, shape (7,) [rad], packed.
    q_rad: bytes
    #: Operator action a_H, shape (3,), base frame [m/s], packed.
    a_h: bytes
    #: Assistance action a_R, shape (3,), base frame [m/s], packed.
    a_r: bytes
    #: Blended action after the safety envelope, shape (3,), base frame [m/s], packed.
    a: bytes
    #: Belief over (object, grasp), shape (belief_n, belief_g), row-major, packed.
    belief: bytes
    belief_n: int
    belief_g: int
    #: Gamepad axes, shape (4,), packed.
    axes: bytes
    #: Gamepad buttons, shape (17,), packed.
    buttons: bytes
    #: Unix time at which the tick started [s]; ``None`` for simulated runs, which run on the
    #: simulator's clock, not the wall's.
    started_unix_s: float | None = None
    #: The operator's commanded pad pressure [psi] (``pressure_psi`` is the measured one);
    #: ``None`` only in rows from before it was stored (a spool file written by an older
    #: version), which therefore keep working.
    pressure_setpoint_psi: float | None = None

    @classmethod
    def from_tick(
        cls,
        record: TickRecord,
        *,
        run_id: int,
        tick: int,
        t_s: float,
        loop_dt_s: float,
        trial_index: int | None,
        snapshot: GamepadSnapshot,
        started_unix_s: float | None = None,
    ) -> SampleRow:
        """The row of one tick: the record's fields, packed, and the run's context (a few µs).

        Args:
            record: The controller's record of the tick.
            run_id: The run.
            tick: Tick number since the run started.
            t_s: The tick on the run's clock [s].
            loop_dt_s: Measured tick period [s].
            trial_index: Current trial, if any.
            snapshot: The gamepad input the tick applied (axes and buttons are stored).
            started_unix_s: Unix time of the tick's start, for ticks on the wall clock.

        Returns:
            The row.

        Raises:
            ValueError: If the record's ``ee_m`` does not have 3 elements or its belief is not
                2-D.
        """
        ee = np.asarray(record.ee_m, dtype=np.float64).reshape(-1)
        if ee.shape != (3,):
            raise ValueError(f"ee_m must have 3 elements, got shape {np.shape(record.ee_m)}")
        belief = np.asarray(record.belief, dtype=np.float32)
        if belief.ndim != 2:
            raise ValueError(f"belief must be (N, G), got shape {belief.shape}")
        same_named = {name: store(getattr(record, name)) for name, store in _FROM_RECORD}
        return cls(
            run_id=run_id,
            tick=tick,
            t_s=float(t_s),
            ee_x_m=float(ee[0]),
            ee_y_m=float(ee[1]),
            ee_z_m=float(ee[2]),
            loop_dt_s=float(loop_dt_s),
            trial_index=trial_index,
            belief=pack_f32(belief),
            belief_n=int(belief.shape[0]),
            belief_g=int(belief.shape[1]),
            axes=pack_f32(snapshot.axes),
            buttons=pack_f32(snapshot.buttons),
            started_unix_s=started_unix_s,
            **same_named,
        )

    def to_record(
        self,
        *,
        objects: tuple[str, ...],
        grasps: tuple[str, ...] = GRASP_NAMES,
        mode: Mode = "human",
        pads: kinematics.PadGeometry = kinematics.PadGeometry(),
    ) -> TickRecord:
        """The tick this row stored, rebuilt as a ``TickRecord`` (what a replay draws).

        ``t_s`` is the run's clock; the grasp frames' positions are recomputed from the joint
        angles and the finger opening; vectors come back as float64 of their float32 values.
        Fields a row does not store keep :meth:`TickRecord.empty`'s values (``dq_radps``,
        ``flags``, ``assist_phase``, ``contact_force_n``, ``estop``), and a row from before the
        pressure setpoint was stored gives it as NaN (unknown).

        Args:
            objects: The belief's row labels (the objects on the table at that tick).
            grasps: The belief's column labels.
            mode: The run's condition.
            pads: Where the pads sit on the hand.

        Raises:
            ValueError: If ``objects`` or ``grasps`` do not match the stored belief's shape.
        """
        if (len(objects), len(grasps)) != (self.belief_n, self.belief_g):
            raise ValueError(
                f"belief is {self.belief_n}x{self.belief_g}, labels are "
                f"{len(objects)}x{len(grasps)}"
            )
        same_named = {name: load(getattr(self, name)) for name, load in _TO_RECORD}
        base = TickRecord.empty(
            q_rad=same_named["q_rad"], gripper_width_m=self.gripper_width_m, grasps=grasps,
            pads=pads,
        )  # fmt: skip
        return replace(
            base,
            t_s=self.t_s,
            ee_m=np.array([self.ee_x_m, self.ee_y_m, self.ee_z_m]),
            belief=unpack_f32(self.belief, (self.belief_n, self.belief_g)).astype(np.float64),
            objects=objects,
            mode=mode,
            **same_named,
        )


def _unpack_vector(data: bytes) -> npt.NDArray[np.float64]:
    return unpack_f32(data).astype(np.float64)


def _float_or_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


# How a same-named field goes from a record into a row and back, by the row field's type.
_STORE: dict[str, Callable[[Any], Any]] = {
    "bytes": pack_f32, "float": float, "bool": bool, "int": int, "float | None": float,
}  # fmt: skip
_LOAD: dict[str, Callable[[Any], Any]] = {
    "bytes": _unpack_vector, "float": float, "bool": bool, "int": int,
    "float | None": _float_or_nan,
}  # fmt: skip
# Same-named fields but t_s (the row keeps the run's clock) and belief (stored with its shape).
# A field type missing from the tables above fails here, at import, not at the first tick.
_RECORD_FIELDS = frozenset(f.name for f in fields(TickRecord))
_SAME_NAMED = tuple(
    f for f in fields(SampleRow) if f.name in _RECORD_FIELDS and f.name not in ("t_s", "belief")
)
_FROM_RECORD = tuple((f.name, _STORE[str(f.type)]) for f in _SAME_NAMED)
_TO_RECORD = tuple((f.name, _LOAD[str(f.type)]) for f in _SAME_NAMED)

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
        lost_file: Where the lost ranges are kept as well, so that a crash does not take them
            (``server.db.lost_ticks``); rewritten by a thread of its own whenever they change,
            since the writer's thread may be the one stuck.
        lost: Ranges a previous server lost and has not put on record yet (the file's content
            at start-up): reported by :meth:`lost_ranges` as if lost here.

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
        lost_file: LostTicksFile | None = None,
        lost: LostRanges | None = None,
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
        self._lost_count = 0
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
        # Ticks that could be kept nowhere (dropped at submit, or lost when the spool failed
        # too), per run, as merged inclusive ranges [first, last]: the run is then incomplete.
        self._lost: dict[int, list[list[int]]] = {
            run_id: [[first, last] for first, last in ranges]
            for run_id, ranges in (lost or {}).items()
        }
        self._lost_file = lost_file
        self._lost_changed = threading.Event()
        self._lost_saved = threading.Event()
        self._lost_saved.set()
        self._keeper_stop = False
        self._spool_failed = False
        self._failing = False
        #: What the operator must be told about storage right now (read by the loop each tick
        #: without a lock: the writer thread swaps in a new tuple).
        self.alerts: tuple[str, ...] = ()
        self._closing = False
        self._abandon = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sample-writer", daemon=True)
        self._thread.start()
        self._lost_keeper: threading.Thread | None = None
        if lost_file is not None:
            self._lost_keeper = threading.Thread(
                target=self._keep_lost_file, name="lost-ticks", daemon=True
            )
            self._lost_keeper.start()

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
            self._note_lost(row.run_id, row.tick, row.tick)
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
        if self._lost_keeper is not None:
            # The last ranges on disk before the process ends (a stop while the database is
            # down cannot put them on record; the next start will).
            self._lost_saved.wait(max(0.1, deadline_s - time.monotonic()))
            with self._lock:
                self._keeper_stop = True
                self._lost_changed.set()
            self._lost_keeper.join(1.0)
        with self._lock:
            return self._durable >= self._submitted and self._lost_count == 0

    def _note_lost(self, run_id: int, first: int, last: int) -> None:
        """Adds ticks to the run's lost ranges (the lock is held)."""
        ranges = self._lost.setdefault(run_id, [])
        if ranges and ranges[-1][1] + 1 >= first and ranges[-1][0] <= first:
            ranges[-1][1] = max(ranges[-1][1], last)
        else:
            ranges.append([first, last])
            ranges.sort()
        self._lost_saved.clear()
        self._lost_changed.set()

    def forget_lost(self, run_ids: Sequence[int]) -> None:
        """Drops runs' ranges that are now on record in the database (a previous server's,
        recorded at start-up), so that the file stops carrying them."""
        with self._lock:
            for run_id in run_ids:
                self._lost.pop(run_id, None)
            self._lost_saved.clear()
            self._lost_changed.set()

    def _keep_lost_file(self) -> None:
        """The lost-ticks thread: rewrites the file after each change, retrying each second
        while it cannot (the disk it is on may be full too)."""
        assert self._lost_file is not None
        failing = False
        while True:
            self._lost_changed.wait()
            with self._lock:
                self._lost_changed.clear()
                stop = self._keeper_stop
                if self._lost_saved.is_set():
                    if stop:
                        return
                    continue
                snapshot = {run_id: [(a, b) for a, b in r] for run_id, r in self._lost.items()}
            try:
                self._lost_file.save(snapshot)
            except OSError as exc:
                if not failing:
                    logger.error(
                        "the lost-ticks file %s cannot be written (%s): a crash now would take "
                        "the account of the lost samples with it",
                        self._lost_file.path,
                        exc,
                    )
                failing = True
                if stop:
                    return
                self._lost_changed.set()
                time.sleep(1.0)
                continue
            if failing:
                logger.warning("the lost-ticks file %s is written again", self._lost_file.path)
            failing = False
            with self._lock:
                if not self._lost_changed.is_set():
                    self._lost_saved.set()

    def lost_ranges(self, run_id: int) -> list[tuple[int, int]]:
        """The run's ticks that could be kept nowhere, as sorted inclusive (first, last) ranges."""
        with self._lock:
            return [(a, b) for a, b in self._lost.get(run_id, [])]

    @property
    def keeping_samples(self) -> bool:
        """``False`` while samples can be kept nowhere: neither the database nor the spool
        takes them (the control loop then holds the arm, so no unrecorded motion happens)."""
        return not self._spool_failed

    def _set_alerts(self) -> None:
        alerts: list[str] = []
        if self._spool_failed:
            alerts.append(
                "SAMPLES LOST: neither the database nor the spool can store them "
                f"({self._last_error}); the arm is held until storage is back"
            )
        elif self._in_outage:
            alerts.append(
                f"database cannot take samples ({self._last_error}); they are kept in the spool"
            )
        elif self._failing:
            alerts.append(f"database write failing ({self._last_error}); retrying")
        if self._dropped:
            alerts.append(f"{self._dropped} sample(s) dropped: the write queue was full")
        self.alerts = tuple(alerts)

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
                if not self._failing:
                    # Said at the first failure, not after the spill delay: the operator and
                    # the dashboard see a storage fault within one batch interval.
                    self._failing = True
                    self._set_alerts()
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
            if self._in_outage or self._spool_failed:
                logger.warning("database takes samples again")
            self._in_outage = False
            self._spool_failed = False
            self._failing = False
            self._set_alerts()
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
            except Exception as exc:
                if not self._spool_failed:
                    logger.error("sample spool failed too (%s): samples are being lost", exc)
                self._spool_failed = True
            else:
                self._in_outage = True
                self._spool_failed = False
                self._set_alerts()
                with self._lock:
                    self._spilled += len(batch)
                    self._durable += len(batch)
                return
        else:
            self._spool_failed = True
        logger.error("giving up on %d sample(s) that could not be written", len(batch))
        with self._lock:
            # The writer is finished with them: flush() must not wait for rows that are gone.
            self._lost_count += len(batch)
            self._durable += len(batch)
            for row in batch:
                self._note_lost(row.run_id, row.tick, row.tick)
        self._set_alerts()

    def write_now(self, batch: Sequence[SampleRow]) -> tuple[int, int]:
        """Inserts a batch at once, on the caller's thread, bypassing the queue: the spool's
        replay, whose rows are already durable in their file and must stay there until the
        database has them (``server.db.spool``). Never spills and never counts rows as lost.

        Returns:
            (rows written, rows rejected by the database).

        Raises:
            Exception: whatever the database raised; nothing of the batch is then written.
        """
        written, rejected = self._write(batch)
        with self._lock:
            self._written += written
            self._rejected += rejected
        return written, rejected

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
