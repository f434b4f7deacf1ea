"""The running server's parts in one place: database, writers, control loop, tokens.

Built by the app's lifespan and handed to routes through ``server.api.deps``; tests build one
around their own engine and clock.
"""

from __future__ import annotations

import logging
import secrets
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from riso_control.controller import Controller, ControllerConfig
from riso_control.sim.world import Placement, Simulator, random_layout
from riso_control.station import Backend, SimBackend, Station
from server.config import Settings
from server.db import make_engine, make_session_factory, upgrade_to_head, writing_engine
from server.loop import ControlLoop
from server.recording import DbWorker
from server.sample_writer import SampleWriter
from server.security import AdminToken, resolve_admin_token
from server.spool import FileSpool, SpoolReplayer
from studies.protocol import Protocol, load_protocol

if TYPE_CHECKING:
    from riso_control.drivers.hardware import RigBackend

log = logging.getLogger(__name__)


def layout_to_json(layout: list[Placement]) -> list[dict[str, Any]]:
    return [{"name": p.name, "x_m": p.x_m, "y_m": p.y_m, "yaw_rad": p.yaw_rad} for p in layout]


def layout_from_json(data: list[dict[str, Any]]) -> list[Placement]:
    return [
        Placement(d["name"], float(d["x_m"]), float(d["y_m"]), float(d["yaw_rad"])) for d in data
    ]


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
    viewer: Any = None
    replayer: SpoolReplayer | None = None
    #: The rig's devices, connected at the first hardware run and kept until the server stops
    #: (the arm's controller takes one client at a time: every run must share the connection).
    rig: RigBackend | None = None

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
            from riso_control.drivers.hardware import hardware_backend, planned_views

            specs = protocol.catalog()
            if self.rig is None:
                self.rig = hardware_backend(self.settings.rig, specs)
            self.rig.specs = specs
            self.rig.dt_s = 1.0 / protocol.control_rate_hz
            self.rig.reset_for_run(planned_views(specs, layout, self.rig.scene.table_z_m))
            return self.rig
        from riso_control.sim.world import SimConfig

        specs = protocol.catalog()
        return SimBackend(Simulator(specs, layout, SimConfig(dt_s=1.0 / protocol.control_rate_hz)))

    def close(self) -> None:
        self.loop.stop()
        if self.rig is not None:
            self.rig.close()
            self.rig = None
        if self.viewer is not None and hasattr(self.viewer, "stop"):
            self.viewer.stop()
        if self.replayer is not None:
            self.replayer.stop()
        self.db.close()
        self.writer.close()
        self.engine.dispose()


def idle_station(protocol: Protocol) -> Station:
    """What the loop runs before any run is loaded: the study's table, nothing recorded."""
    specs = protocol.catalog()
    sim = Simulator(specs, random_layout(specs, 0))
    return Station(SimBackend(sim), Controller(ControllerConfig(mode="human")))


def build_context(settings: Settings, *, start_loop: bool = True) -> ServerContext:
    url = settings.resolved_database_url()
    engine = make_engine(url)
    upgrade_to_head(engine)
    sessions = make_session_factory(engine)
    spool = FileSpool(settings.data_dir / "spool")
    writer = SampleWriter(engine, spool=spool)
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
    # Spool files left by an outage (or by a crash during one) are replayed as soon as the
    # database answers.
    ctx.replayer = replayer
    _mark_interrupted_runs(ctx)
    if start_loop:
        loop.start()
    return ctx


def _mark_interrupted_runs(ctx: ServerContext) -> None:
    """A run still 'running' at start-up was cut off by a crash: mark it interrupted."""
    from server import models

    with ctx.sessions.begin() as session:
        stale = session.scalars(sa.select(models.Run).where(models.Run.status == "running")).all()
        for run in stale:
            run.status = "interrupted"
            # A trial cut off by the crash ends as a failure with that reason (it can be coded).
            for trial in run.trials:
                if trial.ended_t_s is None:
                    trial.ended_t_s = trial.started_t_s
                    trial.auto_success = False
                    trial.auto_failure_reason = "interrupted"
            session.add(models.Event(run_id=run.id, kind="interrupted", data={"reason": "restart"}))
            log.warning("run %d was running when the server stopped: marked interrupted", run.id)


def new_operator_token() -> str:
    return secrets.token_urlsafe(24)
