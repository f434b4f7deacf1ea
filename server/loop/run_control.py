"""Run lifecycle: start a run on the control loop, finish it, or pilot it with a simulated operator.

The simulated path builds the same ``Station`` the loop would, drives it with the same loop as
``riso simulate-study`` (``studies.runner.simulate_run``) and records through the same
``RunRecorder``, stepping on the simulator's clock as fast as the machine allows.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.orm import Session

from riso_control.controller import Controller
from riso_control.drivers.base import DeviceError
from riso_control.station import Station, StationTick
from server.context import ServerContext, layout_from_json
from server.db import crud, models
from server.db.models import utcnow
from server.loop.recording import RunRecorder, run_metrics_from_samples
from server.station_lock import hold_if_unserved
from studies import runner as studies_runner
from studies.runner import participant_skill

log = logging.getLogger(__name__)


def own_station(ctx: ServerContext, run: models.Run, action: str) -> None:
    """Only the run's station drives it: another station's loop is not this server's.

    A run with no station (made before stations existed, or straight through the data layer)
    is adopted by the first station that acts on it.
    """
    if run.station == "":
        run.station = ctx.station
    if run.station != ctx.station:
        raise crud.Conflict(
            f"run {run.id} belongs to station {run.station!r}; {action} on that station's "
            f"server (this is {ctx.station!r})"
        )


_BUSY = {
    "start": "being started",
    "finish": "being finished",
    "abort": "being aborted",
    "restart": "being restarted",
    "simulate": "being simulated; it ends by itself when the simulated participant is done "
    "(usually within 30 s)",
}


@contextmanager
def _claimed(
    ctx: ServerContext,
    session: Session,
    run: models.Run,
    action: str,
    *,
    writes_roster: bool = False,
) -> Iterator[None]:
    """Hold the run for one lifecycle request (``ServerContext.claims``), or refuse (409).

    The run is read again after the claim, in a transaction begun after it (the request has
    written nothing yet, so rolling back loses nothing): of two requests on one run, the
    second sees what the first did, or is refused while the first is still at it.

    Args:
        writes_roster: the request adds a run to the participant (a restart): its transaction
            begins as a writer (``crud.begin_write``), like every request that creates a run.
    """
    holder = ctx.claims.begin(run.id, action)
    if holder is not None:
        raise crud.Conflict(f"run {run.id} is {_BUSY[holder]}")
    try:
        session.rollback()
        if writes_roster:
            crud.begin_write(session)
        session.refresh(run)
        yield
    finally:
        ctx.claims.end(run.id)


def start_run(ctx: ServerContext, session: Session, run: models.Run) -> None:
    """Load the run into the control loop and start recording it."""
    with _claimed(ctx, session, run, "start"):
        _start(ctx, session, run)


def _start(ctx: ServerContext, session: Session, run: models.Run) -> None:
    own_station(ctx, run, "start it")
    if run.status not in ("ready", "interrupted"):
        raise crud.Conflict(f"run {run.id} is {run.status}; only a ready run can start")
    if run.status == "interrupted" and run.simulated:
        # Start-up aborts a simulation cut off by a crash; a run marked otherwise before that
        # rule would carry on a simulated run live.
        raise crud.Conflict(f"run {run.id} was a simulation cut off; restart it for a fresh run")
    if run.status == "interrupted":
        replaced_by = crud.restarted_as(session, run.id)
        if replaced_by is not None:
            raise crud.Conflict(f"run {run.id} was restarted as run {replaced_by}; start that one")
    active = ctx.loop.active_run_id
    if active is not None and ctx.loop.active_status == "running" and active != run.id:
        raise crud.Conflict(f"run {active} is running on the robot; finish it first")
    study = run.participant.study
    protocol = ctx.protocol(study.protocol)
    config = protocol.controller_config(run.condition)
    if ctx.settings.backend == "hardware" and ctx.settings.rig is not None:
        from riso_control.drivers.rig import load_rig

        # The rig's speed limits bound the controller (they can only slow it down).
        robot = load_rig(ctx.settings.rig).robot
        if robot is not None:
            config = config.within_limits(robot.max_speed_mps, robot.max_rotation_radps)
    try:
        backend = ctx.make_backend(protocol, layout_from_json(run.layout))
    except (DeviceError, ValueError) as exc:
        # A rig that does not answer (or a wrong rig.toml) is the experimenter's to fix: say
        # which device and why, rather than failing the request with a 500.
        raise crud.Conflict(f"cannot start run {run.id}: {exc}") from exc
    first_trial = int(
        session.scalar(
            sa.select(sa.func.coalesce(sa.func.max(models.Trial.index) + 1, 0)).where(
                models.Trial.run_id == run.id
            )
        )
        or 0
    )
    run_id = run.id
    next_tick, last_t_s, last_unix_s = session.execute(
        sa.select(
            sa.func.coalesce(sa.func.max(models.Sample.tick) + 1, 0),
            sa.func.max(models.Sample.t_s),
            sa.func.max(models.Sample.started_unix_s),
        ).where(models.Sample.run_id == run_id)
    ).one()
    # Ticks on record as lost (a storage fault before the stop) are numbered too: the resumed
    # run goes on after them, so that the hole shows where it is.
    last_lost = session.scalar(
        sa.select(sa.func.max(models.RunGap.last_tick)).where(
            models.RunGap.run_id == run_id, models.RunGap.kind == "lost"
        )
    )
    first_tick = max(int(next_tick or 0), 0 if last_lost is None else int(last_lost) + 1)
    if run.status == "interrupted" and first_tick > 0:
        # The downtime between the last stored tick and now is no time on task (t_s carries on
        # one period later), but it is on record as such: the export and the run show the gap.
        session.add(
            models.RunGap(
                run_id=run_id,
                kind="restart",
                first_tick=first_tick,
                last_tick=None,
                started_unix_s=None if last_unix_s is None else float(last_unix_s),
                ended_unix_s=time.time(),
                reason="interrupted run resumed",
            )
        )
    # A resumed run's clock carries on one period after its last stored sample: the metrics need
    # t_s non-decreasing in tick order, and the downtime of a crash is no time on task.
    resume_t_s = 0.0 if last_t_s is None else float(last_t_s) + ctx.loop.period_s

    # Resuming an interrupted run: the objects already attempted are off the table.
    attempted = [
        name
        for name in session.scalars(
            sa.select(models.Trial.object).where(
                models.Trial.run_id == run.id, models.Trial.ended_t_s.is_not(None)
            )
        )
        if name
    ]

    # Build the station here, not on the loop thread: it takes a few ms the loop cannot spare.
    for name in attempted:
        backend.clear_object(name)
    station = Station(backend, Controller(config), trial_timeout_s=protocol.trial_timeout_s)

    def load() -> None:
        ctx.loop.load(run_id, station)

        def factory(t0_s: float) -> RunRecorder:
            rec = RunRecorder(
                run_id,
                ctx.writer,
                ctx.db,
                t0_s=t0_s - resume_t_s,
                first_trial_index=first_trial,
                resume_t_s=resume_t_s,
            )
            rec.tick_index = first_tick
            return rec

        ctx.loop.begin_recording(factory)

    # End the read transaction before the loop starts recording: on SQLite a transaction that
    # read before the sample writer committed cannot write afterwards ("database is locked").
    session.commit()
    ctx.loop.call(load)
    run.status = "running"
    crud.record_run_provenance(run, protocol, controller=config)
    if run.started_at is None:
        run.started_at = utcnow()
    session.add(models.Event(run_id=run.id, kind="run_start", data={"condition": run.condition}))
    session.commit()


def _finalise(
    ctx: ServerContext,
    session: Session,
    run: models.Run,
    *,
    status: str,
    flush_timeout_s: float = 30.0,
) -> None:
    # Release this request's transaction before waiting on the writer threads: on SQLite a
    # writing request holds the database's write lock, and they need it to finish.
    session.commit()
    # Everything the run wrote must be durable before its metrics are computed from it.
    ctx.writer.flush(flush_timeout_s)
    ctx.db.flush(flush_timeout_s)
    if ctx.replayer is not None and not ctx.stopping.is_set():
        # Samples spooled during a database outage are in no table until replayed, and the
        # replayer only looks every few seconds: a run finished just after the database came
        # back would get its metrics from part of its samples.
        ctx.replayer.replay_once()
    # The transaction ended above, so the next read begins a new one that sees every sample
    # just flushed (a SQLite transaction keeps the snapshot of its first read).
    session.expire_all()
    metrics = run_metrics_from_samples(session, run.id, run.n_objects)
    run = crud.get_run(session, run_id=run.id)
    _store_loop_timing(ctx, session, run)
    _store_missing_ticks(ctx, session, run)
    run.status = status
    run.finished_at = utcnow()
    run.success = metrics["success"]
    run.grasp_time_s = metrics["grasp_time_s"]
    run.grasp_distance_m = metrics["grasp_distance_m"]
    run.input_time_s = metrics["input_time_s"]
    session.add(models.Event(run_id=run.id, kind="run_end", data={"status": status}))
    session.commit()


def _store_loop_timing(ctx: ServerContext, session: Session, run: models.Run) -> None:
    """The run's overruns (ticks a whole period late) and longest period, from its samples."""
    if run.simulated:
        return
    period_s = 1.0 / ctx.protocol(run.participant.study.protocol).control_rate_hz
    late, longest = session.execute(
        sa.select(
            sa.func.count().filter(models.Sample.loop_dt_s > 2.0 * period_s),
            sa.func.max(models.Sample.loop_dt_s),
        ).where(models.Sample.run_id == run.id)
    ).one()
    run.loop_overruns = int(late or 0)
    run.loop_dt_max_s = None if longest is None else float(longest)


def missing_tick_ranges(session: Session, run_id: int) -> list[tuple[int, int]]:
    """Holes in a run's stored tick numbering, as inclusive (first, last) ranges."""
    lead = sa.func.lead(models.Sample.tick).over(order_by=models.Sample.tick).label("next_tick")
    pairs = sa.select(models.Sample.tick, lead).where(models.Sample.run_id == run_id).subquery()
    holes = session.execute(
        sa.select(pairs.c.tick, pairs.c.next_tick).where(pairs.c.next_tick > pairs.c.tick + 1)
    ).all()
    ranges = [(int(t) + 1, int(n) - 1) for t, n in holes]
    first = session.scalar(
        sa.select(sa.func.min(models.Sample.tick)).where(models.Sample.run_id == run_id)
    )
    if first is not None and int(first) > 0:
        ranges.insert(0, (0, int(first) - 1))
    return ranges


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    merged: list[tuple[int, int]] = []
    for a, b in sorted(ranges):
        if merged and a <= merged[-1][1] + 1:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


def _store_missing_ticks(ctx: ServerContext, session: Session, run: models.Run) -> None:
    """Marks the run incomplete, with the exact tick ranges, if any tick is not stored.

    The writer's own account (ticks dropped or lost with the spool, the run's tail included)
    and the holes in the stored numbering are merged; ranges already on record are not doubled.
    """
    ranges = _merge(ctx.writer.lost_ranges(run.id) + missing_tick_ranges(session, run.id))
    crud.record_lost_ticks(session, run, ranges)
    if ranges:
        log.warning("run %d is incomplete: ticks %s missing", run.id, ranges)


def finish_run(
    ctx: ServerContext, session: Session, run: models.Run, *, abort: bool = False
) -> None:
    with _claimed(ctx, session, run, "abort" if abort else "finish"):
        _finish(ctx, session, run, abort=abort)


def _finish(ctx: ServerContext, session: Session, run: models.Run, *, abort: bool) -> None:
    own_station(ctx, run, "finish it")
    if run.status != "running":
        raise crud.Conflict(f"run {run.id} is {run.status}, not running")
    if ctx.loop.active_run_id == run.id:
        ctx.loop.call(lambda: ctx.loop.end_recording("run_aborted" if abort else "run_finished"))
    _finalise(ctx, session, run, status="aborted" if abort else "finished")


def restart_run(ctx: ServerContext, session: Session, run: models.Run) -> tuple[models.Run, str]:
    """A fresh run of the same condition for a run that was interrupted or aborted.

    The old run and everything it recorded stay in the database (status unchanged); the new run
    gets a new layout, seed and operator token.
    """
    with _claimed(ctx, session, run, "restart", writes_roster=True):
        return _restart(ctx, session, run)


def _restart(ctx: ServerContext, session: Session, run: models.Run) -> tuple[models.Run, str]:
    if run.status not in ("interrupted", "aborted"):
        raise crud.Conflict(
            f"run {run.id} is {run.status}; only an interrupted or aborted run restarts"
        )
    # The station's lock is held until the commit (and the file lock until `held` closes).
    with contextlib.ExitStack() as held:
        # No server serves the run's station (it crashed and came back under another name, or
        # is gone): a fresh run on this station takes over. The old run stays the old
        # station's; nothing of it is recorded into here.
        foreign = run.station not in ("", ctx.station) and hold_if_unserved(
            session, run.station, held
        )
        if not foreign:
            own_station(ctx, run, "restart it")
        replaced_by = crud.restarted_as(session, run.id)
        if replaced_by is not None:
            raise crud.Conflict(f"run {run.id} was already restarted as run {replaced_by}")
        protocol = ctx.protocol(run.participant.study.protocol)
        new_run, token = crud.create_run(
            session,
            participant=run.participant,
            condition=run.condition,
            protocol=protocol,
            seed=None,
            station=ctx.station,
            replacing=run,
        )
        data: dict[str, object] = {"new_run": new_run.id}
        if foreign:
            data["on_station"] = ctx.station
        session.add(models.Event(run_id=run.id, kind="restarted", data=data))
        session.commit()
    if foreign:
        log.warning(
            "run %d of station %r, which no server serves, restarted on station %r as run %d",
            run.id, run.station, ctx.station, new_run.id,
        )  # fmt: skip
    return new_run, token


def simulate_run(ctx: ServerContext, session: Session, run: models.Run) -> None:
    """A simulated operator performs the whole run, recorded like a real one."""
    if ctx.settings.backend != "sim":
        raise crud.Conflict("simulated runs need the sim backend")
    # The claim lasts the whole simulation: meanwhile the run is running in the database, and
    # finishing, aborting, starting or simulating it again is refused.
    with _claimed(ctx, session, run, "simulate"):
        _simulate(ctx, session, run)


def _simulate(ctx: ServerContext, session: Session, run: models.Run) -> None:
    own_station(ctx, run, "simulate it")
    if run.status != "ready":
        raise crud.Conflict(f"run {run.id} is {run.status}; only a ready run can be simulated")
    live = ctx.loop.active_run_id
    if live is not None and ctx.loop.active_status == "running":
        # A simulation runs flat out in this process, beside the control loop's thread: with a
        # participant on the robot it would stretch the loop's periods (the probe measured
        # periods of 233 ms, near the 250 ms input watchdog).
        raise crud.Conflict(
            f"run {live} is running on the robot; simulate when it is finished (a simulation "
            "beside it would slow its control loop)"
        )
    study = run.participant.study
    protocol = ctx.protocol(study.protocol)
    backend = ctx.make_backend(protocol, layout_from_json(run.layout))
    station = Station(
        backend,
        Controller(protocol.controller_config(run.condition)),
        trial_timeout_s=protocol.trial_timeout_s,
    )
    # The participant's skill follows from the study and the participant's place in it, as in
    # ``riso simulate-study`` (the study's id stands for its seed), so both runs share it.
    skill = participant_skill(run.participant.study_id, run.participant.position)
    run.status = "running"
    run.simulated = True
    crud.record_run_provenance(run, protocol)
    run.started_at = utcnow()
    session.add(models.Event(run_id=run.id, kind="run_start", data={"simulated": True}))
    session.commit()
    recorder = RunRecorder(run.id, ctx.writer, ctx.db, t0_s=station.state.t_s)
    dt_s = backend.dt_s

    def record(tick: StationTick) -> None:
        if ctx.stopping.is_set():
            raise _ServerStopping
        recorder.record(tick, dt_s)
        if recorder.tick_index % 2000 == 0:
            # Let the writer keep up: the simulated run is far faster than real time.
            _backpressure(ctx)

    started = datetime.now()
    try:
        result = studies_runner.simulate_run(
            protocol,
            run.condition,
            skill,
            run.seed,
            participant=run.participant.code,
            station=station,
            on_tick=record,
        )
    except _ServerStopping:
        # The server is stopping (SIGTERM): the writers close within seconds, and a simulated
        # run is not resumed, so it ends here as aborted, on record with what it stored.
        log.warning("the server is stopping: simulated run %d aborted", run.id)
        recorder.close_open_trials("server_stopped", recorder.run_t(station.state.t_s))
        _finalise(ctx, session, run, status="aborted", flush_timeout_s=1.0)
        raise crud.Conflict(
            f"the server is stopping: the simulation of run {run.id} was abandoned and the run "
            "aborted (restart it for a fresh run)"
        ) from None
    log.info(
        "simulated run %d: %.0f s of robot time in %.1f s",
        run.id,
        result.sim_time_s,
        (datetime.now() - started).total_seconds(),
    )
    _finalise(ctx, session, run, status="finished")


class _ServerStopping(Exception):
    """Raised from a simulated run's tick when the server begins to stop."""


def _backpressure(ctx: ServerContext) -> None:
    stats = ctx.writer.stats()
    if stats.queued > 20_000 and not ctx.stopping.is_set():
        ctx.writer.flush(30.0)
