"""The running server's parts in one place: database, writers, control loop, tokens.

Built by the app's lifespan and handed to routes through ``server.api.deps``; tests build one
around their own engine and clock.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from riso_control.backends.base import Backend
from riso_control.backends.sim import SimBackend
from riso_control.controller import Controller, ControllerConfig
from riso_control.scene import Placement, SceneGeometry, random_layout
from riso_control.sim.world import Simulator
from riso_control.station import Station
from server.config import Settings
from server.db.engine import make_engine, make_session_factory, upgrade_to_head, writing_engine
from server.db.lost_ticks import LostRanges, LostTicksFile
from server.db.sample_writer import SampleWriter
from server.db.spool import FileSpool, SpoolReplayer, database_fingerprint
from server.loop.control_loop import ControlLoop
from server.loop.recording import DbWorker
from server.security import AdminToken, OpenLinks, resolve_admin_token
from server.station_lock import StationLock, hold_if_unserved, hold_station
from studies.protocol import Protocol, load_protocol

if TYPE_CHECKING:
    from riso_control.backends.rig import RigBackend
    from server.viewer.process import ViewerProcess

log = logging.getLogger(__name__)


def layout_to_json(layout: list[Placement]) -> list[dict[str, Any]]:
    return [{"name": p.name, "x_m": p.x_m, "y_m": p.y_m, "yaw_rad": p.yaw_rad} for p in layout]


def layout_from_json(data: list[dict[str, Any]]) -> list[Placement]:
    return [
        Placement(d["name"], float(d["x_m"]), float(d["y_m"]), float(d["yaw_rad"])) for d in data
    ]


class RunClaims:
    """The lifecycle request in progress on each run in this server: start, finish, abort,
    restart or simulate (a simulation holds its claim until the simulated run has ended).

    Two requests on one run at once (a double click, a second tab, a start during a
    simulation) would each see the run as it was before the other: both starts of an
    interrupted run resume it, a start and a simulate of a ready run both record into it. A
    request claims the run first and reads its status after the claim, so the second is refused
    instead. Only this server acts on its station's runs (the station's lock and
    ``run_control.own_station``), so claims in this process are the whole truth.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._actions: dict[int, str] = {}

    def begin(self, run_id: int, action: str) -> str | None:
        """Claim the run for ``action``; returns the action holding it instead, if one does."""
        with self._lock:
            holder = self._actions.get(run_id)
            if holder is not None:
                return holder
            self._actions[run_id] = action
            return None

    def end(self, run_id: int) -> None:
        with self._lock:
            self._actions.pop(run_id, None)

    def action(self, run_id: int) -> str | None:
        """The action in progress on the run, or None."""
        with self._lock:
            return self._actions.get(run_id)

    def wait_until_none(self, action: str, timeout_s: float) -> bool:
        """Wait until no run is claimed for ``action``; False if some still is at the timeout."""
        deadline_s = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if action not in self._actions.values():
                    return True
            if time.monotonic() >= deadline_s:
                return False
            time.sleep(0.01)


@dataclass
class ServerContext:
    settings: Settings
    engine: sa.Engine
    sessions: sessionmaker[Session]
    writer: SampleWriter
    db: DbWorker
    loop: ControlLoop
    admin: AdminToken
    protocols: dict[str, Protocol] = field(default_factory=dict)
    #: The 3D view's process, when ``riso serve`` started one (``server.viewer.process``).
    viewer: ViewerProcess | None = None
    replayer: SpoolReplayer | None = None
    #: The rig's devices, connected at the first hardware run and kept until the server stops
    #: (the arm's controller takes one client at a time: every run must share the connection).
    rig: RigBackend | None = None
    #: This server's station: the runs it records are marked with it.
    station: str = ""
    #: The station's locks (data directory, PostgreSQL advisory lock), held until close.
    station_lock: StationLock | None = None
    #: The operator sockets open now, by token (a re-issued console link closes the old ones).
    links: OpenLinks = field(default_factory=OpenLinks)
    #: The runs being simulated now (``POST /runs/{id}/simulate``).
    claims: RunClaims = field(default_factory=RunClaims)
    #: Set when the server begins to stop (the signal, before uvicorn's graceful wait): a
    #: simulation in progress gives up at its next tick (``run_control``).
    stopping: threading.Event = field(default_factory=threading.Event)
    #: The table and bin of this station: the simulator's world and the rig's bin check are
    #: built with it, and the console draws it (the operator socket's ``scene`` message).
    scene: SceneGeometry = field(default_factory=SceneGeometry)

    def protocol(self, name: str) -> Protocol:
        if name not in self.protocols:
            self.protocols[name] = load_protocol(name)
        return self.protocols[name]

    def make_backend(self, protocol: Protocol, layout: list[Placement]) -> Backend:
        """The backend for a run: the simulator with the run's layout, or the rig.

        The rig is connected once and reset for each run: its objects are the camera's, or
        without a camera the run's planned layout (the experimenter placed them per the setup
        sheet), so that the controller has the run's objects to infer and assist toward.
        """
        if self.settings.backend == "hardware":
            from riso_control.backends.rig import hardware_backend, planned_views

            specs = protocol.catalog()
            if self.rig is None:
                self.rig = hardware_backend(self.settings.rig, specs)
            self.rig.specs = specs
            self.rig.dt_s = 1.0 / protocol.control_rate_hz
            self.rig.scene = self.scene
            self.rig.reset_for_run(planned_views(specs, layout, self.rig.scene.table_z_m))
            return self.rig
        from riso_control.sim.world import SimConfig

        specs = protocol.catalog()
        config = SimConfig(dt_s=1.0 / protocol.control_rate_hz, scene=self.scene)
        return SimBackend(Simulator(specs, layout, config))

    def shutdown(self, reason: str, *, drain_timeout_s: float = 5.0) -> None:
        """The graceful stop (SIGTERM, SIGINT): the run on the robot ends as interrupted.

        In order: the arm is stopped (e-stop latched, so the last ticks command nothing); the
        recording ends with its open trial closed at the real time; the loop stops; the sample
        and event queues drain to the database for at most ``drain_timeout_s`` (what cannot be
        written goes to the spool as the writer closes); the run is marked interrupted, so it
        can be resumed; then :meth:`close` closes the devices and the station's locks.
        """
        self.stopping.set()
        # A simulation ends its run as aborted at its next tick; let it, before the writers close.
        if not self.claims.wait_until_none("simulate", timeout_s=3.0):
            log.warning("a simulation did not stop within 3 s; its run stays running on record")
        run_id = self.loop.active_run_id if self.loop.active_status == "running" else None
        if run_id is not None:
            try:
                self.loop.estop(reason)
                self.loop.call(lambda: self.loop.end_recording("interrupted"), timeout_s=2.0)
            except Exception:
                log.exception("could not end the recording of run %d cleanly", run_id)
        self.loop.stop()
        deadline_s = time.monotonic() + drain_timeout_s
        if not self.writer.flush(drain_timeout_s):
            log.warning(
                "samples still queued after %.1f s; the writer spools them", drain_timeout_s
            )
        self.db.flush(max(0.1, deadline_s - time.monotonic()))
        if run_id is not None:
            self._mark_interrupted(run_id, reason)
        # What did not drain in the budget cannot be stored now (the database away, the disk
        # full): the writers get what is left of it, not each its own full timeout in turn.
        self.close(timeout_s=max(0.5, deadline_s - time.monotonic()))

    def _mark_interrupted(self, run_id: int, reason: str) -> None:
        from server.db import crud, models

        try:
            with self.sessions.begin() as session:
                run = session.get(models.Run, run_id)
                if run is not None and run.status == "running":
                    run.status = "interrupted"
                    session.add(
                        models.Event(run_id=run_id, kind="interrupted", data={"reason": reason})
                    )
                    # Ticks the writer could keep nowhere are known only to this process: on
                    # record now, or the resumed run would number on past them, unmarked.
                    crud.record_lost_ticks(session, run, self.writer.lost_ranges(run_id))
            log.warning("run %d interrupted (%s); start it again to resume", run_id, reason)
        except sa.exc.SQLAlchemyError:
            # The next start of this station marks it (it is still "running" on record).
            log.exception("could not mark run %d interrupted", run_id)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stops every part; the writers wait at most ``timeout_s`` each for what is queued."""
        self.loop.stop()
        if self.rig is not None:
            self.rig.close()
            self.rig = None
        if self.viewer is not None:
            self.viewer.stop()
        if self.replayer is not None:
            self.replayer.stop()
        self.db.close(timeout_s)
        self.writer.close(timeout_s)
        self.engine.dispose()
        if self.station_lock is not None:
            # Last: the station is free only once nothing of this server can write any more.
            self.station_lock.release()
            self.station_lock = None


def idle_station(protocol: Protocol) -> Station:
    """What the loop runs before any run is loaded: the study's table, nothing recorded."""
    specs = protocol.catalog()
    sim = Simulator(specs, random_layout(specs, 0))
    return Station(SimBackend(sim), Controller(ControllerConfig(mode="human")))


def build_context(settings: Settings, *, start_loop: bool = True) -> ServerContext:
    """Builds (and by default starts) the server's parts for ``settings``' station.

    The station's locks come first, before the schema is migrated or any file is written: a
    second server for a station already served raises ``StationBusy`` having changed nothing.
    """
    url = settings.resolved_database_url()
    station = settings.station_name()
    engine = make_engine(url)
    try:
        lock = hold_station(
            station,
            data_dir=settings.data_dir,
            spool_dir=settings.resolved_spool_dir(),
            engine=engine,
        )
    except BaseException:
        engine.dispose()
        raise
    try:
        return _build_locked(settings, engine, lock, start_loop=start_loop)
    except BaseException:
        lock.release()
        engine.dispose()
        raise


def _build_locked(
    settings: Settings, engine: sa.Engine, lock: StationLock, *, start_loop: bool
) -> ServerContext:
    upgrade_to_head(engine)
    sessions = make_session_factory(engine)
    fingerprint = database_fingerprint(engine.url)
    spool = FileSpool(settings.resolved_spool_dir(), database=fingerprint)
    foreign = spool.foreign_files()
    if foreign:
        log.warning(
            "the spool directory %s holds %d file(s) of another database; they are left alone",
            spool.directory,
            len(foreign),
        )
    # Ticks a previous server of this station lost and could not put on record (it crashed):
    # its file holds them.
    lost_file = LostTicksFile(settings.data_dir / f"lost-ticks-{fingerprint}.json")
    earlier_losses = lost_file.load()
    writer = SampleWriter(engine, spool=spool, lost_file=lost_file, lost=earlier_losses)
    replayer = SpoolReplayer(spool, writer, engine)
    db = DbWorker(make_session_factory(writing_engine(engine)))
    admin = resolve_admin_token(env_token=settings.admin_token, data_dir=settings.data_dir)
    protocol = load_protocol("riso-2023")
    loop = ControlLoop(
        idle_station(protocol),
        writer=writer,
        db=db,
        rate_hz=settings.loop_hz,
        input_timeout_s=settings.input_timeout_s,
    )
    ctx = ServerContext(
        settings, engine, sessions, writer, db, loop, admin, {protocol.name: protocol}
    )
    ctx.station = lock.station
    ctx.station_lock = lock
    loop.station_name = lock.station
    # Spool files left by an outage (or by a crash during one) are replayed as soon as the
    # database answers: here once before anything reads the samples, so that a run the crash
    # cut off has its cut-off trial end at its last sample, spooled or not.
    ctx.replayer = replayer
    try:
        replayer.replay_once()
    except Exception:
        log.exception("could not replay the spool at start-up; its thread retries")
    _record_earlier_losses(ctx, earlier_losses)
    _mark_interrupted_runs(ctx)
    if start_loop:
        loop.start()
    return ctx


def _record_earlier_losses(ctx: ServerContext, lost: LostRanges) -> None:
    """Puts a previous server's lost ticks on record (lost gaps, the runs incomplete), before
    the crashed runs are marked interrupted, so that a resumed run numbers its ticks on after
    them. If the database cannot take them now, the writer keeps carrying them: the run's
    Finish or the next stop records them."""
    from server.db import crud, models

    if not lost:
        return
    try:
        with ctx.sessions.begin() as session:
            for run_id, ranges in lost.items():
                run = session.get(models.Run, run_id)
                if run is None:
                    log.warning("lost ticks of run %s, which is not in this database", run_id)
                    continue
                crud.record_lost_ticks(session, run, ranges)
    except sa.exc.SQLAlchemyError:
        log.exception("could not put a previous server's lost ticks on record now")
        return
    log.warning(
        "put on record the ticks a previous server lost: %s",
        "; ".join(f"run {r}: " + " ".join(f"{a}-{b}" for a, b in v) for r, v in lost.items()),
    )
    ctx.writer.forget_lost(list(lost))


def _mark_interrupted_runs(ctx: ServerContext) -> None:
    """A run still 'running' at start-up whose station no server serves was cut off by a crash:
    mark it interrupted. This station's own such runs always; another station's only while no
    server serves that station (it may be running right now). Without the second, a station
    that crashed and came back under another name (RISO_STATION changed, or the default name's
    backend) left its run 'running' for ever, and its participant blocked."""
    from server.db import models

    # The other stations' locks are released after the commit (ExitStack outside the session).
    with contextlib.ExitStack() as held, ctx.sessions.begin() as session:
        # Runs from before stations existed belong to whichever station starts first on them
        # (such a database had one server).
        session.execute(
            sa.update(models.Run).where(models.Run.station == "").values(station=ctx.station)
        )
        stations = session.scalars(
            sa.select(models.Run.station).where(models.Run.status == "running").distinct()
        ).all()
        orphaned = [
            s for s in sorted(stations) if s != ctx.station and hold_if_unserved(session, s, held)
        ]
        stale = session.scalars(
            sa.select(models.Run)
            .where(
                models.Run.status == "running",
                models.Run.station.in_([ctx.station, *orphaned]),
            )
            .order_by(models.Run.id)
        ).all()
        for run in stale:
            # A simulation cut off is not resumed (its operator and the robot's live loop would
            # carry on one run): it is aborted, and Restart gives a fresh run.
            run.status = "aborted" if run.simulated else "interrupted"
            # A trial cut off by the crash ends as a failure with that reason (it can be coded),
            # at its last stored sample: its real duration up to the crash.
            for trial in run.trials:
                if trial.ended_t_s is None:
                    last_t_s = session.scalar(
                        sa.select(sa.func.max(models.Sample.t_s)).where(
                            models.Sample.run_id == run.id,
                            models.Sample.trial_index == trial.index,
                        )
                    )
                    end_t_s = max(trial.started_t_s, float(last_t_s or trial.started_t_s))
                    trial.ended_t_s = end_t_s
                    trial.duration_s = end_t_s - trial.started_t_s
                    trial.auto_success = False
                    trial.auto_failure_reason = "interrupted"
            if run.station == ctx.station:
                data: dict[str, str] = {"reason": "restart"}
                log.warning(
                    "run %d was running when the server stopped: marked %s", run.id, run.status
                )
            else:
                data = {"reason": "station_not_served", "noticed_by": ctx.station}
                log.warning(
                    "run %d of station %r was running, and no server serves that station: "
                    "marked %s. Resume it on a server of station %r, or restart it here",
                    run.id, run.station, run.status, run.station,
                )  # fmt: skip
            session.add(models.Event(run_id=run.id, kind=run.status, data=data))


def new_operator_token() -> str:
    return secrets.token_urlsafe(24)
