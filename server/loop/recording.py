"""Recording a run: station ticks become samples, trials and events in the database.

The same ``RunRecorder`` serves the real-time loop and the as-fast-as-possible simulated runs, so
a piloted run is stored exactly as a real one. The control loop never waits on I/O: samples go
through the ``SampleWriter``'s bounded queue and every other write through the ``DbWorker``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from riso_control import input_mapping as im
from riso_control.station import StationTick
from riso_control.trials import TrialState
from server.db import models
from server.db.sample_writer import SampleRow, SampleWriter
from studies.metrics import MetricsAccumulator, run_metrics

log = logging.getLogger(__name__)

DbJob = Callable[[Session], None]

_BUTTON_NAMES = {
    im.BUTTON_A: "A",
    im.BUTTON_B: "B",
    im.BUTTON_LB: "LB",
    im.BUTTON_RB: "RB",
    im.BUTTON_START: "Start",
}


class DbWorker:
    """Runs small database jobs (trials, events, run updates) in order on one thread."""

    def __init__(self, sessions: sessionmaker[Session], *, max_jobs: int = 10_000) -> None:
        self._sessions = sessions
        self._queue: queue.Queue[DbJob | None] = queue.Queue(max_jobs)
        self._idle = threading.Condition()
        self._pending = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="db-worker", daemon=True)
        self._thread.start()

    def submit(self, job: DbJob) -> None:
        with self._idle:
            self._pending += 1
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            with self._idle:
                self._pending -= 1
            log.error("database job queue full: a trial or event write was dropped")

    def flush(self, timeout_s: float = 10.0) -> bool:
        with self._idle:
            return self._idle.wait_for(lambda: self._pending == 0, timeout=timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Waits at most ``timeout_s`` for the queued jobs, then stops the thread.

        A job still failing then (the database away, the disk full) is given up with the ones
        behind it, and said in the log: waiting longer would not store them either.
        """
        deadline_s = time.monotonic() + timeout_s
        if not self.flush(timeout_s):
            with self._idle:
                pending = self._pending
            log.error(
                "%d trial/event write(s) could not be stored before the stop; they are lost",
                pending,
            )
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=max(0.0, deadline_s - time.monotonic()))
        self._thread.join(max(0.0, deadline_s - time.monotonic()))

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            delay_s = 0.1
            while True:
                try:
                    with self._sessions.begin() as session:
                        job(session)
                    break
                except sa.exc.OperationalError:
                    # The database is away: a trial or event must not be lost, so keep trying
                    # (with backoff) until it is back. Later jobs wait behind this one, in order.
                    log.warning("database unavailable for a trial/event write; retrying")
                    time.sleep(delay_s)
                    delay_s = min(2.0, delay_s * 2)
                except Exception:
                    self.errors += 1
                    log.exception("database job failed")
                    break
            with self._idle:
                self._pending -= 1
                self._idle.notify_all()


@dataclass
class _OpenTrial:
    trial: TrialState
    metrics: MetricsAccumulator
    #: When the trial started on the run's clock [s].
    started_run_t_s: float


class RunRecorder:
    """Everything one run writes. Fed one ``StationTick`` per control period."""

    def __init__(
        self,
        run_id: int,
        writer: SampleWriter,
        db: DbWorker,
        *,
        t0_s: float,
        first_trial_index: int = 0,
        resume_t_s: float = 0.0,
    ) -> None:
        """
        Args:
            run_id: The run.
            writer: Where samples go.
            db: Where trials and events go.
            t0_s: The station's clock [s] at which the run's clock reads 0.
            first_trial_index: Index of the first trial recorded (a resumed run carries on).
            resume_t_s: The run's clock [s] at the first recorded tick (0, or where a resumed
                run carries on).
        """
        self.run_id = run_id
        self.writer = writer
        self.db = db
        self.t0_s = t0_s
        self.tick_index = 0
        self._open: dict[int, _OpenTrial] = {}
        self._previous_buttons: tuple[float, ...] = (0.0,) * im.N_BUTTONS
        self.trial_offset = first_trial_index
        self.samples_submitted = 0
        self.resume_t_s = resume_t_s
        #: The loop clock [s] at which the run's clock reads 0, set by the control loop at the
        #: first recorded tick; ``None`` for a simulated run (its clock is the simulator's).
        self.loop_t0_s: float | None = None
        # Run clock minus station clock (both since t0) at the latest tick: the time the loop
        # lost to late ticks, which the station's fixed-step clock does not see.
        self._lag_s = 0.0

    def t_s(self, tick: StationTick) -> float:
        return self.run_t(tick.record.t_s)

    def run_t(self, station_t_s: float) -> float:
        """A station-clock time as the run's clock [s] (seconds since the run started)."""
        return station_t_s - self.t0_s + self._lag_s

    def record(
        self,
        tick: StationTick,
        loop_dt_s: float,
        *,
        t_s: float | None = None,
        started_unix_s: float | None = None,
    ) -> None:
        """Stores one tick.

        Args:
            tick: The station's tick.
            loop_dt_s: The measured period that ended at this tick's start [s].
            t_s: The tick's start on the run's clock [s]; ``None`` takes the station's clock
                (simulated runs).
            started_unix_s: Unix time of the tick's start, for ticks on the wall clock.
        """
        r = tick.record
        if t_s is None:
            t_s = r.t_s - self.t0_s + self._lag_s
        else:
            self._lag_s = t_s - (r.t_s - self.t0_s)
        current = tick.trials.started or (
            next(iter(self._open.values())).trial if self._open else None
        )
        trial_index = current.index + self.trial_offset if current is not None else None
        row = SampleRow.from_tick(
            r,
            run_id=self.run_id,
            tick=self.tick_index,
            t_s=t_s,
            loop_dt_s=loop_dt_s,
            trial_index=trial_index,
            snapshot=tick.snapshot,
            started_unix_s=started_unix_s,
        )
        if self.writer.submit(row):
            self.samples_submitted += 1
        self.tick_index += 1
        for open_trial in self._open.values():
            open_trial.metrics.add(t_s, r.ee_m, r.input_active, r.over_table)
        self._record_buttons(tick, t_s)
        for ev in tick.events:
            data = {"object": ev.object, "grasp": ev.grasp, "items": ev.items, "where": ev.where}
            self.event(t_s, ev.kind, data)
        if tick.trials.started is not None:
            self._trial_started(tick.trials.started, t_s)
            self._open[tick.trials.started.index].metrics.add(
                t_s, r.ee_m, r.input_active, r.over_table
            )
        if tick.trials.ended is not None:
            self.trial_ended(tick.trials.ended)

    def _record_buttons(self, tick: StationTick, t_s: float) -> None:
        buttons = tick.snapshot.buttons
        for index, name in _BUTTON_NAMES.items():
            if buttons[index] >= 0.5 > self._previous_buttons[index]:
                self.event(t_s, "button", {"button": name})
        self._previous_buttons = buttons

    def event(self, t_s: float | None, kind: str, data: dict[str, Any]) -> None:
        run_id = self.run_id

        def job(session: Session) -> None:
            session.add(models.Event(run_id=run_id, t_s=t_s, kind=kind, data=data))

        self.db.submit(job)

    def _trial_started(self, trial: TrialState, t_s: float) -> None:
        started = self.run_t(trial.started_t_s)
        self._open[trial.index] = _OpenTrial(trial, MetricsAccumulator(), started)
        run_id, index = self.run_id, trial.index + self.trial_offset

        def job(session: Session) -> None:
            session.add(
                models.Trial(run_id=run_id, index=index, object="", grasp="", started_t_s=started)
            )
            session.add(models.Event(run_id=run_id, t_s=t_s, kind="trial_start", data={}))

        self.db.submit(job)

    def trial_ended(self, trial: TrialState) -> None:
        open_trial = self._open.pop(trial.index, None)
        if open_trial is None:
            # Ended in the tick it started (a give-up with no motion): open it first.
            self._trial_started(trial, self.run_t(trial.started_t_s))
            open_trial = self._open.pop(trial.index)
        totals = open_trial.metrics.totals()
        run_id, index = self.run_id, trial.index + self.trial_offset
        # On the run's clock, so that a trial spanning late ticks lasts as long as it really did.
        ended = self.run_t(trial.ended_t_s if trial.ended_t_s is not None else trial.started_t_s)
        values = {
            "object": trial.object or "",
            "grasp": trial.grasp or "",
            "inferred_grasp": trial.inferred[1] if trial.inferred else None,
            "ended_t_s": ended,
            "auto_success": bool(trial.success),
            "auto_failure_reason": trial.failure_reason,
            "duration_s": max(0.0, ended - open_trial.started_run_t_s),
            "distance_m": totals.distance_m,
            "input_time_s": totals.input_time_s,
            "items_delivered": trial.items_delivered,
        }

        def job(session: Session) -> None:
            session.execute(
                sa.update(models.Trial)
                .where(models.Trial.run_id == run_id, models.Trial.index == index)
                .values(**values)
            )
            session.execute(
                sa.update(models.Run)
                .where(models.Run.id == run_id)
                .values(next_object_index=index + 1)
            )
            session.add(
                models.Event(
                    run_id=run_id,
                    t_s=values["ended_t_s"],
                    kind="trial_end",
                    data={
                        "object": values["object"],
                        "success": values["auto_success"],
                        "reason": values["auto_failure_reason"],
                    },
                )
            )

        self.db.submit(job)

    def close_open_trials(self, reason: str, t_s: float) -> None:
        """Ends every open trial as a failure for ``reason`` at ``t_s`` (the run's clock)."""
        for open_trial in list(self._open.values()):
            trial = open_trial.trial
            trial.ended_t_s = t_s + self.t0_s - self._lag_s
            trial.success = False
            trial.failure_reason = reason
            self.trial_ended(trial)


def run_metrics_from_samples(session: Session, run_id: int, n_objects: int) -> dict[str, float]:
    """Recompute a run's metrics from its stored samples and trials (the raw data)."""
    rows = session.execute(
        sa.select(
            models.Sample.t_s,
            models.Sample.ee_x_m,
            models.Sample.ee_y_m,
            models.Sample.ee_z_m,
            models.Sample.input_active,
            models.Sample.over_table,
        )
        .where(models.Sample.run_id == run_id)
        .order_by(models.Sample.tick)
    ).all()
    trials = session.scalars(sa.select(models.Trial).where(models.Trial.run_id == run_id)).all()
    delivered = {t.object for t in trials if t.success}
    if len(rows) < 2:
        return {
            "success": len(delivered) / max(n_objects, 1),
            "grasp_time_s": 0.0,
            "grasp_distance_m": 0.0,
            "input_time_s": 0.0,
        }
    arr = np.array([tuple(r) for r in rows], dtype=np.float64)
    m = run_metrics(
        t_s=arr[:, 0],
        ee_m=arr[:, 1:4],
        input_active=arr[:, 4].astype(bool),
        over_table=arr[:, 5].astype(bool),
        n_objects=n_objects,
        n_success=min(len(delivered), n_objects),
    )
    return {
        "success": m.success,
        "grasp_time_s": m.grasp_time_s,
        "grasp_distance_m": m.grasp_distance_m,
        "input_time_s": m.input_time_s,
    }
